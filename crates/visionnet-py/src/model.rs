//! `visionnet_py.Model`: a loaded VisionNet and its own rayon pool. Every method copies its
//! arguments into Rust values, then runs on the pool with the GIL released (`py.detach`).

use std::path::PathBuf;

use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use visionnet_core::inputs::NetworkInputs;
use visionnet_core::loss::losses;
use visionnet_core::model::{Outputs, VisionNet};
use visionnet_core::modes::prediction_modes;
use visionnet_core::predictor::{Prediction, Predictor};
use visionnet_core::scene::{build_ground_truth, build_inputs};
use visionnet_core::separation::Clearance;
use visionnet_core::threads::build_pool;
use visionnet_core::Config;

use crate::builtin::{load_network, BUILTIN_NAME};
use crate::convert::{
    config_to_py, futures, histories, index_array, json_to_py, positions_array, Dim, FloatArray,
};
use crate::errors::{value_error, IntoPyResult};
use crate::scoring::{evaluate_with, frames_to_py, inputs_to_dict, Scorer, Views};

/// Adds the maps of one forward pass to `dict` (`ogm`, `logits`, and `gdas`, `mask` when the
/// model has an interaction network).
fn outputs_into_dict(dict: &Bound<'_, PyDict>, outputs: Outputs) -> PyResult<()> {
    let py = dict.py();
    dict.set_item("ogm", outputs.ogm.into_pyarray(py))?;
    dict.set_item("logits", outputs.logits.into_pyarray(py))?;
    if let Some(gdas) = outputs.gdas {
        dict.set_item("gdas", gdas.into_pyarray(py))?;
    }
    if let Some(mask) = outputs.mask {
        dict.set_item("mask", mask.into_pyarray(py))?;
    }
    Ok(())
}

/// A VisionNet model: weights, config and a thread pool of its own.
#[pyclass(frozen, module = "visionnet_py")]
pub struct Model {
    network: VisionNet,
    pool: rayon::ThreadPool,
    source: String,
}

impl Model {
    pub fn config(&self) -> &Config {
        self.network.config()
    }

    /// Runs `work` on the model's pool with the GIL released.
    fn run<T: Send>(&self, py: Python<'_>, work: impl FnOnce(&VisionNet) -> T + Send) -> T {
        py.detach(|| self.pool.install(|| work(&self.network)))
    }
}

#[pymethods]
impl Model {
    #[new]
    #[pyo3(signature = (weights=None, threads=None))]
    fn new(py: Python<'_>, weights: Option<PathBuf>, threads: Option<usize>) -> PyResult<Self> {
        let pool = build_pool(threads).py_err()?;
        let network = py.detach(|| load_network(weights.as_ref())).py_err()?;
        let source = weights.map_or_else(|| BUILTIN_NAME.to_string(), |p| p.display().to_string());
        Ok(Self {
            network,
            pool,
            source,
        })
    }

    fn __repr__(&self) -> String {
        let c = self.config();
        format!(
            "Model(preset={:?}, grid={}, extent_m={}, weights={:?}, threads={})",
            c.preset,
            c.grid,
            c.extent_m,
            self.source,
            self.pool.current_num_threads()
        )
    }

    /// Every hyper-parameter of the model (the `config` metadata of the weights file).
    #[getter(config)]
    fn config_py<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        config_to_py(py, self.config())
    }

    /// The `training` metadata of the weights file.
    #[getter]
    fn training<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &self.network.training().to_string())
    }

    /// Learned parameters per network (`interaction`, `prediction`).
    #[getter]
    fn parameter_counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let dict = PyDict::new(py);
        for (name, count) in self.network.parameter_counts() {
            dict.set_item(name, count)?;
        }
        Ok(dict)
    }

    /// The `format_version` of the weights file.
    #[getter]
    fn format_version(&self) -> u32 {
        self.network.format_version()
    }

    /// Where the weights came from (a path, or the built-in weights).
    #[getter]
    fn weights(&self) -> String {
        self.source.clone()
    }

    /// Worker threads of the model's pool.
    #[getter]
    fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// Predicted world positions `[N, T, 2]` of every agent of one scene (decoded, people
    /// standing still by constant velocity and mixed with it as the file's `standing_speed`
    /// and `cv_blend` (with `cv_blend_crowd`) say, then kept apart as its `clearance` and `clearance_holds_standing` say, as
    /// `visionnet predict` does); `mirror` and
    /// `turn_standing` average over test-time views (`visionnet predict --mirror
    /// --turn-standing`). With `modes=K`, `(positions [N, K, T, 2], probabilities [N, K])`
    /// of `K` futures per agent decoded from the maps (`visionnet predict --modes`).
    #[pyo3(signature = (history, widths=None, mirror=false, turn_standing=None, modes=None))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        history: &Bound<'py, PyAny>,
        widths: Option<&Bound<'py, PyAny>>,
        mirror: bool,
        turn_standing: Option<f64>,
        modes: Option<usize>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let agents = histories(history, widths, self.config())?;
        let t = self.config().t_future();
        let views = Views {
            mirror,
            turn_standing,
            modes: modes.unwrap_or(1),
        };
        if let Some(k) = modes {
            crate::scoring::check_modes(k, mirror, turn_standing).py_err()?;
            let modes = self
                .run(py, |net| -> visionnet_core::Result<_> {
                    let averaged = views.over(net, net.config().dt)?;
                    let direct = net.predict(&agents, t)?;
                    let mut direct = averaged.average(&agents, direct, t)?;
                    if let Some(c) = Clearance::of_config(net.config()) {
                        c.apply(&agents, &mut direct.positions);
                    }
                    prediction_modes(&direct, k)
                })
                .py_err()?;
            let n = modes.len();
            let mut positions = ndarray::Array4::<f64>::zeros((n, k, t, 2));
            let mut probabilities = ndarray::Array2::<f64>::zeros((n, k));
            for (i, agent_modes) in modes.iter().enumerate() {
                for (m, mode) in agent_modes.iter().enumerate() {
                    probabilities[[i, m]] = mode.probability;
                    for (s, p) in mode.positions.iter().take(t).enumerate() {
                        positions[[i, m, s, 0]] = p[0];
                        positions[[i, m, s, 1]] = p[1];
                    }
                }
            }
            let tuple = (positions.into_pyarray(py), probabilities.into_pyarray(py));
            return Ok(tuple.into_pyobject(py)?.into_any());
        }
        let positions = self
            .run(py, |net| {
                let averaged = views.over(net, net.config().dt)?;
                let direct = Prediction::positions(net.predict_scene(&agents)?.positions);
                let mut positions = averaged.average(&agents, direct, t)?.positions;
                // The scene's final prediction kept apart, after any view average.
                if let Some(c) = Clearance::of_config(net.config()) {
                    c.apply(&agents, &mut positions);
                }
                Ok(positions)
            })
            .py_err()?;
        Ok(positions_array(&positions, t).into_pyarray(py).into_any())
    }

    /// Maps, network inputs and target frames of one scene.
    #[pyo3(signature = (history, widths=None))]
    fn forward<'py>(
        &self,
        py: Python<'py>,
        history: &Bound<'py, PyAny>,
        widths: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let agents = histories(history, widths, self.config())?;
        let prediction = self.run(py, |net| net.predict_scene(&agents)).py_err()?;
        let dict = PyDict::new(py);
        outputs_into_dict(&dict, prediction.outputs)?;
        inputs_to_dict(&dict, prediction.inputs, "input_ogm")?;
        frames_to_py(&dict, &prediction.frames)?;
        Ok(dict)
    }

    /// The networks on given raster inputs (the parity entry point against PyTorch).
    #[pyo3(signature = (ogm, features, basic_dis, noise_dis, pair_target, self_pair))]
    #[allow(clippy::too_many_arguments)]
    fn forward_inputs<'py>(
        &self,
        py: Python<'py>,
        ogm: &Bound<'py, PyAny>,
        features: &Bound<'py, PyAny>,
        basic_dis: &Bound<'py, PyAny>,
        noise_dis: &Bound<'py, PyAny>,
        pair_target: &Bound<'py, PyAny>,
        self_pair: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let c = self.config();
        let (t_obs, g) = (c.t_obs, c.grid);
        let map = |name| [Dim::Any(name), Dim::Is(t_obs), Dim::Is(g), Dim::Is(g)];
        let to4 = |a: FloatArray<'_>, name: &str| {
            a.to_f32()
                .into_owned()
                .into_dimensionality::<ndarray::Ix4>()
                .map_err(|e| value_error(format!("{name}: {e}")))
        };
        let ogm = to4(FloatArray::extract(ogm, "ogm", &map("N"))?, "ogm")?;
        let features = FloatArray::extract(
            features,
            "features",
            &[Dim::Any("P"), Dim::Is(t_obs), Dim::Is(6)],
        )?
        .to_f32()
        .into_owned()
        .into_dimensionality::<ndarray::Ix3>()
        .map_err(|e| value_error(format!("features: {e}")))?;
        let basic_dis = to4(
            FloatArray::extract(basic_dis, "basic_dis", &map("P"))?,
            "basic_dis",
        )?;
        let noise_dis = to4(
            FloatArray::extract(noise_dis, "noise_dis", &map("P"))?,
            "noise_dis",
        )?;
        let inputs = NetworkInputs {
            ogm,
            features,
            basic_dis,
            noise_dis,
            pair_target: index_array(pair_target, "pair_target", &[Dim::Any("P")])?,
            self_pair: index_array(self_pair, "self_pair", &[Dim::Any("N")])?,
        };
        let outputs = self.run(py, |net| net.forward(&inputs)).py_err()?;
        let dict = PyDict::new(py);
        outputs_into_dict(&dict, outputs)?;
        Ok(dict)
    }

    /// The losses of SPEC §6 on one scene with its ground-truth future.
    #[pyo3(signature = (history, future, widths=None))]
    fn loss<'py>(
        &self,
        py: Python<'py>,
        history: &Bound<'py, PyAny>,
        future: &Bound<'py, PyAny>,
        widths: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let config = self.config();
        let agents = histories(history, widths, config)?;
        let futures = futures(future, agents.len(), config)?;
        let l = self
            .run(py, |net| -> visionnet_core::Result<_> {
                let scene = build_inputs(config, &agents)?;
                let outputs = net.forward(&scene.inputs)?;
                let truth = build_ground_truth(config, &scene.frames, &futures)?;
                losses(config, &outputs, &truth)
            })
            .py_err()?;
        let dict = PyDict::new(py);
        for (k, v) in [
            ("l_r", l.l_r),
            ("l_d", l.l_d),
            ("l", l.l),
            ("l_ce", l.l_ce),
            ("total", l.total),
        ] {
            dict.set_item(k, v)?;
        }
        Ok(dict)
    }

    /// ADE/FDE/MSE, min-ADE/min-FDE over `modes`, NLL and collision rates of this model on a
    /// fold's split, as `visionnet eval --json` reports them;
    /// `mirror` and `turn_standing` average over test-time views (`eval --mirror`,
    /// `--turn-standing`).
    #[pyo3(signature = (data_dir=None, fold=None, split="test", stride=1, mirror=false, turn_standing=None, modes=1))]
    #[allow(clippy::too_many_arguments)] // the Python signature, keyword by keyword
    fn evaluate<'py>(
        &self,
        py: Python<'py>,
        data_dir: Option<PathBuf>,
        fold: Option<&str>,
        split: &str,
        stride: usize,
        mirror: bool,
        turn_standing: Option<f64>,
        modes: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (data_dir, fold) = crate::scoring::data_and_fold(data_dir, fold)?;
        let views = Views {
            mirror,
            turn_standing,
            modes,
        };
        let scorer = Scorer::Network(&self.network);
        let report = self
            .run(py, |_| {
                evaluate_with(&scorer, &data_dir, fold, split, stride, views)
            })
            .py_err()?;
        crate::scoring::report_to_py(py, report, fold, split)
    }
}

/// A config argument: `None` (the built-in model's), a preset name (`"compact"`, `"paper"`),
/// a `Model`, or a dict of config keys laid over the built-in config (unknown keys rejected).
pub fn config_from_py(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Config> {
    let base = crate::builtin::builtin_config()?;
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(base);
    };
    if let Ok(model) = obj.cast::<Model>() {
        return Ok(model.get().config().clone());
    }
    if let Ok(name) = obj.extract::<String>() {
        return Config::preset(&name).py_err();
    }
    let dict = obj.cast::<PyDict>().map_err(|_| {
        value_error(format!(
            "config: expected None, a preset name, a Model or a dict like Model.config, got {}",
            crate::convert::type_name(obj)
        ))
    })?;
    let overlay: serde_json::Value =
        serde_json::from_str(&crate::convert::py_to_json(dict.as_any())?)
            .map_err(|e| value_error(format!("config: {e}")))?;
    let mut merged: serde_json::Value =
        serde_json::from_str(&base.to_json()).expect("a Config serialises to an object");
    if let (Some(target), Some(source)) = (merged.as_object_mut(), overlay.as_object()) {
        for (key, value) in source {
            target.insert(key.clone(), value.clone());
        }
    }
    Config::from_json(&merged.to_string()).py_err()
}
