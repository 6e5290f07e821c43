//! Constant-velocity and linear baselines (SPEC §7).
//!
//! - Constant velocity: the last observed step repeated.
//! - Linear: `x` and `y` each fitted against time by least squares over the observed points,
//!   then extrapolated.
//!
//! Both work in world coordinates and implement [`Predictor`], so the evaluator scores them
//! exactly like the network.

use crate::data::AgentHistory;
use crate::error::Result;
use crate::predictor::{Prediction, Predictor};

/// The last observed step repeated `t_future` times.
pub fn constant_velocity(observed: &[[f64; 2]], t_future: usize) -> Vec<[f64; 2]> {
    let Some(&last) = observed.last() else {
        return Vec::new();
    };
    let step = match observed.len() {
        0 | 1 => [0.0, 0.0],
        n => [last[0] - observed[n - 2][0], last[1] - observed[n - 2][1]],
    };
    (1..=t_future)
        .map(|k| [last[0] + step[0] * k as f64, last[1] + step[1] * k as f64])
        .collect()
}

/// Least-squares line through the observed points (time = step index), extrapolated.
pub fn linear(observed: &[[f64; 2]], t_future: usize) -> Vec<[f64; 2]> {
    let n = observed.len();
    if n < 2 {
        return constant_velocity(observed, t_future);
    }
    let nf = n as f64;
    let t_mean = (nf - 1.0) / 2.0;
    let mean = |k: usize| observed.iter().map(|p| p[k]).sum::<f64>() / nf;
    let (mx, my) = (mean(0), mean(1));
    let mut stt = 0.0;
    let (mut stx, mut sty) = (0.0, 0.0);
    for (t, p) in observed.iter().enumerate() {
        let dt = t as f64 - t_mean;
        stt += dt * dt;
        stx += dt * (p[0] - mx);
        sty += dt * (p[1] - my);
    }
    let (bx, by) = (stx / stt, sty / stt);
    (n..n + t_future)
        .map(|t| {
            let dt = t as f64 - t_mean;
            [mx + bx * dt, my + by * dt]
        })
        .collect()
}

/// The constant-velocity baseline as a [`Predictor`].
#[derive(Debug, Clone, Copy, Default)]
pub struct ConstantVelocity;

/// The linear least-squares baseline as a [`Predictor`].
#[derive(Debug, Clone, Copy, Default)]
pub struct Linear;

impl Predictor for ConstantVelocity {
    fn name(&self) -> String {
        "constant velocity".into()
    }

    fn predict(&self, agents: &[AgentHistory], t_future: usize) -> Result<Prediction> {
        Ok(Prediction::positions(
            agents
                .iter()
                .map(|a| constant_velocity(&a.positions, t_future))
                .collect(),
        ))
    }
}

impl Predictor for Linear {
    fn name(&self) -> String {
        "linear".into()
    }

    fn predict(&self, agents: &[AgentHistory], t_future: usize) -> Result<Prediction> {
        Ok(Prediction::positions(
            agents
                .iter()
                .map(|a| linear(&a.positions, t_future))
                .collect(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_lines_are_exact() {
        let obs: Vec<[f64; 2]> = (0..8)
            .map(|t| [1.0 + 0.5 * t as f64, -2.0 + 0.25 * t as f64])
            .collect();
        for pred in [constant_velocity(&obs, 12), linear(&obs, 12)] {
            assert_eq!(pred.len(), 12);
            for (k, p) in pred.iter().enumerate() {
                let t = (8 + k) as f64;
                assert!((p[0] - (1.0 + 0.5 * t)).abs() < 1e-12, "{p:?}");
                assert!((p[1] - (-2.0 + 0.25 * t)).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn linear_averages_noise_and_cv_follows_the_last_step() {
        let obs = [[0.0, 0.0], [1.0, 1.0], [2.0, 0.0], [3.0, 1.0]];
        let l = linear(&obs, 1)[0];
        assert!(
            (l[0] - 4.0).abs() < 1e-12 && (l[1] - 1.0).abs() < 1e-12,
            "{l:?}"
        );
        assert_eq!(constant_velocity(&obs, 2), vec![[4.0, 2.0], [5.0, 3.0]]);
        assert_eq!(constant_velocity(&[[1.0, 1.0]], 1), vec![[1.0, 1.0]]);
        assert!(constant_velocity(&[], 3).is_empty());
    }
}
