//! Tracks files and the window protocol of SPEC §1.
