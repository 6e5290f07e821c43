//! Module-level functions: rasterising scenes, decoding logits, evaluating folds, ADE/FDE.

use std::path::{Path, PathBuf};

use ndarray::{Array1, Array2};
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use visionnet_core::baselines::{ConstantVelocity, Linear};
use visionnet_core::config::FutureFrame;
use visionnet_core::decode::decode_world;
use visionnet_core::evaluate::{evaluate_split, seen_scenes, split_files, EvalOptions};
use visionnet_core::frame::TargetFrame;
use visionnet_core::inputs::NetworkInputs;
use visionnet_core::metrics::ErrorSums;
use visionnet_core::model::VisionNet;
use visionnet_core::predictor::Predictor;
use visionnet_core::scene::{build_ground_truth, build_inputs};
use visionnet_core::threads::build_pool;
use visionnet_core::views::ViewAverage;
use visionnet_core::Error;

use crate::convert::{
    config_from_py, futures, histories, int64_array, json_to_py, positions_array, tracks_of, Dim,
    FloatArray,
};
use crate::errors::{value_error, IntoPyResult};
use crate::model::load_network;

/// Adds the network inputs to `dict` under the argument names of the PyTorch reference's
/// `forward`; the observed OGMs go under `ogm_key`.
pub fn inputs_to_dict(
    dict: &Bound<'_, PyDict>,
    inputs: NetworkInputs,
    ogm_key: &str,
) -> PyResult<()> {
    let py = dict.py();
    dict.set_item(ogm_key, inputs.ogm.into_pyarray(py))?;
    dict.set_item("features", inputs.features.into_pyarray(py))?;
    dict.set_item("basic_dis", inputs.basic_dis.into_pyarray(py))?;
    dict.set_item("noise_dis", inputs.noise_dis.into_pyarray(py))?;
    dict.set_item(
        "pair_target",
        int64_array(&inputs.pair_target).into_pyarray(py),
    )?;
    dict.set_item("self_pair", int64_array(&inputs.self_pair).into_pyarray(py))?;
    Ok(())
}

/// Adds `origin` `[N, 2]`, `heading` `[N]` and `advance` `[N, 2]` of the target frames to
/// `dict` (`advance`: the local step by which each future step's map moves on; zeros for maps
/// in the target frame).
pub fn frames_to_py(dict: &Bound<'_, PyDict>, frames: &[TargetFrame]) -> PyResult<()> {
    let py = dict.py();
    let mut origin = Array2::<f64>::zeros((frames.len(), 2));
    let mut advance = Array2::<f64>::zeros((frames.len(), 2));
    for (i, f) in frames.iter().enumerate() {
        origin[[i, 0]] = f.origin[0];
        origin[[i, 1]] = f.origin[1];
        advance[[i, 0]] = f.advance[0];
        advance[[i, 1]] = f.advance[1];
    }
    let heading: Array1<f64> = frames.iter().map(|f| f.heading).collect();
    dict.set_item("origin", origin.into_pyarray(py))?;
    dict.set_item("heading", heading.into_pyarray(py))?;
    dict.set_item("advance", advance.into_pyarray(py))?;
    Ok(())
}

/// Rasterises one scene into the per-target network inputs (keys = the arguments of
/// `Model.forward_inputs`), with the ground truth when `future` is given.
#[pyfunction]
#[pyo3(signature = (history, future=None, widths=None, config=None))]
pub fn rasterize<'py>(
    py: Python<'py>,
    history: &Bound<'py, PyAny>,
    future: Option<&Bound<'py, PyAny>>,
    widths: Option<&Bound<'py, PyAny>>,
    config: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let config = config_from_py(config)?;
    let agents = histories(history, widths, &config)?;
    let futures = future
        .filter(|f| !f.is_none())
        .map(|f| futures(f, agents.len(), &config))
        .transpose()?;
    let (scene, truth) = py
        .detach(|| -> visionnet_core::Result<_> {
            let scene = build_inputs(&config, &agents)?;
            let truth = futures
                .as_ref()
                .map(|f| build_ground_truth(&config, &scene.frames, f))
                .transpose()?;
            Ok((scene, truth))
        })
        .py_err()?;
    let dict = PyDict::new(py);
    inputs_to_dict(&dict, scene.inputs, "ogm")?;
    frames_to_py(&dict, &scene.frames)?;
    if let Some(truth) = truth {
        dict.set_item("ogm_gt", truth.ogm.into_pyarray(py))?;
        dict.set_item("valid", truth.valid.into_pyarray(py))?;
        if let Some(ogm_d) = truth.ogm_d {
            dict.set_item("ogm_gt_d", ogm_d.into_pyarray(py))?;
        }
    }
    Ok(dict)
}

/// Decodes logits `[N, T, H, W]` into world positions `[N, T, 2]` (SPEC §7, with the config's
/// `decode_window`, `decode_centre`, `future_anchor`). `advance` `[N, 2]` (from `rasterize` or
/// `Model.forward`) moves each future step's map on by that local step; it is required for a
/// config with `future_frame = "constant_velocity"` and must be zero (or left out) otherwise.
#[pyfunction]
#[pyo3(signature = (logits, origin, heading, config=None, advance=None))]
pub fn decode<'py>(
    py: Python<'py>,
    logits: &Bound<'py, PyAny>,
    origin: &Bound<'py, PyAny>,
    heading: &Bound<'py, PyAny>,
    config: Option<&Bound<'py, PyAny>>,
    advance: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let config = config_from_py(config)?;
    let g = config.grid;
    let logits = FloatArray::extract(
        logits,
        "logits",
        &[Dim::Any("N"), Dim::Any("T"), Dim::Is(g), Dim::Is(g)],
    )?;
    let shape = logits.shape();
    let (n, t) = (shape[0], shape[1]);
    let logits = logits
        .to_f32()
        .into_owned()
        .into_dimensionality::<ndarray::Ix4>()
        .map_err(|e| value_error(format!("logits: {e}")))?;
    let origin = FloatArray::extract(origin, "origin", &[Dim::Is(n), Dim::Is(2)])?
        .to_f64()
        .into_owned();
    let heading = FloatArray::extract(heading, "heading", &[Dim::Is(n)])?
        .to_f64()
        .into_owned();
    let advance = match advance.filter(|a| !a.is_none()) {
        Some(a) => Some(
            FloatArray::extract(a, "advance", &[Dim::Is(n), Dim::Is(2)])?
                .to_f64()
                .into_owned(),
        ),
        None if config.future_frame == FutureFrame::ConstantVelocity => {
            return Err(value_error(
                "advance: required, the config's future_frame is constant_velocity \
                 (pass the `advance` of rasterize or Model.forward)",
            ))
        }
        None => None,
    };
    if let Some(a) = &advance {
        // (`FloatArray::extract` has refused NaN and infinity, naming the index.)
        if config.future_frame == FutureFrame::Target && a.iter().any(|&v| v != 0.0) {
            return Err(value_error(
                "advance: must be zero, the config's future_frame is target",
            ));
        }
    }
    let frames: Vec<TargetFrame> = (0..n)
        .map(|i| {
            let f = TargetFrame::new([origin[[i, 0]], origin[[i, 1]]], heading[[i]]);
            match &advance {
                Some(a) => f.with_advance([a[[i, 0]], a[[i, 1]]]),
                None => f,
            }
        })
        .collect();
    let positions = py
        .detach(|| decode_world(&config, logits.view(), &frames))
        .py_err()?;
    Ok(positions_array(&positions, t).into_pyarray(py).into_any())
}

/// The test-time views an evaluation averages over (`visionnet_core::views`).
#[derive(Debug, Clone, Copy, Default)]
pub struct Views {
    pub mirror: bool,
    pub turn_standing: Option<f64>,
}

impl Views {
    /// `inner` averaged over these views (with neither, `inner` itself); an error naming
    /// `turn_standing` unless it is a positive speed.
    pub fn over<'a>(
        &self,
        inner: &'a dyn Predictor,
        dt: f64,
    ) -> visionnet_core::Result<ViewAverage<'a>> {
        ViewAverage::new(inner, self.mirror, self.turn_standing, dt)
    }
}

/// What an evaluation scores: the network or a baseline.
pub enum Scorer<'a> {
    Network(&'a VisionNet),
    ConstantVelocity,
    Linear,
}

/// The data folder (default: the ETH/UCY folds shipped with the project, see
/// `visionnet_core::data::default_data_dir`) and the fold, which is required.
pub fn data_and_fold(data_dir: Option<PathBuf>, fold: Option<&str>) -> PyResult<(PathBuf, &str)> {
    let fold = fold.ok_or_else(|| value_error("fold: required (e.g. fold=\"zara1\")"))?;
    let data = match data_dir {
        Some(d) => d,
        None => visionnet_core::data::default_data_dir().ok_or_else(|| {
            value_error(format!(
                "data_dir: not given, and no default: set VISIONNET_DATA, or run from a \
                 checkout of the project (its data/eth_ucy was not found at {})",
                visionnet_core::data::location::PROJECT_DATA
            ))
        })?,
    };
    Ok((data, fold))
}

/// Evaluates on `DIR/FOLD/SPLIT/` and returns the report as JSON (the `--json` of the CLI),
/// with the scenes of the split the network saw in training ([`seen_scenes`]).
pub fn evaluate_with(
    scorer: &Scorer<'_>,
    data_dir: &Path,
    fold: &str,
    split: &str,
    stride: usize,
    views: Views,
) -> visionnet_core::Result<(String, Vec<String>)> {
    if stride == 0 {
        return Err(Error::invalid("stride", "must be at least 1"));
    }
    let (predictor, mut options): (&dyn Predictor, EvalOptions) = match scorer {
        Scorer::Network(net) => (*net, EvalOptions::from_config(net.config())),
        Scorer::ConstantVelocity => (&ConstantVelocity, EvalOptions::default()),
        Scorer::Linear => (&Linear, EvalOptions::default()),
    };
    options.stride = stride;
    let averaged = views.over(
        predictor,
        match scorer {
            Scorer::Network(net) => net.config().dt,
            _ => visionnet_core::Config::compact().dt,
        },
    )?;
    let report = evaluate_split(&averaged, data_dir, fold, split, &options, &|_, _| {})?;
    let seen = match scorer {
        Scorer::Network(net) => seen_scenes(net.training(), &split_files(data_dir, fold, split)?),
        _ => Vec::new(),
    };
    Ok((
        serde_json::to_string(&report).expect("a FoldReport always serialises"),
        seen,
    ))
}

/// The report of [`evaluate_with`] as a Python object, after a `UserWarning` when the network
/// saw some of the scenes it was scored on (as `visionnet eval` warns).
pub fn report_to_py<'py>(
    py: Python<'py>,
    (report, seen): (String, Vec<String>),
    fold: &str,
    split: &str,
) -> PyResult<Bound<'py, PyAny>> {
    if !seen.is_empty() {
        let message = format!(
            "the model was trained on part of {} (its training metadata lists the scene's \
             train or val file): this score on {fold}/{split} is not a held-out result",
            seen.join(", ")
        );
        let message = std::ffi::CString::new(message).expect("no NUL in file names");
        let category = py.get_type::<pyo3::exceptions::PyUserWarning>();
        PyErr::warn(py, category.as_any(), &message, 1)?;
    }
    json_to_py(py, &report)
}

/// ADE/FDE/MSE of a predictor on a fold's split (the numbers of `visionnet eval --json`);
/// `mirror` and `turn_standing` average over test-time views (`eval --mirror`,
/// `--turn-standing`).
#[pyfunction]
#[pyo3(signature = (data_dir=None, fold=None, model="visionnet", weights=None, split="test", stride=1, threads=None, mirror=false, turn_standing=None))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate<'py>(
    py: Python<'py>,
    data_dir: Option<PathBuf>,
    fold: Option<&str>,
    model: &str,
    weights: Option<PathBuf>,
    split: &str,
    stride: usize,
    threads: Option<usize>,
    mirror: bool,
    turn_standing: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let (data_dir, fold) = data_and_fold(data_dir, fold)?;
    let views = Views {
        mirror,
        turn_standing,
    };
    if !matches!(model, "visionnet" | "cv" | "linear") {
        return Err(value_error(format!(
            "model: expected \"visionnet\", \"cv\" or \"linear\", got {model:?}"
        )));
    }
    if weights.is_some() && model != "visionnet" {
        return Err(value_error(format!(
            "weights: only used with model=\"visionnet\", got model={model:?}"
        )));
    }
    let pool = build_pool(threads).py_err()?;
    let report = py
        .detach(|| {
            pool.install(|| match model {
                "cv" => evaluate_with(
                    &Scorer::ConstantVelocity,
                    &data_dir,
                    fold,
                    split,
                    stride,
                    views,
                ),
                "linear" => evaluate_with(&Scorer::Linear, &data_dir, fold, split, stride, views),
                _ => {
                    let net = load_network(weights.as_ref())?;
                    evaluate_with(
                        &Scorer::Network(&net),
                        &data_dir,
                        fold,
                        split,
                        stride,
                        views,
                    )
                }
            })
        })
        .py_err()?;
    report_to_py(py, report, fold, split)
}

/// `(ADE, FDE)` of predicted against true positions, both `[N, T, 2]`.
#[pyfunction]
pub fn ade_fde(pred: &Bound<'_, PyAny>, gt: &Bound<'_, PyAny>) -> PyResult<(f64, f64)> {
    let predicted = FloatArray::extract(pred, "pred", &[Dim::Any("N"), Dim::Any("T"), Dim::Is(2)])?;
    let shape = predicted.shape();
    let truth = FloatArray::extract(
        gt,
        "gt",
        &[Dim::Is(shape[0]), Dim::Is(shape[1]), Dim::Is(2)],
    )?;
    let mut sums = ErrorSums::default();
    for (p, t) in tracks_of(&predicted).iter().zip(&tracks_of(&truth)) {
        sums.add_track(p, t);
    }
    Ok((sums.ade(), sums.fde()))
}
