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
//!
//! With `cv_blend_crowd` (format version 9) the weights depend on the crowd as well: a
//! target with `k > 0` other targets of its scene within `cv_blend_radius` at the last
//! observed frame takes row `min(k, rows) - 1` of `cv_blend_crowd`, one with none
//! `cv_blend`. The fold models' networks learnt from scenes less crowded than some they meet,
//! and on their val files the closer the others stand, the less the decoded positions gain
//! over constant velocity (docs/training.md, Round 13).

use crate::baselines::constant_velocity;
use crate::config::Config;
use crate::data::AgentHistory;
use crate::error::{Error, Result};
use crate::standing::is_standing;

/// The decoding settings that take constant velocity, applied to `positions[i]` (target
/// `i`'s decoded world positions, `T` steps) in one pass: a target standing still under
/// `standing_speed` ([`crate::standing`]) takes constant velocity's positions, every other
/// target is mixed with them by `cv_blend` (by its crowd's row of `cv_blend_crowd`, the
/// others near counted among `targets`); nothing where the config has neither. What every
/// decoded prediction goes through (`predict`, `eval`, the bindings). An error where the
/// counts of targets and predictions, or a prediction's steps and the weights, differ.
pub fn constant_velocity_decoding(
    config: &Config,
    targets: &[&AgentHistory],
    positions: &mut [Vec<[f64; 2]>],
) -> Result<()> {
    constant_velocity_decoding_among(config, targets, targets, positions)
}

/// [`constant_velocity_decoding`] of some of a scene's agents, `targets`, among all of them,
/// `scene` (the targets among them): a target's crowd is counted among the whole scene, as
/// when every agent is predicted.
pub fn constant_velocity_decoding_among(
    config: &Config,
    targets: &[&AgentHistory],
    scene: &[&AgentHistory],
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
    let near = match (&config.cv_blend_crowd, config.cv_blend_radius) {
        (Some(_), Some(radius)) => neighbours_within(targets, scene, radius),
        _ => vec![0; targets.len()],
    };
    for (i, (agent, p)) in targets.iter().zip(positions.iter_mut()).enumerate() {
        let weights = match (&config.cv_blend_crowd, near[i]) {
            (Some(rows), k) if k > 0 && !rows.is_empty() => Some(&rows[k.min(rows.len()) - 1]),
            _ => config.cv_blend.as_ref(),
        };
        if let Some(weights) = weights.filter(|w| w.len() != p.len()) {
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
        } else if let Some(weights) = weights {
            mix(weights, &constant_velocity(&agent.positions, p.len()), p);
        }
    }
    Ok(())
}

/// For each target, how many of the scene's other agents stand within `radius` metres of it
/// (strictly) at the last observed frame: the agents of `scene` that near, less the target
/// itself (each target is one of them); a target without an observed position has none near.
pub fn neighbours_within(
    targets: &[&AgentHistory],
    scene: &[&AgentHistory],
    radius: f64,
) -> Vec<usize> {
    let last: Vec<[f64; 2]> = scene
        .iter()
        .filter_map(|a| a.positions.last().copied())
        .collect();
    targets
        .iter()
        .map(|t| match t.positions.last() {
            None => 0,
            Some(a) => last
                .iter()
                .filter(|b| (a[0] - b[0]).hypot(a[1] - b[1]) < radius)
                .count()
                .saturating_sub(1),
        })
        .collect()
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
    fn a_target_in_a_crowd_takes_the_row_of_its_neighbours() {
        // Four walkers along +x; three stand within 1 m of each other, one 5 m away.
        let walker = |y: f64, x0: f64| agent((0..8).map(|i| [x0 + i as f64, y]).collect());
        let (a, b, c, far) = (
            walker(0.0, 0.0),
            walker(0.6, 0.0),
            walker(1.2, 0.0),
            walker(5.0, 0.0),
        );
        let targets = [&a, &b, &c, &far];
        assert_eq!(neighbours_within(&targets, &targets, 1.0), vec![1, 2, 1, 0]);
        // Counted among the whole scene when only some are predicted.
        assert_eq!(neighbours_within(&[&c, &far], &targets, 1.0), vec![1, 0]);
        let config = Config {
            cv_blend: Some(vec![1.0; 3]),
            cv_blend_crowd: Some(vec![vec![0.5; 3], vec![0.0; 3]]),
            cv_blend_radius: Some(1.0),
            ..Config::compact()
        };
        // Every decoded path 1 m to the side of constant velocity's.
        let mut p: Vec<Vec<[f64; 2]>> = targets
            .iter()
            .map(|t| {
                let [x, y] = *t.positions.last().unwrap();
                (1..=3).map(|k| [x + k as f64, y + 1.0]).collect()
            })
            .collect();
        let p_before = p.clone();
        constant_velocity_decoding(&config, &targets, &mut p).unwrap();
        let side: Vec<f64> = p
            .iter()
            .zip(&targets)
            .map(|(q, t)| q[2][1] - t.positions[7][1])
            .collect();
        // One neighbour: row 0 (half way); two: row 1 (constant velocity); none: cv_blend.
        for (got, want) in side.iter().zip([0.5, 0.0, 0.5, 1.0]) {
            assert!((got - want).abs() < 1e-12, "{side:?}");
        }
        // Two or more take the last row.
        assert_eq!(
            neighbours_within(&targets, &targets, 10.0),
            vec![3, 3, 3, 3]
        );
        // The same rows for one target predicted alone among the scene.
        let mut alone = vec![p_before[1].clone()];
        constant_velocity_decoding_among(&config, &[&b], &targets, &mut alone).unwrap();
        assert_eq!(alone[0], p[1]);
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
