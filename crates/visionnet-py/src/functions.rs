//! Module-level functions: rasterising scenes, decoding logits, evaluating folds, ADE/FDE.

use std::path::PathBuf;

use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use visionnet_core::config::FutureFrame;
use visionnet_core::decode::decode_world;
use visionnet_core::frame::TargetFrame;
use visionnet_core::metrics::ErrorSums;
use visionnet_core::scene::{build_ground_truth, build_inputs};
use visionnet_core::threads::build_pool;

use crate::builtin::load_network;
use crate::convert::{futures, histories, positions_array, tracks_of, Dim, FloatArray};
use crate::errors::{value_error, IntoPyResult};
use crate::model::config_from_py;
use crate::scoring::{
    data_and_fold, evaluate_with, frames_to_py, inputs_to_dict, report_to_py, Scorer, Views,
};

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
/// The maps alone: the settings that need the observed histories (`standing_speed`,
/// `cv_blend`, `cv_blend_crowd`) are `Model.predict`'s.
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

/// ADE/FDE/MSE of a predictor on a fold's split (the numbers of `visionnet eval --json`);
/// `mirror` and `turn_standing` average over test-time views (`eval --mirror`,
/// `--turn-standing`).
#[pyfunction]
#[pyo3(signature = (data_dir=None, fold=None, model="visionnet", weights=None, split="test", stride=1, threads=None, mirror=false, turn_standing=None, modes=1))]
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
    modes: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let (data_dir, fold) = data_and_fold(data_dir, fold)?;
    let views = Views {
        mirror,
        turn_standing,
        modes,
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

/// Per-agent paths of world positions, `paths[i][t]`.
type Paths = Vec<Vec<[f64; 2]>>;

/// Predicted and true positions, `pred` `[N, T, 2]` and `gt` of the same shape, as per-agent
/// tracks; a `ValueError` naming the argument otherwise.
fn predicted_and_truth(pred: &Bound<'_, PyAny>, gt: &Bound<'_, PyAny>) -> PyResult<(Paths, Paths)> {
    let predicted = FloatArray::extract(pred, "pred", &[Dim::Any("N"), Dim::Any("T"), Dim::Is(2)])?;
    let shape = predicted.shape();
    let truth = FloatArray::extract(
        gt,
        "gt",
        &[Dim::Is(shape[0]), Dim::Is(shape[1]), Dim::Is(2)],
    )?;
    Ok((tracks_of(&predicted), tracks_of(&truth)))
}

/// `(ADE, FDE)` of predicted against true positions, both `[N, T, 2]`.
#[pyfunction]
pub fn ade_fde(pred: &Bound<'_, PyAny>, gt: &Bound<'_, PyAny>) -> PyResult<(f64, f64)> {
    let (predicted, truth) = predicted_and_truth(pred, gt)?;
    let mut sums = ErrorSums::default();
    for (p, t) in predicted.iter().zip(&truth) {
        sums.add_track(p, t);
    }
    Ok((sums.ade(), sums.fde()))
}

/// The predictions of one scene, `[N, T, 2]` world positions, pushed apart until every two
/// are at least `clearance` metres apart at each step and half-way between steps (the
/// engine's rule for the config key `clearance`, `visionnet predict --clearance`); a new
/// array. `held`, `N` booleans, names the targets that hold their place (the rule of
/// `clearance_holds_standing`): a moving target makes all the room it needs from them.
#[pyfunction]
#[pyo3(signature = (positions, clearance, held=None))]
pub fn keep_apart<'py>(
    py: Python<'py>,
    positions: &Bound<'py, PyAny>,
    clearance: f64,
    held: Option<Vec<bool>>,
) -> PyResult<Bound<'py, PyAny>> {
    let array = FloatArray::extract(
        positions,
        "positions",
        &[Dim::Any("N"), Dim::Any("T"), Dim::Is(2)],
    )?;
    let (n, t) = (array.shape()[0], array.shape()[1]);
    visionnet_core::separation::check_clearance(clearance, "clearance").py_err()?;
    if let Some(h) = held.as_ref().filter(|h| h.len() != n) {
        return Err(value_error(format!(
            "held: {} values for {n} targets",
            h.len()
        )));
    }
    let held = held.unwrap_or_default();
    let mut tracks = tracks_of(&array);
    visionnet_core::separation::keep_apart(&mut tracks, clearance, &held);
    Ok(positions_array(&tracks, t).into_pyarray(py).into_any())
}

/// TrajNet++'s collisions of one window's predictions, both `[N, T, 2]` (every agent of the
/// window, the same order): `(col_pred, col_gt)`, two `[N]` bool arrays, whether agent `i`'s
/// prediction comes within 0.2 m of another's prediction (Col-I) or of another's true path
/// (Col-II), as `visionnet eval` counts them.
#[pyfunction]
pub fn collisions<'py>(
    py: Python<'py>,
    pred: &Bound<'py, PyAny>,
    gt: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let (predicted, truth) = predicted_and_truth(pred, gt)?;
    let (col_pred, col_gt): (Vec<bool>, Vec<bool>) =
        visionnet_core::collisions::window_collisions(&predicted, &truth)
            .into_iter()
            .unzip();
    let pair = (
        numpy::PyArray1::from_vec(py, col_pred),
        numpy::PyArray1::from_vec(py, col_gt),
    );
    Ok(pair.into_pyobject(py)?.into_any())
}
