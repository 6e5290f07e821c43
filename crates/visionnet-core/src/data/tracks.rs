//! Reading tracks files.
//!
//! Two formats, told apart by the first non-blank line:
//!
//! - CSV with a header naming the columns `frame`, `agent_id`, `x`, `y` (required) and
//!   `width` (metres), `type` (free text) (optional), in any order;
//! - the ETH/UCY whitespace format `frame ped x y` (tabs or spaces, no header); frame and
//!   pedestrian ids may be written as floats such as `780.0`.
//!
//! Blank lines and lines starting with `#` are skipped. Rows may come in any order; they are
//! sorted by (frame, agent). Every malformed row is an [`Error::Csv`] naming the file, the
//! line and the column.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};

/// One observation of one agent.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackPoint {
    pub frame: i64,
    pub agent_id: i64,
    /// Metres in the world plane.
    pub x: f64,
    pub y: f64,
    /// Agent width in metres, when the file gives one.
    pub width: Option<f64>,
    /// Agent type, when the file gives one.
    pub kind: Option<String>,
}

/// The rows of one tracks file, sorted by (frame, agent).
#[derive(Debug, Clone)]
pub struct Tracks {
    /// Name used in messages (the path, or `<stdin>`).
    pub name: String,
    /// Sorted rows.
    pub points: Vec<TrackPoint>,
    /// Unique frame ids, increasing.
    pub frames: Vec<i64>,
    /// Row range of each unique frame in `points`.
    frame_rows: Vec<std::ops::Range<usize>>,
    /// The most common difference of consecutive unique frame ids (1 for a single frame).
    pub frame_step: i64,
}

impl Tracks {
    /// Builds sorted tracks from rows; rejects a duplicate (frame, agent).
    /// `lines[k]` is the line of `points[k]`, used in the duplicate message.
    fn from_rows(name: &str, rows: Vec<(usize, TrackPoint)>) -> Result<Self> {
        let mut rows = rows;
        rows.sort_by_key(|(line, p)| (p.frame, p.agent_id, *line));
        for pair in rows.windows(2) {
            let (l0, a) = &pair[0];
            let (l1, b) = &pair[1];
            if a.frame == b.frame && a.agent_id == b.agent_id {
                return Err(Error::Csv {
                    file: name.to_string(),
                    line: *l1.max(l0),
                    column: "agent_id".into(),
                    reason: format!(
                        "agent {} appears twice in frame {} (also on line {})",
                        a.agent_id,
                        a.frame,
                        l1.min(l0)
                    ),
                });
            }
        }
        let points: Vec<TrackPoint> = rows.into_iter().map(|(_, p)| p).collect();
        let mut frames = Vec::new();
        let mut frame_rows = Vec::new();
        let mut start = 0;
        for k in 1..=points.len() {
            if k == points.len() || points[k].frame != points[start].frame {
                frames.push(points[start].frame);
                frame_rows.push(start..k);
                start = k;
            }
        }
        let frame_step = most_common_step(&frames);
        Ok(Self {
            name: name.to_string(),
            points,
            frames,
            frame_rows,
            frame_step,
        })
    }

    /// The rows of the `k`-th unique frame.
    pub fn frame_points(&self, k: usize) -> &[TrackPoint] {
        &self.points[self.frame_rows[k].clone()]
    }

    /// Index of a frame id among the unique frames.
    pub fn frame_index(&self, frame: i64) -> Option<usize> {
        self.frames.binary_search(&frame).ok()
    }

    /// The row of `agent` in the `k`-th unique frame.
    pub fn point(&self, k: usize, agent: i64) -> Option<&TrackPoint> {
        let rows = self.frame_points(k);
        rows.binary_search_by_key(&agent, |p| p.agent_id)
            .ok()
            .map(|i| &rows[i])
    }

    /// Positions of `agent` in the unique frames `range`, or `None` when it misses one.
    pub fn positions(&self, agent: i64, range: std::ops::Range<usize>) -> Option<Vec<[f64; 2]>> {
        if range.end > self.frames.len() {
            return None;
        }
        range
            .map(|k| self.point(k, agent).map(|p| [p.x, p.y]))
            .collect()
    }
}

fn most_common_step(frames: &[i64]) -> i64 {
    let mut counts: HashMap<i64, usize> = HashMap::new();
    for w in frames.windows(2) {
        *counts.entry(w[1] - w[0]).or_default() += 1;
    }
    // Ties go to the smaller step, so the answer does not depend on hash order.
    counts
        .into_iter()
        .max_by_key(|&(step, n)| (n, std::cmp::Reverse(step)))
        .map_or(1, |(step, _)| step)
}

/// Reads a tracks file from a path; `-` reads standard input.
pub fn read_tracks_path(path: &Path) -> Result<Tracks> {
    if path.as_os_str() == "-" {
        return read_tracks(std::io::stdin().lock(), "<stdin>");
    }
    let file = std::fs::File::open(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_tracks(file, &path.display().to_string())
}

/// Reads tracks from any reader; `name` appears in error messages.
pub fn read_tracks<R: Read>(mut reader: R, name: &str) -> Result<Tracks> {
    let mut bytes = Vec::new();
    reader.read_to_end(&mut bytes).map_err(|source| Error::Io {
        path: name.into(),
        source,
    })?;
    let text = String::from_utf8(bytes).map_err(|e| Error::Tracks {
        file: name.to_string(),
        reason: format!("not UTF-8 text (byte {})", e.utf8_error().valid_up_to()),
    })?;
    parse_tracks(&text, name)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Column {
    Frame,
    Agent,
    X,
    Y,
    Width,
    Kind,
}

impl Column {
    fn name(self) -> &'static str {
        match self {
            Column::Frame => "frame",
            Column::Agent => "agent_id",
            Column::X => "x",
            Column::Y => "y",
            Column::Width => "width",
            Column::Kind => "type",
        }
    }
}

/// Parses the text of a tracks file; `name` appears in error messages.
pub fn parse_tracks(text: &str, name: &str) -> Result<Tracks> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let Some((first_line, first)) = lines.next() else {
        return Err(Error::Tracks {
            file: name.to_string(),
            reason: "no rows".into(),
        });
    };
    let csv = first.contains(',');
    let fail = |line: usize, column: &str, reason: String| Error::Csv {
        file: name.to_string(),
        line,
        column: column.to_string(),
        reason,
    };

    let mut rows = Vec::new();
    let columns: Vec<Column>;
    let split: fn(&str) -> Vec<&str> = if csv {
        |l| l.split(',').map(|f| f.trim().trim_matches('"')).collect()
    } else {
        |l| l.split_whitespace().collect()
    };
    let default_columns = vec![Column::Frame, Column::Agent, Column::X, Column::Y];
    let first_fields = split(first);
    let has_header = first_fields
        .first()
        .is_some_and(|f| f.parse::<f64>().is_err());
    let mut pending_first = None;
    if has_header {
        if !csv {
            return Err(fail(
                first_line,
                "frame",
                format!(
                    "`{}` is not a number (whitespace format is `frame ped x y` without header; \
                     use commas for a CSV with a header)",
                    first_fields[0]
                ),
            ));
        }
        let mut cols = Vec::new();
        for field in &first_fields {
            let col = match field.to_ascii_lowercase().as_str() {
                "frame" | "frame_id" => Column::Frame,
                "agent_id" | "agent" | "id" | "ped" | "ped_id" => Column::Agent,
                "x" => Column::X,
                "y" => Column::Y,
                "width" => Column::Width,
                "type" => Column::Kind,
                other => {
                    return Err(fail(
                        first_line,
                        other,
                        "unknown column (expected frame, agent_id, x, y, width, type)".into(),
                    ))
                }
            };
            if cols.contains(&col) {
                return Err(fail(first_line, field, "column named twice".into()));
            }
            cols.push(col);
        }
        for need in [Column::Frame, Column::Agent, Column::X, Column::Y] {
            if !cols.contains(&need) {
                return Err(fail(
                    first_line,
                    need.name(),
                    "required column missing from the header".into(),
                ));
            }
        }
        columns = cols;
    } else {
        columns = default_columns;
        pending_first = Some((first_line, first));
    }

    for (line, text) in pending_first.into_iter().chain(lines) {
        let fields = split(text);
        if fields.len() != columns.len() {
            return Err(fail(
                line,
                "row",
                format!("expected {} fields, found {}", columns.len(), fields.len()),
            ));
        }
        let mut point = TrackPoint {
            frame: 0,
            agent_id: 0,
            x: 0.0,
            y: 0.0,
            width: None,
            kind: None,
        };
        for (&col, &field) in columns.iter().zip(&fields) {
            let number = || -> Result<f64> {
                let v: f64 = field
                    .parse()
                    .map_err(|_| fail(line, col.name(), format!("`{field}` is not a number")))?;
                if !v.is_finite() {
                    return Err(fail(line, col.name(), format!("`{field}` is not finite")));
                }
                Ok(v)
            };
            let integer = || -> Result<i64> {
                let v = number()?;
                if v.fract() != 0.0 || v.abs() > 9.0e15 {
                    return Err(fail(
                        line,
                        col.name(),
                        format!("`{field}` is not an integer id"),
                    ));
                }
                Ok(v as i64)
            };
            match col {
                Column::Frame => point.frame = integer()?,
                Column::Agent => point.agent_id = integer()?,
                Column::X => point.x = number()?,
                Column::Y => point.y = number()?,
                Column::Width => {
                    if !field.is_empty() {
                        let w = number()?;
                        if w <= 0.0 {
                            return Err(fail(line, "width", format!("`{field}` must be positive")));
                        }
                        point.width = Some(w);
                    }
                }
                Column::Kind => {
                    if !field.is_empty() {
                        point.kind = Some(field.to_string());
                    }
                }
            }
        }
        rows.push((line, point));
    }
    if rows.is_empty() {
        return Err(Error::Tracks {
            file: name.to_string(),
            reason: "header but no rows".into(),
        });
    }
    Tracks::from_rows(name, rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        parse_tracks(text, "t.csv").unwrap_err().to_string()
    }

    #[test]
    fn eth_format_with_float_ids() {
        let t = parse_tracks(
            "780.0\t1.0\t8.46\t3.59\n790 1 9.57 3.79\n780\t2.0\t1\t2\n",
            "f",
        )
        .unwrap();
        assert_eq!(t.frames, vec![780, 790]);
        assert_eq!(t.frame_step, 10);
        assert_eq!(t.points.len(), 3);
        assert_eq!(t.point(0, 2).unwrap().x, 1.0);
        assert_eq!(
            t.positions(1, 0..2).unwrap(),
            vec![[8.46, 3.59], [9.57, 3.79]]
        );
        assert!(t.positions(2, 0..2).is_none());
    }

    #[test]
    fn csv_any_order_and_optional_columns() {
        let t = parse_tracks(
            "y,x,agent_id,frame,type,width\n2,1,7,20,car,1.8\n4,3,7,10,car,1.8\n0,0,8,10,,\n",
            "f",
        )
        .unwrap();
        assert_eq!(t.frames, vec![10, 20]);
        let p = t.point(0, 7).unwrap();
        assert_eq!((p.x, p.y, p.width), (3.0, 4.0, Some(1.8)));
        assert_eq!(p.kind.as_deref(), Some("car"));
        assert_eq!(t.point(0, 8).unwrap().width, None);
    }

    #[test]
    fn frame_step_is_the_most_common_difference() {
        let t = parse_tracks("0 1 0 0\n10 1 0 0\n20 1 0 0\n25 1 0 0\n45 1 0 0\n", "f").unwrap();
        assert_eq!(t.frame_step, 10);
    }

    #[test]
    fn errors_name_file_line_and_column() {
        assert_eq!(
            err("frame,agent_id,x,y\n1,2,3,4\n1,2,abc,4\n"),
            "t.csv:3: x: `abc` is not a number"
        );
        assert!(err("frame,agent_id,x,y\n1,2,NaN,4\n").starts_with("t.csv:2: x:"));
        assert!(err("frame,agent_id,x,y\n1,2,inf,4\n").contains("not finite"));
        assert!(err("frame,agent_id,x,y,speed\n").contains("speed: unknown column"));
        assert!(err("frame,agent_id,x\n").contains("y: required column missing"));
        assert!(err("frame,agent_id,x,y\n1,2,3\n").starts_with("t.csv:2: row: expected 4"));
        assert!(err("frame,agent_id,x,y\n1.5,2,3,4\n").contains("frame: `1.5` is not an integer"));
        let dup = err("frame,agent_id,x,y\n1,2,3,4\n2,2,3,4\n1,2,5,6\n");
        assert!(dup.starts_with("t.csv:4: agent_id:"), "{dup}");
        assert!(dup.contains("line 2"), "{dup}");
        assert!(err("").contains("no rows"));
        assert!(err("frame,agent_id,x,y\n").contains("no rows"));
        assert!(err("1 2 3\n").starts_with("t.csv:1: row:"));
        assert!(err("frame agent x y\n").contains("frame: `frame` is not a number"));
        assert!(err("frame,agent_id,x,y,width\n1,2,3,4,-1\n").contains("width"));
    }

    #[test]
    fn unsorted_rows_are_sorted() {
        let t = parse_tracks("20 2 0 0\n10 2 1 1\n10 1 2 2\n", "f").unwrap();
        let keys: Vec<_> = t.points.iter().map(|p| (p.frame, p.agent_id)).collect();
        assert_eq!(keys, vec![(10, 1), (10, 2), (20, 2)]);
    }

    #[test]
    fn reader_entry_and_bad_utf8() {
        let t = read_tracks(&b"# comment\n\n1 1 0 0\n"[..], "r").unwrap();
        assert_eq!(t.frames, vec![1]);
        assert_eq!(t.frame_step, 1);
        assert!(read_tracks(&[0xff, 0xfe, 0x00][..], "r").is_err());
    }
}
