//! Motion states (SPEC §2, Eq. 5-7).
