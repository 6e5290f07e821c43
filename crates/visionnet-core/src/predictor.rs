//! What a predictor is and what it returns: the interface the network, the baselines and the
//! test-time views share, below both the models and the evaluation protocol that scores them.

use ndarray::Array4;

use crate::config::Config;
use crate::data::AgentHistory;
use crate::error::{Error, Result};
use crate::frame::TargetFrame;

/// Predicted maps, for MSE: `maps` `[N, T, H, W]` (the sigmoid maps), drawn in `frames` on the
/// grid of `config`; `logits` (the same shape, before the sigmoid) for the modes and the NLL,
/// where the positions are the ones decoded from them (`None` once the test-time views have
/// averaged the positions, which no longer come from one set of maps).
#[derive(Debug, Clone)]
pub struct PredictedMaps {
    pub config: Config,
    pub frames: Vec<TargetFrame>,
    pub maps: Array4<f32>,
    pub logits: Option<Array4<f32>>,
}

/// What a predictor returns for the agents of one scene.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// `positions[i][t]`: world position of agent `i` at future step `t`.
    pub positions: Vec<Vec<[f64; 2]>>,
    /// The predicted occupancy maps, when the predictor makes them.
    pub maps: Option<PredictedMaps>,
}

impl Prediction {
    /// A prediction with positions only.
    pub fn positions(positions: Vec<Vec<[f64; 2]>>) -> Self {
        Self {
            positions,
            maps: None,
        }
    }
}

/// Anything that predicts future positions from observed histories.
pub trait Predictor: Sync {
    /// Name shown in reports.
    fn name(&self) -> String;
    /// Predicts `t_future` world positions for every agent of `agents` (each a target),
    /// in input order.
    fn predict(&self, agents: &[AgentHistory], t_future: usize) -> Result<Prediction>;

    /// The positions [`Self::predict`] gives the agents `targets` (indices into `agents`, in
    /// that order), every agent still seen. The default predicts all and keeps those; a
    /// predictor whose cost grows with the number of targets does less.
    fn predict_targets(
        &self,
        agents: &[AgentHistory],
        targets: &[usize],
        t_future: usize,
    ) -> Result<Vec<Vec<[f64; 2]>>> {
        let all = self.predict(agents, t_future)?;
        targets
            .iter()
            .map(|&i| {
                all.positions.get(i).cloned().ok_or_else(|| {
                    Error::invalid("targets", format!("index {i} is past the agents"))
                })
            })
            .collect()
    }
}
