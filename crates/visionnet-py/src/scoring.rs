//! What the `Model` methods and the module functions share: the network inputs and target
//! frames as dicts, and scoring a predictor on a fold (the network or a baseline, with the
//! test-time views) with its report as a Python object.

use std::path::{Path, PathBuf};

use ndarray::{Array1, Array2};
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use visionnet_core::baselines::{ConstantVelocity, Linear};
use visionnet_core::evaluate::{evaluate_split, seen_scenes, split_files, EvalOptions};
use visionnet_core::frame::TargetFrame;
use visionnet_core::inputs::NetworkInputs;
use visionnet_core::model::VisionNet;
use visionnet_core::predictor::Predictor;
use visionnet_core::views::ViewAverage;
use visionnet_core::Error;

use crate::convert::{int64_array, json_to_py};
use crate::errors::value_error;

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

/// The test-time views an evaluation averages over (`visionnet_core::views`), and the modes
/// per target it scores min-ADE / min-FDE over.
#[derive(Debug, Clone, Copy)]
pub struct Views {
    pub mirror: bool,
    pub turn_standing: Option<f64>,
    pub modes: usize,
}

/// An error unless `modes` is at least 1, and at most 1 with a test-time view (the views
/// average positions, so there are no maps to decode several futures from).
pub fn check_modes(
    modes: usize,
    mirror: bool,
    turn_standing: Option<f64>,
) -> visionnet_core::Result<()> {
    if modes == 0 {
        return Err(Error::invalid("modes", "0: must be at least 1"));
    }
    if modes > 1 && (mirror || turn_standing.is_some()) {
        return Err(Error::invalid(
            "modes",
            format!(
                "{modes} cannot be combined with mirror or turn_standing: the views average \
                 positions, not maps, so several futures come from one pass only"
            ),
        ));
    }
    Ok(())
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
    check_modes(views.modes, views.mirror, views.turn_standing)?;
    let (predictor, mut options): (&dyn Predictor, EvalOptions) = match scorer {
        Scorer::Network(net) => (*net, EvalOptions::from_config(net.config())),
        Scorer::ConstantVelocity => (&ConstantVelocity, EvalOptions::default()),
        Scorer::Linear => (&Linear, EvalOptions::default()),
    };
    options.stride = stride;
    options.modes = views.modes;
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
