//! Tracks files and the Social-GAN windows of SPEC §1.

use std::fmt::Write as _;
use std::path::PathBuf;

use ndarray::Array1;
use numpy::IntoPyArray;
use pyo3::exceptions::PyKeyError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyMapping};
use visionnet_core::data::{
    parse_tracks, read_tracks_path, resample, windows as cut_windows, AgentId, Clock,
    Tracks as CoreTracks,
};

use crate::convert::{positions_array, py_shape, Dim, FloatArray};
use crate::errors::{value_error, IntoPyResult};

/// Width used for `Tracks.width` where the file gives none (SPEC §1, pedestrians).
const DEFAULT_WIDTH: f64 = 0.5;

const KEYS: [&str; 5] = ["frame", "agent_id", "x", "y", "width"];

/// The rows of one tracks file, sorted by (frame, agent); read-only, dict-like.
#[pyclass(frozen, module = "visionnet_py")]
pub struct Tracks {
    tracks: CoreTracks,
    /// What resampling did, when the file was resampled.
    resampling: Option<String>,
}

/// Agent ids as numpy: int64 when every id is an integer, else an array of str.
fn ids_to_py<'py, 'a>(
    py: Python<'py>,
    ids: impl ExactSizeIterator<Item = &'a AgentId> + Clone,
) -> PyResult<Bound<'py, PyAny>> {
    let numbers: Option<Vec<i64>> = ids.clone().map(AgentId::as_number).collect();
    match numbers {
        Some(n) => Ok(Array1::from(n).into_pyarray(py).into_any()),
        None => {
            let text: Vec<String> = ids.map(|id| id.to_string()).collect();
            py.import("numpy")?.call_method1("array", (text,))
        }
    }
}

/// Agent ids from Python: an int64/int32 array, or any sequence of str and int (a numpy
/// array of str, a list). Text ids must be tokens a tracks file can hold.
fn ids_from_py(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<String>> {
    if let Ok(ints) = crate::convert::int_column(obj, name) {
        return Ok(ints.into_iter().map(|v| v.to_string()).collect());
    }
    let items = obj.try_iter().map_err(|_| {
        value_error(format!(
            "{name}: expected an int64 array or a sequence of str, got {}",
            obj.get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_default()
        ))
    })?;
    let mut out = Vec::new();
    for (k, item) in items.enumerate() {
        let item = item?;
        let token = if let Ok(v) = item.extract::<i64>() {
            v.to_string()
        } else if let Ok(t) = item.extract::<String>() {
            t
        } else {
            return Err(value_error(format!(
                "{name}: expected str or int ids, got {} at index {k}",
                item.get_type()
                    .name()
                    .map(|n| n.to_string())
                    .unwrap_or_default()
            )));
        };
        if token.is_empty() || token.trim() != token || token.contains([',', '"', '\n', '\r']) {
            return Err(value_error(format!(
                "{name}: {token:?} at index {k} is not an id (a non-empty token without commas, \
                 quotes, line breaks or surrounding spaces)"
            )));
        }
        out.push(token);
    }
    Ok(out)
}

#[pymethods]
impl Tracks {
    /// Name of the file the rows came from.
    #[getter]
    fn name(&self) -> String {
        self.tracks.name.clone()
    }

    /// Frame id of every row, int64 `[R]`.
    #[getter]
    fn frame<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        let v: Array1<i64> = self.tracks.points.iter().map(|p| p.frame).collect();
        v.into_pyarray(py).into_any()
    }

    /// Agent id of every row, `[R]`: int64 when every id is an integer, else str.
    #[getter]
    fn agent_id<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        ids_to_py(py, self.tracks.points.iter().map(|p| &p.agent_id))
    }

    /// What resampling did (`read_tracks(..., fps=)` or a timestamp column), else None.
    #[getter]
    fn resampling(&self) -> Option<String> {
        self.resampling.clone()
    }

    /// x in metres, float64 `[R]`.
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        let v: Array1<f64> = self.tracks.points.iter().map(|p| p.x).collect();
        v.into_pyarray(py).into_any()
    }

    /// y in metres, float64 `[R]`.
    #[getter]
    fn y<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        let v: Array1<f64> = self.tracks.points.iter().map(|p| p.y).collect();
        v.into_pyarray(py).into_any()
    }

    /// Width in metres, float64 `[R]`: the file's, else 0.5.
    #[getter]
    fn width<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        let v: Array1<f64> = self
            .tracks
            .points
            .iter()
            .map(|p| p.width.unwrap_or(DEFAULT_WIDTH))
            .collect();
        v.into_pyarray(py).into_any()
    }

    /// Whether the file gives each row's width, bool `[R]`.
    #[getter]
    fn has_width<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        let v: Array1<bool> = self
            .tracks
            .points
            .iter()
            .map(|p| p.width.is_some())
            .collect();
        v.into_pyarray(py).into_any()
    }

    /// Unique frame ids, increasing, int64.
    #[getter]
    fn frames<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        Array1::from(self.tracks.frames.clone())
            .into_pyarray(py)
            .into_any()
    }

    /// The most common step between consecutive unique frame ids.
    #[getter]
    fn frame_step(&self) -> i64 {
        self.tracks.frame_step
    }

    fn keys(&self) -> Vec<&'static str> {
        KEYS.to_vec()
    }

    fn __getitem__<'py>(&self, py: Python<'py>, key: &str) -> PyResult<Bound<'py, PyAny>> {
        match key {
            "frame" => Ok(self.frame(py)),
            "agent_id" => self.agent_id(py),
            "x" => Ok(self.x(py)),
            "y" => Ok(self.y(py)),
            "width" => Ok(self.width(py)),
            other => Err(PyKeyError::new_err(other.to_string())),
        }
    }

    fn __contains__(&self, key: &str) -> bool {
        KEYS.contains(&key)
    }

    fn __len__(&self) -> usize {
        self.tracks.points.len()
    }

    /// The columns as a dict of numpy arrays (`frame`, `agent_id`, `x`, `y`, `width`).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let dict = PyDict::new(py);
        for key in KEYS {
            dict.set_item(key, self.__getitem__(py, key)?)?;
        }
        Ok(dict)
    }

    fn __repr__(&self) -> String {
        format!(
            "Tracks(name={:?}, rows={}, frames={}, frame_step={})",
            self.tracks.name,
            self.tracks.points.len(),
            self.tracks.frames.len(),
            self.tracks.frame_step
        )
    }
}

/// Reads a tracks file (CSV with a header, or ETH/UCY `frame ped x y`). With `fps` (the
/// frame rate the frame ids count) or a `timestamp` column, the rows are resampled to the
/// model's step `dt` (default: the built-in model's, 0.4 s), as `visionnet predict --fps`.
#[pyfunction]
#[pyo3(signature = (path, fps=None, dt=None))]
pub fn read_tracks(
    py: Python<'_>,
    path: PathBuf,
    fps: Option<f64>,
    dt: Option<f64>,
) -> PyResult<Tracks> {
    if path.as_os_str() == "-" {
        return Err(value_error(
            "path: reading standard input is not supported from Python",
        ));
    }
    let dt = match dt {
        Some(dt) => dt,
        None => crate::builtin::builtin_config()?.dt,
    };
    let (tracks, resampling) = py
        .detach(|| -> visionnet_core::Result<_> {
            let tracks = read_tracks_path(&path)?;
            let stamped = tracks.points.first().is_some_and(|p| p.timestamp.is_some());
            let clock = match (fps, stamped) {
                (Some(fps), _) => Clock::Fps(fps),
                (None, true) => Clock::Timestamps,
                (None, false) => return Ok((tracks, None)),
            };
            let r = resample(&tracks, clock, dt, None)?;
            let what = r.describe();
            Ok((r.tracks, Some(what)))
        })
        .py_err()?;
    Ok(Tracks { tracks, resampling })
}

/// Builds core tracks from a mapping of columns (`frame`, `agent_id`, `x`, `y`, optional
/// `width` with NaN for "not given"), through the engine's own parser so that the checks
/// and the sorting are the same as for a file.
fn tracks_from_mapping(mapping: &Bound<'_, PyMapping>) -> PyResult<CoreTracks> {
    let column = |key: &str| -> PyResult<Option<Bound<'_, PyAny>>> {
        match mapping.get_item(key) {
            Ok(v) => Ok(Some(v)),
            Err(e) if e.is_instance_of::<PyKeyError>(mapping.py()) => Ok(None),
            Err(e) => Err(e),
        }
    };
    let required = |key: &str| {
        column(key)?.ok_or_else(|| {
            value_error(format!(
                "tracks: expected a Tracks or a dict with keys frame, agent_id, x, y[, width]; `{key}` is missing"
            ))
        })
    };
    let frame_obj = required("frame")?;
    let agent_obj = required("agent_id")?;
    let frame = crate::convert::int_column(&frame_obj, "tracks['frame']")?;
    let r = frame.len();
    let agent = ids_from_py(&agent_obj, "tracks['agent_id']")?;
    if agent.len() != r {
        return Err(value_error(format!(
            "tracks['agent_id']: expected shape ({r},) like tracks['frame'], got shape {}",
            py_shape(&[agent.len()])
        )));
    }
    let float = |key: &str, obj: &Bound<'_, PyAny>| -> PyResult<Vec<f64>> {
        let a = FloatArray::extract(obj, &format!("tracks['{key}']"), &[Dim::Is(r)])?;
        Ok(a.to_f64().iter().copied().collect())
    };
    let x = float("x", &required("x")?)?;
    let y = float("y", &required("y")?)?;
    let width = match column("width")? {
        Some(w) if !w.is_none() => {
            // NaN marks "not given".
            let a = FloatArray::extract_allowing_nan(&w, "tracks['width']", &[Dim::Is(r)])?;
            let values: Vec<f64> = a.to_f64().iter().copied().collect();
            Some(values)
        }
        _ => None,
    };
    let mut text = String::from(if width.is_some() {
        "frame,agent_id,x,y,width\n"
    } else {
        "frame,agent_id,x,y\n"
    });
    for k in 0..r {
        // `{}` of an f64 is the shortest text that parses back to the same value.
        let _ = write!(text, "{},{},{},{}", frame[k], agent[k], x[k], y[k]);
        if let Some(w) = &width {
            if w[k].is_nan() {
                text.push(',');
            } else {
                let _ = write!(text, ",{}", w[k]);
            }
        }
        text.push('\n');
    }
    parse_tracks(&text, "<tracks dict>").py_err()
}

/// The Social-GAN windows of a tracks file (SPEC §1).
#[pyfunction]
#[pyo3(signature = (tracks, t_obs=8, t_pred=20, stride=1, default_width=0.5))]
pub fn windows<'py>(
    py: Python<'py>,
    tracks: &Bound<'py, PyAny>,
    t_obs: usize,
    t_pred: usize,
    stride: usize,
    default_width: f64,
) -> PyResult<Bound<'py, PyList>> {
    if t_obs == 0 || t_pred <= t_obs {
        return Err(value_error(format!(
            "t_pred: expected t_pred > t_obs >= 1, got t_obs = {t_obs}, t_pred = {t_pred}"
        )));
    }
    if stride == 0 {
        return Err(value_error("stride: expected at least 1, got 0"));
    }
    if !(default_width.is_finite() && default_width > 0.0) {
        return Err(value_error(format!(
            "default_width: expected a positive width in metres, got {default_width}"
        )));
    }
    let owned;
    let core: &CoreTracks = if let Ok(t) = tracks.cast::<Tracks>() {
        &t.get().tracks
    } else if let Ok(mapping) = tracks.cast::<PyMapping>() {
        owned = tracks_from_mapping(mapping)?;
        &owned
    } else {
        return Err(value_error(format!(
            "tracks: expected a Tracks (from read_tracks) or a dict of columns, got {}",
            tracks.get_type().name()?
        )));
    };
    let cut = py.detach(|| cut_windows(core, t_pred, stride, default_width));
    let list = PyList::empty(py);
    for w in cut {
        let dict = PyDict::new(py);
        dict.set_item("frames", Array1::from(w.frames).into_pyarray(py))?;
        dict.set_item("agent_ids", ids_to_py(py, w.agent_ids.iter())?)?;
        dict.set_item(
            "positions",
            positions_array(&w.positions, t_pred).into_pyarray(py),
        )?;
        dict.set_item("widths", Array1::from(w.widths).into_pyarray(py))?;
        list.append(dict)?;
    }
    Ok(list)
}
