//! The instruction-set level the kernels run at, chosen once per process.
//!
//! Three levels, each a superset of the one before:
//!
//! - [`Isa::Portable`]: the code the compiler makes for the build's target, no run-time
//!   dispatch (any CPU the binary runs on; the only level off x86-64, where aarch64's
//!   baseline gives the loops NEON and fused multiply-adds, and the hand-written NEON code
//!   runs at this level: the Winograd forms on four 4-lane registers
//!   ([`super::winograd`]) and Eq. 14's pass on 4-lane blocks). On x86-64 the math functions
//!   take their unfused form there ([`crate::kernels::activation`]), so that no multiply-add
//!   is a call to `fmaf`;
//! - [`Isa::Avx2`]: x86-64-v3, AVX2 and FMA: the elementwise loops and the scalar fallbacks
//!   run inside an `avx2,fma` frame, so they vectorise with 8 lanes and `mul_add` is one
//!   instruction; the Winograd forms on pairs of 8-lane registers
//!   ([`super::winograd`]), Eq. 14's pass on 8-lane blocks, and direct kernels for the
//!   other 3x3 convolutions and sub-pixel transposed convolutions ([`super::direct_avx2`]);
//! - [`Isa::Avx512`]: AVX-512 F, DQ and VL with FMA: the hand-written 16-lane kernels (the
//!   Winograd forms, the direct convolutions, Eq. 14's fused pass).
//!
//! The level is the highest the CPU supports, or lower where `VISIONNET_ISA` asks for it
//! (`avx512`, `avx2` or `portable`; read once, at the first kernel call), so that tests and
//! benchmarks can run every path a machine has. A level above what the CPU supports is not
//! taken: the CPU's own is used.

use std::fmt;
use std::sync::OnceLock;

/// The environment variable that caps the level.
pub const ENV: &str = "VISIONNET_ISA";

/// An instruction-set level, ordered from the lowest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    Portable,
    Avx2,
    Avx512,
}

impl Isa {
    /// Every level, lowest first.
    pub const ALL: [Isa; 3] = [Isa::Portable, Isa::Avx2, Isa::Avx512];

    /// The name `VISIONNET_ISA` takes.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// The level a name stands for.
    pub fn parse(name: &str) -> Option<Isa> {
        Isa::ALL
            .into_iter()
            .find(|isa| isa.name().eq_ignore_ascii_case(name.trim()))
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The highest level this CPU supports.
pub fn detected() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        let fma = is_x86_feature_detected!("fma");
        if fma
            && is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512dq")
            && is_x86_feature_detected!("avx512vl")
        {
            return Isa::Avx512;
        }
        if fma && is_x86_feature_detected!("avx2") {
            return Isa::Avx2;
        }
    }
    Isa::Portable
}

/// The level `VISIONNET_ISA` asks for: `Ok(None)` when it is unset or empty, an error naming
/// the value and the choices when it names no level.
pub fn requested() -> Result<Option<Isa>, String> {
    match std::env::var(ENV) {
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(v)) => Err(format!(
            "{ENV}={}: not a level (avx512, avx2 or portable)",
            v.to_string_lossy()
        )),
        Ok(v) if v.trim().is_empty() => Ok(None),
        Ok(v) => Isa::parse(&v)
            .map(Some)
            .ok_or_else(|| format!("{ENV}={v}: not a level (avx512, avx2 or portable)")),
    }
}

/// The level the kernels run at: the CPU's, capped by `VISIONNET_ISA` (an unreadable value
/// caps nothing; front ends report it through [`requested`]). Fixed at the first call.
pub fn level() -> Isa {
    static LEVEL: OnceLock<Isa> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        let cpu = detected();
        match requested() {
            Ok(Some(asked)) => asked.min(cpu),
            _ => cpu,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_levels_are_ordered() {
        for isa in Isa::ALL {
            assert_eq!(Isa::parse(isa.name()), Some(isa));
        }
        assert_eq!(Isa::parse(" AVX2 "), Some(Isa::Avx2));
        assert_eq!(Isa::parse("sse"), None);
        assert!(Isa::Portable < Isa::Avx2 && Isa::Avx2 < Isa::Avx512);
        assert!(level() <= detected());
    }
}
