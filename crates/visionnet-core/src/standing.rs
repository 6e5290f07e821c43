//! People standing still predicted by constant velocity (config `standing_speed`, format
//! version 5; docs/DESIGN.md "People standing still").
//!
//! A target whose last observed step `|p_T - p_{T-1}|` is shorter than `standing_speed * dt`
//! metres is predicted by the constant-velocity baseline ([`constant_velocity`]) in place of
//! the positions decoded from its maps. The network's maps place a near-still target's blob
//! only to a fraction of a 0.25 m cell, while the extrapolation of its last step lands within a
//! few centimetres; on every fold's val files the extrapolation was the better of the two below
//! 0.1 m/s (docs/training.md, Round 9). The maps themselves are unchanged (`--maps`, the NLL),
//! and mode 1 of `--modes` follows the positions.

use crate::baselines::constant_velocity;
use crate::config::Config;
use crate::data::AgentHistory;
use crate::error::{Error, Result};

/// Whether `observed` (world positions, oldest first) ends below `standing_speed` m/s, with
/// `dt` seconds per step: its last step is shorter than `standing_speed * dt` metres. A
/// history of fewer than two positions has no speed and is not standing.
pub fn is_standing(observed: &[[f64; 2]], standing_speed: f64, dt: f64) -> bool {
    match observed {
        [.., p, q] => (q[0] - p[0]).hypot(q[1] - p[1]) < standing_speed * dt,
        _ => false,
    }
}

/// Replaces `positions[i]` (the decoded world positions of target `i`) by constant velocity
/// where `targets[i]` is standing under `config.standing_speed`; nothing where the config has
/// none. An error where the counts of targets and predictions differ.
pub fn predict_standing(
    config: &Config,
    targets: &[&AgentHistory],
    positions: &mut [Vec<[f64; 2]>],
) -> Result<()> {
    let Some(speed) = config.standing_speed else {
        return Ok(());
    };
    if targets.len() != positions.len() {
        return Err(Error::invalid(
            "standing_speed",
            format!(
                "{} targets and {} predictions",
                targets.len(),
                positions.len()
            ),
        ));
    }
    for (agent, p) in targets.iter().zip(positions.iter_mut()) {
        if is_standing(&agent.positions, speed, config.dt) {
            *p = constant_velocity(&agent.positions, p.len());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::AgentId;

    fn agent(positions: Vec<[f64; 2]>) -> AgentHistory {
        AgentHistory {
            id: AgentId::from(1),
            positions,
            width: 0.5,
        }
    }

    #[test]
    fn a_standing_target_gets_constant_velocity_and_a_moving_one_keeps_its_maps() {
        let config = Config {
            standing_speed: Some(0.1),
            ..Config::compact()
        };
        // dt 0.4: 0.1 m/s is a step of 0.04 m.
        let still = agent(vec![[1.0, 2.0], [1.0, 2.0], [1.03, 2.0]]);
        let walking = agent(vec![[0.0, 0.0], [0.5, 0.0]]);
        let decoded = vec![vec![[9.0, 9.0]; 3], vec![[7.0, 7.0]; 3]];
        let mut p = decoded.clone();
        predict_standing(&config, &[&still, &walking], &mut p).unwrap();
        let close =
            |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12;
        for (k, q) in p[0].iter().enumerate() {
            assert!(close(*q, [1.03 + 0.03 * (k + 1) as f64, 2.0]), "{q:?}");
        }
        assert_eq!(p[1], decoded[1]);
        // Without the key every target keeps its decoded positions.
        let mut q = decoded.clone();
        predict_standing(&Config::compact(), &[&still, &walking], &mut q).unwrap();
        assert_eq!(q, decoded);
    }

    #[test]
    fn the_threshold_is_strict_and_a_single_position_is_not_standing() {
        // A step of exactly standing_speed * dt is moving (0.1 * 0.5 is 0.05 exactly in f64).
        assert!(!is_standing(&[[0.0, 0.0], [0.05, 0.0]], 0.1, 0.5));
        assert!(is_standing(&[[0.0, 0.0], [0.0499, 0.0]], 0.1, 0.5));
        assert!(!is_standing(&[[0.0, 0.0]], 0.1, 0.5));
        assert!(!is_standing(&[], 0.1, 0.5));
    }

    #[test]
    fn mismatched_counts_are_an_error() {
        let config = Config {
            standing_speed: Some(0.1),
            ..Config::compact()
        };
        let a = agent(vec![[0.0, 0.0], [0.0, 0.0]]);
        let mut p = vec![vec![[0.0, 0.0]; 12]; 2];
        let err = predict_standing(&config, &[&a], &mut p)
            .unwrap_err()
            .to_string();
        assert!(err.contains("1 targets and 2 predictions"), "{err}");
    }
}
