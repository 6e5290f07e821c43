//! ADE, FDE and MSE (SPEC §7).
