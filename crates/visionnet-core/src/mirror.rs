//! Mirror averaging: a predictor run on the scene and on its mirror image (`y -> -y`), the
//! second prediction mirrored back, and the two averaged.
//!
//! Every target frame is heading-aligned (SPEC §3), so the mirrored scene is, in each target's
//! frame, the original reflected across the heading axis: the network sees the same scene
//! with left and right swapped. The average of the two views is a test-time ensemble of the
//! same weights; nothing in the network changes.
//!
//! Maps (for MSE) are averaged too: the mirrored prediction's maps, reflected across the
//! grid's `y` axis (column `w` ↔ `W - 1 - w`, exact because the grid is symmetric in `y`),
//! are averaged with the original's, cell by cell.

use ndarray::{Axis, Zip};

use crate::error::{Error, Result};
use crate::evaluate::{Prediction, Predictor};
use crate::scene::AgentHistory;

/// `inner`'s prediction averaged with its mirrored prediction, mirrored back.
pub struct MirrorAverage<'a> {
    pub inner: &'a dyn Predictor,
}

/// The agents reflected across the world's `x` axis (`y -> -y`).
pub fn mirror_agents(agents: &[AgentHistory]) -> Vec<AgentHistory> {
    agents
        .iter()
        .map(|a| AgentHistory {
            positions: a.positions.iter().map(|p| [p[0], -p[1]]).collect(),
            ..a.clone()
        })
        .collect()
}

/// `direct[i][t] = (direct[i][t] + mirror(mirrored[i][t])) / 2`: world positions predicted
/// for the agents and for [`mirror_agents`] of them, in the same order.
pub fn average_with_mirror(direct: &mut [Vec<[f64; 2]>], mirrored: &[Vec<[f64; 2]>]) -> Result<()> {
    if mirrored.len() != direct.len() {
        return Err(Error::invalid(
            "mirror average",
            format!(
                "{} predictions for the scene, {} for its mirror",
                direct.len(),
                mirrored.len()
            ),
        ));
    }
    for (i, (d, m)) in direct.iter_mut().zip(mirrored).enumerate() {
        if d.len() != m.len() {
            return Err(Error::invalid(
                "mirror average",
                format!("agent {i}: {} steps, {} for the mirror", d.len(), m.len()),
            ));
        }
        for (p, q) in d.iter_mut().zip(m) {
            *p = [0.5 * (p[0] + q[0]), 0.5 * (p[1] - q[1])];
        }
    }
    Ok(())
}

impl Predictor for MirrorAverage<'_> {
    fn name(&self) -> String {
        format!("{}+mirror", self.inner.name())
    }

    fn predict(&self, agents: &[AgentHistory], t_future: usize) -> Result<Prediction> {
        let mut direct = self.inner.predict(agents, t_future)?;
        let mirrored = self.inner.predict(&mirror_agents(agents), t_future)?;
        average_with_mirror(&mut direct.positions, &mirrored.positions)?;
        if let (Some(maps), Some(mirror_maps)) = (direct.maps.as_mut(), mirrored.maps.as_ref()) {
            if maps.maps.shape() != mirror_maps.maps.shape() {
                return Err(Error::invalid(
                    "mirror average",
                    "the mirrored scene's maps have another shape",
                ));
            }
            let mut reflected = mirror_maps.maps.view();
            reflected.invert_axis(Axis(3));
            Zip::from(&mut maps.maps)
                .and(&reflected)
                .for_each(|a, &b| *a = 0.5 * (*a + b));
        }
        Ok(direct)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::ConstantVelocity;

    fn agent(id: i64, start: [f64; 2], step: [f64; 2]) -> AgentHistory {
        AgentHistory {
            id,
            positions: (0..8)
                .map(|k| [start[0] + step[0] * k as f64, start[1] + step[1] * k as f64])
                .collect(),
            width: 0.5,
        }
    }

    /// A predictor that treats left and right differently: it drifts every agent towards
    /// `+y`.
    struct Drift;
    impl Predictor for Drift {
        fn name(&self) -> String {
            "drift".into()
        }
        fn predict(&self, agents: &[AgentHistory], t: usize) -> Result<Prediction> {
            Ok(Prediction::positions(
                agents
                    .iter()
                    .map(|a| {
                        let last = *a.positions.last().unwrap();
                        (1..=t).map(|k| [last[0], last[1] + k as f64]).collect()
                    })
                    .collect(),
            ))
        }
    }

    #[test]
    fn a_mirror_symmetric_predictor_is_unchanged() {
        let agents = [
            agent(1, [0.0, 1.0], [0.3, 0.1]),
            agent(2, [2.0, -1.0], [-0.2, 0.4]),
        ];
        let direct = ConstantVelocity.predict(&agents, 12).unwrap();
        let averaged = MirrorAverage {
            inner: &ConstantVelocity,
        }
        .predict(&agents, 12)
        .unwrap();
        for (d, a) in direct.positions.iter().zip(&averaged.positions) {
            for (p, q) in d.iter().zip(a) {
                assert!((p[0] - q[0]).abs() < 1e-12 && (p[1] - q[1]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn a_sideways_bias_cancels() {
        let agents = [agent(7, [1.0, 2.0], [0.5, 0.0])];
        let averaged = MirrorAverage { inner: &Drift }.predict(&agents, 3).unwrap();
        // Drift moves +1 per step; on the mirror it moves +1 in mirrored y, -1 once mirrored
        // back: the average stands still at the last observed position.
        for p in &averaged.positions[0] {
            assert_eq!(*p, [4.5, 2.0]);
        }
        assert_eq!(MirrorAverage { inner: &Drift }.name(), "drift+mirror");
    }
}
