//! The decoded positions mixed with constant velocity step by step (config `cv_blend`,
//! format version 6; docs/DESIGN.md "Mixing with constant velocity").
//!
//! With `cv_blend = [w_1, ..., w_T]`, future step `t` of every target is
//! `w_t p_t + (1 - w_t) c_t`: `p_t` the position decoded from its maps and `c_t` constant
//! velocity's ([`constant_velocity`]); a target standing still under `standing_speed`
//! ([`crate::standing`]) takes `c_t` itself. The network's first steps are limited by the decoder's sub-cell
//! precision (0.25 m cells) while the extrapolation of the last observed step is within a few
//! centimetres there; its later steps know about turns, slowing down and other people, which
//! constant velocity does not. On every fold's val files the mix beat both at every step but
//! the first, where constant velocity alone was best (docs/training.md, Round 10). Like
//! `standing_speed`, a decoding setting chosen on val by `visionnet_ref.cv_blend`: the maps
//! are unchanged (`--maps`, the NLL), and mode 1 of `--modes` follows the positions.

use crate::baselines::constant_velocity;
use crate::config::Config;
use crate::data::AgentHistory;
use crate::error::{Error, Result};
use crate::standing::is_standing;

/// The decoding settings that take constant velocity, applied to `positions[i]` (target
/// `i`'s decoded world positions, `T` steps) in one pass: a target standing still under
/// `standing_speed` ([`crate::standing`]) takes constant velocity's positions, every other
/// target is mixed with them by `cv_blend`; nothing where the config has neither. What every
/// decoded prediction goes through (`predict`, `eval`, the bindings). An error where the
/// counts of targets and predictions, or a prediction's steps and the weights, differ.
pub fn constant_velocity_decoding(
    config: &Config,
    targets: &[&AgentHistory],
    positions: &mut [Vec<[f64; 2]>],
) -> Result<()> {
    if config.standing_speed.is_none() && config.cv_blend.is_none() {
        return Ok(());
    }
    if targets.len() != positions.len() {
        return Err(Error::invalid(
            "prediction",
            format!(
                "{} targets and {} predictions",
                targets.len(),
                positions.len()
            ),
        ));
    }
    for (i, (agent, p)) in targets.iter().zip(positions.iter_mut()).enumerate() {
        if let Some(weights) = config.cv_blend.as_ref().filter(|w| w.len() != p.len()) {
            return Err(Error::invalid(
                "cv_blend",
                format!(
                    "{} weights, and target {i} has {} predicted steps",
                    weights.len(),
                    p.len()
                ),
            ));
        }
        if config
            .standing_speed
            .is_some_and(|v| is_standing(&agent.positions, v, config.dt))
        {
            *p = constant_velocity(&agent.positions, p.len());
        } else if let Some(weights) = &config.cv_blend {
            mix(weights, &constant_velocity(&agent.positions, p.len()), p);
        }
    }
    Ok(())
}

/// `p[t] = w_t p[t] + (1 - w_t) cv[t]`, `weights` the decoded positions' share at each step
/// ([`Config::cv_blend`]; as long as `p`). A `cv` of another length (a target with no
/// observed position has nothing to extrapolate) leaves `p` as it is.
fn mix(weights: &[f64], cv: &[[f64; 2]], p: &mut [[f64; 2]]) {
    if cv.len() != p.len() {
        return;
    }
    for ((q, c), &w) in p.iter_mut().zip(cv).zip(weights) {
        for k in 0..2 {
            q[k] = w * q[k] + (1.0 - w) * c[k];
        }
    }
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
    fn weights_of_one_keep_the_maps_zero_give_constant_velocity_and_between_mix() {
        // Walking +x at 1 m a step; the decoded path goes +y from the last position.
        let a = agent((0..8).map(|i| [i as f64, 0.0]).collect());
        let decoded: Vec<[f64; 2]> = (1..=3).map(|t| [7.0, t as f64]).collect();
        let mut p = vec![decoded.clone()];
        let config = Config {
            cv_blend: Some(vec![0.0, 1.0, 0.25]),
            ..Config::compact()
        };
        constant_velocity_decoding(&config, &[&a], &mut p).unwrap();
        assert_eq!(p[0][0], [8.0, 0.0]);
        assert_eq!(p[0][1], decoded[1]);
        // 0.25 (7, 3) + 0.75 (10, 0).
        assert_eq!(p[0][2], [9.25, 0.75]);
    }

    #[test]
    fn a_config_without_the_blend_leaves_the_positions_and_bad_shapes_are_errors() {
        let a = agent(vec![[0.0, 0.0], [1.0, 0.0]]);
        let decoded = vec![vec![[5.0, 5.0], [6.0, 6.0]]];
        let mut p = decoded.clone();
        let config = Config {
            t_pred: 10,
            ..Config::compact()
        };
        constant_velocity_decoding(&config, &[&a], &mut p).unwrap();
        assert_eq!(p, decoded);
        let blend = |weights: Vec<f64>| Config {
            cv_blend: Some(weights),
            ..config.clone()
        };
        let err = constant_velocity_decoding(&blend(vec![0.5]), &[&a], &mut p).unwrap_err();
        assert!(err.to_string().contains("cv_blend"), "{err}");
        let err = constant_velocity_decoding(&blend(vec![0.5, 0.5]), &[], &mut p).unwrap_err();
        assert!(err.to_string().contains("1 predictions"), "{err}");
    }

    #[test]
    fn a_standing_target_stays_constant_velocity_under_any_blend() {
        let still = agent(vec![[2.0, 1.0]; 8]);
        let config = Config {
            standing_speed: Some(0.1),
            cv_blend: Some(vec![0.3; 12]),
            ..Config::compact()
        };
        let mut p = vec![vec![[9.0, 9.0]; 12]];
        constant_velocity_decoding(&config, &[&still], &mut p).unwrap();
        assert_eq!(p[0], vec![[2.0, 1.0]; 12]);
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
        constant_velocity_decoding(&config, &[&still, &walking], &mut p).unwrap();
        let close =
            |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12;
        for (k, q) in p[0].iter().enumerate() {
            assert!(close(*q, [1.03 + 0.03 * (k + 1) as f64, 2.0]), "{q:?}");
        }
        assert_eq!(p[1], decoded[1]);
        // Without the key every target keeps its decoded positions.
        let mut q = decoded.clone();
        constant_velocity_decoding(&Config::compact(), &[&still, &walking], &mut q).unwrap();
        assert_eq!(q, decoded);
    }

    #[test]
    fn mismatched_counts_are_an_error() {
        let config = Config {
            standing_speed: Some(0.1),
            ..Config::compact()
        };
        let a = agent(vec![[0.0, 0.0], [0.0, 0.0]]);
        let mut p = vec![vec![[0.0, 0.0]; 12]; 2];
        let err = constant_velocity_decoding(&config, &[&a], &mut p)
            .unwrap_err()
            .to_string();
        assert!(err.contains("1 targets and 2 predictions"), "{err}");
    }
}
