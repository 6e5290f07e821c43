//! People standing still predicted by constant velocity (config `standing_speed`, format
//! version 5; docs/DESIGN.md "People standing still").
//!
//! A target whose last observed step `|p_T - p_{T-1}|` is shorter than `standing_speed * dt`
//! metres is predicted by the constant-velocity baseline ([`crate::baselines::constant_velocity`])
//! in place of the positions decoded from its maps. The network's maps place a near-still target's blob
//! only to a fraction of a 0.25 m cell, while the extrapolation of its last step lands within a
//! few centimetres; on every fold's val files the extrapolation was the better of the two below
//! 0.1 m/s (docs/training.md, Round 9). The maps themselves are unchanged (`--maps`, the NLL),
//! and mode 1 of `--modes` follows the positions. The rule is applied, with `cv_blend`, by
//! [`crate::cv_blend::constant_velocity_decoding`].

/// Whether `observed` (world positions, oldest first) ends below `standing_speed` m/s, with
/// `dt` seconds per step: its last step is shorter than `standing_speed * dt` metres. A
/// history of fewer than two positions has no speed and is not standing.
pub fn is_standing(observed: &[[f64; 2]], standing_speed: f64, dt: f64) -> bool {
    match observed {
        [.., p, q] => (q[0] - p[0]).hypot(q[1] - p[1]) < standing_speed * dt,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_threshold_is_strict_and_a_single_position_is_not_standing() {
        // A step of exactly standing_speed * dt is moving (0.1 * 0.5 is 0.05 exactly in f64).
        assert!(!is_standing(&[[0.0, 0.0], [0.05, 0.0]], 0.1, 0.5));
        assert!(is_standing(&[[0.0, 0.0], [0.0499, 0.0]], 0.1, 0.5));
        assert!(!is_standing(&[[0.0, 0.0]], 0.1, 0.5));
        assert!(!is_standing(&[], 0.1, 0.5));
    }
}
