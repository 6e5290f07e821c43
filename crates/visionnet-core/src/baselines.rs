//! Constant-velocity and linear baselines (SPEC §7). Filled by the pipeline work.
