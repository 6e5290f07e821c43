//! Losses L_r, L_d, L and L_ce (SPEC §6, Eq. 22-24).
