//! Agent ids: any non-empty token of a tracks file.
//!
//! Files name their road users in many ways: ETH/UCY by numbers written as floats (`1.0`),
//! most exports by integers, Argoverse 2 by UUIDs, others by names such as `ped_1` or
//! `Biker_12`. An [`AgentId`] keeps a number with a zero fractional part as that integer
//! (`1.0`, `1` and `1e0` are the same agent, written back as `1`), and any other token as the
//! text given, written back exactly. Integers sort by value before every text id, so a file of
//! numeric ids is ordered as numbers are.

use std::fmt;
use std::sync::Arc;

use serde::{Serialize, Serializer};

/// Largest `|id|` kept as an integer: integers are exact in `f64` up to here. A larger
/// number is kept as its text.
pub const MAX_INTEGER_ID: f64 = 9.0e15;

/// The id of one agent: an integer, or a text token. Cheap to clone (the text is shared).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum AgentId {
    /// A number with a zero fractional part, `|id| <= MAX_INTEGER_ID`.
    Number(i64),
    /// Any other non-empty token, as given.
    Text(Arc<str>),
}

impl AgentId {
    /// The id a field of a tracks file names, or `None` for an empty field. `field` is taken
    /// as it is (the reader has already trimmed it).
    pub fn parse(field: &str) -> Option<Self> {
        if field.is_empty() {
            return None;
        }
        match field.parse::<f64>() {
            Ok(v) if v.is_finite() && v.fract() == 0.0 && v.abs() <= MAX_INTEGER_ID => {
                Some(AgentId::Number(v as i64))
            }
            _ => Some(AgentId::Text(Arc::from(field))),
        }
    }

    /// The integer, for a numeric id.
    pub fn as_number(&self) -> Option<i64> {
        match self {
            AgentId::Number(n) => Some(*n),
            AgentId::Text(_) => None,
        }
    }

    /// The id as a file name part: letters, digits, `-`, `_` and `.` kept, anything else
    /// (a path separator, a space, a colon) as `_`, and never `.` or `..` alone.
    pub fn file_stem(&self) -> String {
        let text = self.to_string();
        let safe: String = text
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        if safe.chars().all(|c| c == '.') {
            safe.replace('.', "_")
        } else {
            safe
        }
    }
}

impl From<i64> for AgentId {
    fn from(n: i64) -> Self {
        AgentId::Number(n)
    }
}

/// An integer id equals that integer (`id == 3`).
impl PartialEq<i64> for AgentId {
    fn eq(&self, other: &i64) -> bool {
        self.as_number() == Some(*other)
    }
}

impl fmt::Display for AgentId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            AgentId::Number(n) => write!(f, "{n}"),
            AgentId::Text(t) => f.write_str(t),
        }
    }
}

/// A JSON number for an integer id, a string otherwise.
impl Serialize for AgentId {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            AgentId::Number(n) => s.serialize_i64(*n),
            AgentId::Text(t) => s.serialize_str(t),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(s: &str) -> AgentId {
        AgentId::parse(s).unwrap()
    }

    #[test]
    fn numbers_are_integers_and_the_rest_is_text() {
        assert_eq!(id("1.0"), AgentId::Number(1));
        assert_eq!(id("12"), id("12.0"));
        assert_eq!(id("-3"), AgentId::Number(-3));
        assert_eq!(id("ped_1").to_string(), "ped_1");
        assert_eq!(id("1.5").to_string(), "1.5");
        assert_eq!(id("1e16").to_string(), "1e16");
        let uuid = "4f3c2a8e-1b9d-4c7e-9a0f-2d6b5e8c1a7f";
        assert_eq!(id(uuid).to_string(), uuid);
        assert_eq!(id("nan").to_string(), "nan");
        assert_eq!(AgentId::parse(""), None);
    }

    #[test]
    fn integers_sort_by_value_before_text() {
        let mut ids = [id("b"), id("10"), id("2"), id("a"), id("-1")];
        ids.sort();
        let shown: Vec<String> = ids.iter().map(|i| i.to_string()).collect();
        assert_eq!(shown, ["-1", "2", "10", "a", "b"]);
    }

    #[test]
    fn file_stems_are_safe() {
        assert_eq!(id("Biker_12").file_stem(), "Biker_12");
        assert_eq!(id("a/b c").file_stem(), "a_b_c");
        assert_eq!(id("..").file_stem(), "__");
        assert_eq!(id("7").file_stem(), "7");
    }

    #[test]
    fn json_keeps_numbers_as_numbers() {
        let v = serde_json::to_string(&[id("3"), id("ped_1")]).unwrap();
        assert_eq!(v, r#"[3,"ped_1"]"#);
    }
}
