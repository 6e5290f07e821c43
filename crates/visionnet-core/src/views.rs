//! Test-time view averaging: a predictor run on other views of the same scene, each
//! prediction mapped back to the world, and the views averaged target by target. The weights
//! and the network are unchanged; only the work grows (one forward pass per view).
//!
//! Two kinds of view, both exact symmetries of the target frame's geometry (SPEC §3):
//! - **Mirror** (`y -> -y`): every target frame is heading-aligned, so the mirrored scene is,
//!   in each target's frame, the original reflected across the heading axis (left and right
//!   swapped). Its prediction is mirrored back.
//! - **Turns of standing targets**: a target whose last observed step is shorter than
//!   `turn_standing * dt` metres has, as its frame's heading, the direction of its last movement
//!   above 1 mm (SPEC §2), which for someone standing still is jitter. Its observed positions
//!   are turned about its last position by 90, 180 and 270 degrees, which turns its frame by
//!   the same angle (its own history looks the same in it; its neighbours are seen from the
//!   three other sides), and each prediction is turned back. Moving targets keep their one
//!   frame. The turns are exact (coordinates swapped and negated, no rounding).
//!
//! With both, a standing target averages eight predictions and a moving one two.
//! Maps (for MSE) come from the unturned views: the mirrored prediction's maps, reflected
//! across the grid's `y` axis (column `w` ↔ `W - 1 - w`, exact because the grid is symmetric
//! in `y`), averaged with the direct ones cell by cell.

use ndarray::{Axis, Zip};

use crate::data::AgentHistory;
use crate::error::{Error, Result};
use crate::predictor::{Prediction, Predictor};

/// `inner` averaged over the views chosen (with neither, `inner` itself, at no extra cost).
pub struct ViewAverage<'a> {
    inner: &'a dyn Predictor,
    /// Average each prediction with the mirrored scene's.
    mirror: bool,
    /// Turn the targets whose last observed speed is below this (m/s).
    turn_standing: Option<f64>,
    /// Seconds per observed step (the model's `dt`), for the speed.
    dt: f64,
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

/// `d` turned by `quarter * 90` degrees counter-clockwise (exact).
fn turn(d: [f64; 2], quarter: usize) -> [f64; 2] {
    match quarter % 4 {
        0 => d,
        1 => [-d[1], d[0]],
        2 => [-d[0], -d[1]],
        _ => [d[1], -d[0]],
    }
}

/// `p` turned about `centre` by `quarter * 90` degrees.
fn turn_about(p: [f64; 2], centre: [f64; 2], quarter: usize) -> [f64; 2] {
    let d = turn([p[0] - centre[0], p[1] - centre[1]], quarter);
    [centre[0] + d[0], centre[1] + d[1]]
}

/// `direct[i][t] = (direct[i][t] + mirror(mirrored[i][t])) / 2`: world positions predicted
/// for the agents and for [`mirror_agents`] of them, in the same order.
pub fn average_with_mirror(direct: &mut [Vec<[f64; 2]>], mirrored: &[Vec<[f64; 2]>]) -> Result<()> {
    check_shapes(direct, mirrored, "its mirror")?;
    for (d, m) in direct.iter_mut().zip(mirrored) {
        for (p, q) in d.iter_mut().zip(m) {
            *p = [0.5 * (p[0] + q[0]), 0.5 * (p[1] - q[1])];
        }
    }
    Ok(())
}

fn check_shapes(a: &[Vec<[f64; 2]>], b: &[Vec<[f64; 2]>], what: &str) -> Result<()> {
    if a.len() != b.len() {
        return Err(Error::invalid(
            "view average",
            format!(
                "{} predictions for the scene, {} for {what}",
                a.len(),
                b.len()
            ),
        ));
    }
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        if x.len() != y.len() {
            return Err(Error::invalid(
                "view average",
                format!("agent {i}: {} steps, {} for {what}", x.len(), y.len()),
            ));
        }
    }
    Ok(())
}

impl<'a> ViewAverage<'a> {
    /// `inner` averaged over the mirror (when `mirror`) and the turns of the targets slower
    /// than `turn_standing` m/s (when given; a positive speed), `dt` seconds per step.
    pub fn new(
        inner: &'a dyn Predictor,
        mirror: bool,
        turn_standing: Option<f64>,
        dt: f64,
    ) -> Result<Self> {
        if let Some(v) = turn_standing {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(
                    "turn_standing",
                    format!("{v}: must be a positive speed in m/s"),
                ));
            }
        }
        if !(dt.is_finite() && dt > 0.0) {
            return Err(Error::invalid("dt", format!("{dt}: must be positive")));
        }
        Ok(Self {
            inner,
            mirror,
            turn_standing,
            dt,
        })
    }

    /// Which agents are standing (last observed speed below `turn_standing`).
    pub fn standing(&self, agents: &[AgentHistory]) -> Vec<bool> {
        agents
            .iter()
            .map(|a| {
                self.turn_standing
                    .is_some_and(|v| crate::standing::is_standing(&a.positions, v, self.dt))
            })
            .collect()
    }

    /// The average over the views, given `direct`, `inner`'s own prediction for `agents`
    /// (for a caller that has it already; [`Predictor::predict`] makes it first).
    pub fn average(
        &self,
        agents: &[AgentHistory],
        direct: Prediction,
        t_future: usize,
    ) -> Result<Prediction> {
        let mut out = self.with_mirror(agents, direct, t_future)?;
        // Averaged positions are no longer decoded from one set of logits.
        if self.mirror || self.turn_standing.is_some() {
            if let Some(maps) = out.maps.as_mut() {
                maps.logits = None;
            }
        }
        let standing: Vec<usize> = self
            .standing(agents)
            .iter()
            .enumerate()
            .filter_map(|(i, &s)| s.then_some(i))
            .collect();
        if standing.is_empty() {
            return Ok(out);
        }
        if out.positions.len() != agents.len() {
            return Err(Error::invalid(
                "view average",
                format!(
                    "{} predictions for {} agents",
                    out.positions.len(),
                    agents.len()
                ),
            ));
        }
        let mut sums: Vec<Vec<[f64; 2]>> =
            standing.iter().map(|&i| out.positions[i].clone()).collect();
        for quarter in 1..4 {
            let mut turned = agents.to_vec();
            for &i in &standing {
                let last = *agents[i]
                    .positions
                    .last()
                    .expect("a standing agent has positions");
                for p in &mut turned[i].positions {
                    *p = turn_about(*p, last, quarter);
                }
            }
            // Only the standing targets are predicted in the turned views.
            let p = self.turned_targets(&turned, &standing, t_future)?;
            check_shapes(&sums, &p, "a turned view")?;
            for ((sum, q), &i) in sums.iter_mut().zip(&p).zip(&standing) {
                let last = *agents[i]
                    .positions
                    .last()
                    .expect("a standing agent has positions");
                for (s, q) in sum.iter_mut().zip(q) {
                    let back = turn_about(*q, last, 4 - quarter);
                    *s = [s[0] + back[0], s[1] + back[1]];
                }
            }
        }
        for (sum, &i) in sums.into_iter().zip(&standing) {
            out.positions[i] = sum.into_iter().map(|s| [s[0] / 4.0, s[1] / 4.0]).collect();
        }
        Ok(out)
    }

    /// `direct`, averaged with the mirrored scene's prediction when `mirror`.
    fn with_mirror(
        &self,
        agents: &[AgentHistory],
        mut direct: Prediction,
        t_future: usize,
    ) -> Result<Prediction> {
        if !self.mirror {
            return Ok(direct);
        }
        let mirrored = self.inner.predict(&mirror_agents(agents), t_future)?;
        average_with_mirror(&mut direct.positions, &mirrored.positions)?;
        if let (Some(maps), Some(mirror_maps)) = (direct.maps.as_mut(), mirrored.maps.as_ref()) {
            if maps.maps.shape() != mirror_maps.maps.shape() {
                return Err(Error::invalid(
                    "view average",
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

    /// The positions of `targets` in one turned view (with its mirror when `mirror`).
    fn turned_targets(
        &self,
        agents: &[AgentHistory],
        targets: &[usize],
        t_future: usize,
    ) -> Result<Vec<Vec<[f64; 2]>>> {
        let mut direct = self.inner.predict_targets(agents, targets, t_future)?;
        if self.mirror {
            let mirrored = self
                .inner
                .predict_targets(&mirror_agents(agents), targets, t_future)?;
            average_with_mirror(&mut direct, &mirrored)?;
        }
        Ok(direct)
    }
}

impl Predictor for ViewAverage<'_> {
    fn name(&self) -> String {
        let mut name = self.inner.name();
        if self.mirror {
            name += "+mirror";
        }
        if let Some(v) = self.turn_standing {
            name += &format!("+turns<{v}m/s");
        }
        name
    }

    fn predict(&self, agents: &[AgentHistory], t_future: usize) -> Result<Prediction> {
        let direct = self.inner.predict(agents, t_future)?;
        self.average(agents, direct, t_future)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::ConstantVelocity;
    use crate::scene::tests::line as agent;

    /// A predictor that is neither mirror- nor turn-symmetric: it drifts every agent by one
    /// metre a step towards world `+y`.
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

    fn views(inner: &dyn Predictor, mirror: bool, turn_standing: Option<f64>) -> ViewAverage<'_> {
        ViewAverage::new(inner, mirror, turn_standing, 0.4).unwrap()
    }

    #[test]
    fn bad_settings_and_a_short_direct_prediction_are_errors() {
        for v in [0.0, -0.1, f64::NAN, f64::INFINITY] {
            let err = ViewAverage::new(&ConstantVelocity, false, Some(v), 0.4)
                .err()
                .expect("refused");
            assert!(err.to_string().contains("turn_standing"), "{err}");
        }
        assert!(ViewAverage::new(&ConstantVelocity, true, None, 0.0).is_err());
        let agents = [
            agent(1, [0.0, 0.0], [0.0, 0.0]),
            agent(2, [1.0, 0.0], [0.0, 0.0]),
        ];
        let one = Prediction::positions(vec![vec![[0.0, 0.0]; 3]]);
        let err = views(&ConstantVelocity, false, Some(0.1))
            .average(&agents, one, 3)
            .unwrap_err();
        assert!(
            err.to_string().contains("1 predictions for 2 agents"),
            "{err}"
        );
    }

    #[test]
    fn no_views_is_the_inner_prediction() {
        let agents = [
            agent(1, [0.0, 0.0], [0.0, 0.0]),
            agent(2, [1.0, 0.0], [0.3, 0.0]),
        ];
        let v = views(&Drift, false, None);
        assert_eq!(v.name(), "drift");
        assert_eq!(
            v.predict(&agents, 3).unwrap().positions,
            Drift.predict(&agents, 3).unwrap().positions
        );
    }

    #[test]
    fn constant_velocity_is_its_own_view_average() {
        // One walker, one standing agent with a little jitter.
        let mut still = agent(2, [2.0, -1.0], [0.0, 0.0]);
        still.positions[6] = [2.01, -1.0];
        still.positions[7] = [2.0, -0.99];
        let agents = [agent(1, [0.0, 1.0], [0.3, 0.1]), still];
        let direct = ConstantVelocity.predict(&agents, 12).unwrap();
        for (mirror, turns) in [(true, None), (false, Some(0.1)), (true, Some(0.1))] {
            let v = views(&ConstantVelocity, mirror, turns);
            assert_eq!(v.standing(&agents), [false, turns.is_some()]);
            let averaged = v.predict(&agents, 12).unwrap();
            for (d, a) in direct.positions.iter().zip(&averaged.positions) {
                for (p, q) in d.iter().zip(a) {
                    assert!((p[0] - q[0]).abs() < 1e-12 && (p[1] - q[1]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn a_sideways_drift_cancels_in_the_mirror_and_turns_cancel_any_drift() {
        let agents = [
            agent(7, [1.0, 2.0], [0.5, 0.0]),
            agent(8, [0.0, 0.0], [0.0, 0.0]),
        ];
        let mirrored = views(&Drift, true, None).predict(&agents, 3).unwrap();
        // Drift moves +1 per step; on the mirror it moves +1 in mirrored y, -1 once mirrored
        // back: the average stands still at the last observed position.
        for p in &mirrored.positions[0] {
            assert_eq!(*p, [4.5, 2.0]);
        }
        // Turns alone: the walker keeps its drift, the standing agent's four views point
        // four ways and cancel.
        let turned = views(&Drift, false, Some(0.1)).predict(&agents, 3).unwrap();
        assert_eq!(turned.positions[0], [[4.5, 3.0], [4.5, 4.0], [4.5, 5.0]]);
        for p in &turned.positions[1] {
            assert!(p[0].abs() < 1e-12 && p[1].abs() < 1e-12, "{p:?}");
        }
        assert_eq!(
            views(&Drift, true, Some(0.1)).name(),
            "drift+mirror+turns<0.1m/s"
        );
    }

    #[test]
    fn turns_are_exact() {
        let (p, c) = ([1.25, -3.5], [0.75, 2.0]);
        for q in 0..4 {
            assert_eq!(turn_about(turn_about(p, c, q), c, 4 - q), p);
        }
        assert_eq!(turn([1.0, 2.0], 1), [-2.0, 1.0]);
    }
}
