//! VisionNet: the interaction network (Eq. 14-18) and the prediction network (Eq. 19-21),
//! loaded from one weights file (SPEC §8).
//!
//! ```no_run
//! use visionnet_core::model::VisionNet;
//! let model = VisionNet::from_file("weights/visionnet-compact.safetensors".as_ref())?;
//! println!("{} cells over {} m", model.config().grid, model.config().extent_m);
//! # Ok::<(), visionnet_core::Error>(())
//! ```

use std::path::Path;

use ndarray::Array4;

use crate::config::Config;
use crate::error::Result;
use crate::inputs::NetworkInputs;
use crate::interaction::InteractionNetwork;
use crate::prediction::PredictionNetwork;
use crate::weights::WeightStore;

/// What one forward pass returns for `N` targets, each `[N, T, H, W]`.
#[derive(Debug, Clone)]
pub struct Outputs {
    /// `Decode_p` logits, before the sigmoid (read by the decoder of SPEC §7 and `L_ce`).
    pub logits: Array4<f32>,
    /// Predicted OGMs `Ô = σ(logits)`.
    pub ogm: Array4<f32>,
    /// Global drivable spaces `D` (absent without an interaction network).
    pub gdas: Option<Array4<f32>>,
    /// Mask `M_c` (absent without an interaction network).
    pub mask: Option<Array4<f32>>,
}

pub struct VisionNet {
    config: Config,
    training: serde_json::Value,
    format_version: u32,
    parameter_counts: Vec<(String, usize)>,
    interaction: Option<InteractionNetwork>,
    prediction: PredictionNetwork,
}

impl VisionNet {
    /// Loads a weights file.
    pub fn from_file(path: &Path) -> Result<Self> {
        Self::from_store(WeightStore::from_file(path)?)
    }

    /// Loads a weights file held in memory; `name` names it in errors.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        Self::from_store(WeightStore::from_bytes(bytes, name)?)
    }

    /// Builds the model from decoded weights; fails on any missing, extra or misshapen tensor.
    pub fn from_store(store: WeightStore) -> Result<Self> {
        let config = store.config().clone();
        let root = store.root();
        let interaction = config
            .has_interaction()
            .then(|| InteractionNetwork::load(&root.pp("interaction"), &config))
            .transpose()?;
        let prediction = PredictionNetwork::load(&root.pp("prediction"), &config)?;
        store.finish()?;
        let mut parameter_counts = Vec::new();
        if interaction.is_some() {
            parameter_counts.push((
                "interaction".to_string(),
                store.count_parameters("interaction."),
            ));
        }
        parameter_counts.push((
            "prediction".to_string(),
            store.count_parameters("prediction."),
        ));
        Ok(Self {
            training: store.training().clone(),
            format_version: store.format_version(),
            config,
            parameter_counts,
            interaction,
            prediction,
        })
    }

    /// The kernel plan: every convolution and transposed convolution of the model, its
    /// input size on the grid of the weights file, and the algorithm it runs there at the
    /// level the kernels run at ([`crate::kernels::plan`]), in the order of the networks.
    pub fn kernel_plan(&self) -> Result<Vec<crate::kernels::plan::LayerPlan>> {
        let mut out = Vec::new();
        if let Some(interaction) = &self.interaction {
            interaction.plan(self.config.grid, &mut out)?;
        }
        self.prediction.plan(self.config.grid, &mut out)?;
        Ok(out)
    }

    /// The model's hyper-parameters.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The `training` metadata of the weights file.
    pub fn training(&self) -> &serde_json::Value {
        &self.training
    }

    /// The `format_version` of the weights file.
    pub fn format_version(&self) -> u32 {
        self.format_version
    }

    /// Learned parameters per network (`interaction`, `prediction`), BatchNorm statistics excluded.
    pub fn parameter_counts(&self) -> Vec<(String, usize)> {
        self.parameter_counts.clone()
    }

    /// One forward pass over a batch of targets. Runs on the current rayon pool; wrap it in
    /// `pool.install` (see [`crate::threads::build_pool`]) to choose the thread count.
    pub fn forward(&self, inputs: &NetworkInputs) -> Result<Outputs> {
        // The rasters Eq. 14's pass reads in full are checked for NaN and infinity there.
        let checked_later = self
            .interaction
            .as_ref()
            .map(|i| i.rasters_read())
            .unwrap_or_default();
        crate::stage!(
            "validate",
            inputs.validate_except(self.config.t_obs, self.config.grid, checked_later)
        )?;
        // The interaction network (GDAS) and the target-only work (the mask, Encode_p) are
        // independent: run them side by side, so small scenes keep every thread busy.
        let (gdas, mask, z_p) = match &self.interaction {
            Some(interaction) => {
                let (gdas, own) = rayon::join(
                    || interaction.forward(inputs),
                    || -> Result<_> {
                        let mask = self.prediction.mask(
                            inputs.basic_dis.view(),
                            inputs.noise_dis.view(),
                            &inputs.self_pair,
                        )?;
                        Ok((mask, self.prediction.encode_observed(inputs.ogm.view())?))
                    },
                );
                let (mask, z_p) = own?;
                (Some(gdas?), Some(mask), z_p)
            }
            None => (
                None,
                None,
                self.prediction.encode_observed(inputs.ogm.view())?,
            ),
        };
        let gdas_and_mask = gdas
            .as_ref()
            .zip(mask.as_ref())
            .map(|(d, m)| (d.view(), m.view()));
        let (logits, ogm) = match self.config.cv_prior {
            // The decoder writes the sigmoid beside the logits in the same pass...
            None => self
                .prediction
                .forward_encoded_with_maps(z_p, gdas_and_mask)?,
            // ...unless the prior goes in between (crate::prior): then the sigmoid after it.
            Some(g) => {
                let mut logits = self.prediction.forward_encoded(z_p, gdas_and_mask)?;
                let steps = crate::prior::last_steps(
                    &self.config,
                    inputs.features.view(),
                    &inputs.self_pair,
                )?;
                crate::stage!(
                    "prediction.cv_prior",
                    crate::prior::add_cv_prior(&self.config, g, &mut logits, &steps)
                )?;
                let mut ogm = logits.clone();
                let flat = ogm.as_slice_mut().expect("a fresh array is contiguous");
                crate::kernels::activation::sigmoid(flat);
                (logits, ogm)
            }
        };
        Ok(Outputs {
            logits,
            ogm,
            gdas,
            mask,
        })
    }
}

/// Everything one scene's prediction produces: world positions, the maps, and the frames.
#[derive(Debug, Clone)]
pub struct ScenePrediction {
    /// `positions[i][t]`: world position of agent `i` at future step `t`.
    pub positions: Vec<Vec<[f64; 2]>>,
    /// The network's maps for every agent as a target.
    pub outputs: Outputs,
    /// The network inputs the maps were computed from.
    pub inputs: NetworkInputs,
    /// The frame of each target.
    pub frames: Vec<crate::frame::TargetFrame>,
}

impl VisionNet {
    /// An error unless the model predicts `t_future` steps.
    fn check_horizon(&self, t_future: usize) -> Result<()> {
        if t_future != self.config.t_future() {
            return Err(crate::Error::Config(format!(
                "the model predicts {} steps, {t_future} were asked for",
                self.config.t_future()
            )));
        }
        Ok(())
    }

    /// Rasterises the observed histories (every agent a target, SPEC §1), runs the network
    /// and decodes the predicted OGMs to world positions (SPEC §7), people standing still by
    /// constant velocity and the positions mixed with it where the config says so
    /// ([`crate::cv_blend::constant_velocity_decoding`]). The config's `clearance` is a
    /// setting of the whole scene's final prediction, so it comes after any view average:
    /// the callers apply it ([`crate::separation::keep_apart`]; `predict`, `eval`, the
    /// bindings).
    pub fn predict_scene(&self, agents: &[crate::data::AgentHistory]) -> Result<ScenePrediction> {
        self.predict_scene_for(agents, None)
    }

    /// [`Self::predict_scene`] for the agents `targets` only (`None`: every agent), every
    /// agent still a neighbour ([`crate::scene::build_inputs_for`]).
    pub fn predict_scene_for(
        &self,
        agents: &[crate::data::AgentHistory],
        targets: Option<&[usize]>,
    ) -> Result<ScenePrediction> {
        let scene = crate::scene::build_inputs_for(&self.config, agents, targets)?;
        let outputs = self.forward(&scene.inputs)?;
        let mut positions =
            crate::decode::decode_world(&self.config, outputs.logits.view(), &scene.frames)?;
        let scene_agents: Vec<&crate::data::AgentHistory> = agents.iter().collect();
        let predicted: Vec<&crate::data::AgentHistory> = match targets {
            Some(t) => t.iter().map(|&i| scene_agents[i]).collect(),
            None => scene_agents.clone(),
        };
        crate::cv_blend::constant_velocity_decoding_among(
            &self.config,
            &predicted,
            &scene_agents,
            &mut positions,
        )?;
        Ok(ScenePrediction {
            positions,
            outputs,
            inputs: scene.inputs,
            frames: scene.frames,
        })
    }
}

impl crate::predictor::Predictor for VisionNet {
    fn name(&self) -> String {
        format!("visionnet-{}", self.config.preset)
    }

    fn predict(
        &self,
        agents: &[crate::data::AgentHistory],
        t_future: usize,
    ) -> Result<crate::predictor::Prediction> {
        self.check_horizon(t_future)?;
        if agents.is_empty() {
            return Ok(crate::predictor::Prediction::positions(Vec::new()));
        }
        let p = self.predict_scene(agents)?;
        Ok(crate::predictor::Prediction {
            positions: p.positions,
            maps: Some(crate::predictor::PredictedMaps {
                config: self.config.clone(),
                frames: p.frames,
                maps: p.outputs.ogm,
                logits: Some(p.outputs.logits),
            }),
        })
    }

    fn predict_targets(
        &self,
        agents: &[crate::data::AgentHistory],
        targets: &[usize],
        t_future: usize,
    ) -> Result<Vec<Vec<[f64; 2]>>> {
        self.check_horizon(t_future)?;
        if targets.is_empty() {
            return Ok(Vec::new());
        }
        Ok(self.predict_scene_for(agents, Some(targets))?.positions)
    }
}
