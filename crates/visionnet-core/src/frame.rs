//! Target frame and grid (SPEC §3, Eq. 1-2).
