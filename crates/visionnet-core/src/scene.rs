//! From observed tracks to per-target network inputs.
