//! Conversions between Python arguments and engine values. Every array argument goes through
//! [`FloatArray::extract`] or [`index_array`], which check, in this order, that it is a numpy
//! array, its dtype, its shape, that it is not empty and finite, and raise a `ValueError` that
//! says what was expected ("history: expected a float array of shape [N, 8, 2], got shape
//! (3, 7, 2)"). Any memory layout is accepted (a strided view such as `pos[:, :8]` is copied
//! into standard order where the engine needs it). Positions are held to the CLI's bound
//! (`|x|, |y| <= 1e7` m, [`MAX_ABS_COORDINATE`]). Outputs leave as owned ndarrays moved into
//! numpy (`into_pyarray`), without a copy.

use ndarray::{Array1, Array3, ArrayViewD, CowArray, IxDyn};
use numpy::{
    PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::PyString;
use visionnet_core::data::AgentHistory;
use visionnet_core::data::MAX_ABS_COORDINATE;
use visionnet_core::Config;

use crate::errors::value_error;

/// One axis of an expected shape: a named free size (at least 1) or a fixed size.
#[derive(Debug, Clone, Copy)]
pub enum Dim {
    Any(&'static str),
    Is(usize),
}

/// `[N, 8, 2]`.
pub fn pattern(dims: &[Dim]) -> String {
    let parts: Vec<String> = dims
        .iter()
        .map(|d| match d {
            Dim::Any(name) => name.to_string(),
            Dim::Is(n) => n.to_string(),
        })
        .collect();
    format!("[{}]", parts.join(", "))
}

/// A shape as Python prints it: `(3, 7, 2)`, `(3,)`.
pub fn py_shape(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|n| n.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// `a float`, `an int64`.
fn article(kind: &str) -> &'static str {
    if kind.starts_with(['a', 'e', 'i', 'o', 'u']) {
        "an"
    } else {
        "a"
    }
}

pub fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "an unknown type".into())
}

/// Checks that `obj` is a numpy array of the expected shape and non-empty;
/// `kind` names the dtype family in messages ("float", "int64").
fn checked_array<'a, 'py>(
    obj: &'a Bound<'py, PyAny>,
    name: &str,
    kind: &str,
    dims: &[Dim],
    dtype_ok: impl Fn(&Bound<'py, PyUntypedArray>) -> bool,
) -> PyResult<&'a Bound<'py, PyUntypedArray>> {
    let expected = pattern(dims);
    let array = obj.cast::<PyUntypedArray>().map_err(|_| {
        value_error(format!(
            "{name}: expected a numpy {kind} array of shape {expected}, got {}",
            type_name(obj)
        ))
    })?;
    if !dtype_ok(array) {
        return Err(value_error(format!(
            "{name}: expected {} {kind} array of shape {expected}, got dtype {}",
            article(kind),
            array.dtype()
        )));
    }
    let shape = array.shape();
    let fits = shape.len() == dims.len()
        && shape.iter().zip(dims).all(|(&got, d)| match *d {
            Dim::Any(_) => true,
            Dim::Is(n) => got == n,
        });
    if !fits {
        return Err(value_error(format!(
            "{name}: expected {} {kind} array of shape {expected}, got shape {}",
            article(kind),
            py_shape(shape)
        )));
    }
    if let Some((_, Dim::Any(axis))) = shape
        .iter()
        .zip(dims)
        .find(|(&got, d)| got == 0 && matches!(d, Dim::Any(_)))
    {
        return Err(value_error(format!(
            "{name}: expected {} {kind} array of shape {expected} with {axis} >= 1, got shape {}",
            article(kind),
            py_shape(shape)
        )));
    }
    Ok(array)
}

/// `view` itself when it is in standard (C) layout, else a copy in standard layout.
fn standard<T: Clone>(view: ArrayViewD<'_, T>) -> CowArray<'_, T, IxDyn> {
    if view.is_standard_layout() {
        CowArray::from(view)
    } else {
        CowArray::from(view.as_standard_layout().into_owned())
    }
}

/// `array` in standard (C) layout (a transposed input maps to a transposed array).
fn standard_owned<T: Clone>(array: ndarray::ArrayD<T>) -> CowArray<'static, T, IxDyn> {
    if array.is_standard_layout() {
        CowArray::from(array)
    } else {
        CowArray::from(array.as_standard_layout().into_owned())
    }
}

fn unravel(mut flat: usize, shape: &[usize]) -> String {
    let mut index = vec![0; shape.len()];
    for (k, &n) in shape.iter().enumerate().rev() {
        index[k] = flat % n.max(1);
        flat /= n.max(1);
    }
    py_shape(&index)
}

fn check_finite<T: Copy + Into<f64>>(name: &str, view: &ArrayViewD<'_, T>) -> PyResult<()> {
    // In logical (row-major) order whatever the layout, so the index is the one numpy shows.
    match view.iter().position(|&v| !v.into().is_finite()) {
        None => Ok(()),
        Some(k) => Err(value_error(format!(
            "{name}: contains NaN or infinity (at index {})",
            unravel(k, view.shape())
        ))),
    }
}

/// A checked float32 or float64 array argument, borrowed from Python.
pub enum FloatArray<'py> {
    F32(PyReadonlyArrayDyn<'py, f32>),
    F64(PyReadonlyArrayDyn<'py, f64>),
}

impl<'py> FloatArray<'py> {
    /// Extracts `obj` as a float array of shape `dims` (see the module doc for the checks).
    pub fn extract(obj: &Bound<'py, PyAny>, name: &str, dims: &[Dim]) -> PyResult<Self> {
        Self::extract_checked(obj, name, dims, true)
    }

    /// Like [`FloatArray::extract`], but NaN is allowed (it marks a missing value).
    pub fn extract_allowing_nan(
        obj: &Bound<'py, PyAny>,
        name: &str,
        dims: &[Dim],
    ) -> PyResult<Self> {
        Self::extract_checked(obj, name, dims, false)
    }

    fn extract_checked(
        obj: &Bound<'py, PyAny>,
        name: &str,
        dims: &[Dim],
        finite: bool,
    ) -> PyResult<Self> {
        let array = checked_array(obj, name, "float", dims, |a| {
            a.cast::<PyArrayDyn<f64>>().is_ok() || a.cast::<PyArrayDyn<f32>>().is_ok()
        })?;
        let borrow_error = |e: numpy::BorrowError| value_error(format!("{name}: {e}"));
        let out = if let Ok(a) = array.cast::<PyArrayDyn<f64>>() {
            FloatArray::F64(a.try_readonly().map_err(borrow_error)?)
        } else {
            let a = array.cast::<PyArrayDyn<f32>>().expect("dtype checked");
            FloatArray::F32(a.try_readonly().map_err(borrow_error)?)
        };
        match &out {
            _ if !finite => {}
            FloatArray::F32(a) => check_finite(name, &a.as_array())?,
            FloatArray::F64(a) => check_finite(name, &a.as_array())?,
        }
        Ok(out)
    }

    pub fn shape(&self) -> Vec<usize> {
        match self {
            FloatArray::F32(a) => a.as_array().shape().to_vec(),
            FloatArray::F64(a) => a.as_array().shape().to_vec(),
        }
    }

    /// The values as float64 in standard layout: a view for contiguous float64 input, a
    /// copy otherwise.
    pub fn to_f64(&self) -> CowArray<'_, f64, IxDyn> {
        match self {
            FloatArray::F64(a) => standard(a.as_array()),
            FloatArray::F32(a) => standard_owned(a.as_array().mapv(f64::from)),
        }
    }

    /// The values as float32 in standard layout: a view for contiguous float32 input, a
    /// copy otherwise.
    pub fn to_f32(&self) -> CowArray<'_, f32, IxDyn> {
        match self {
            FloatArray::F32(a) => standard(a.as_array()),
            FloatArray::F64(a) => standard_owned(a.as_array().mapv(|v| v as f32)),
        }
    }

    /// Fails unless every value is within the CLI's coordinate bound (positions in metres).
    pub fn check_coordinates(&self, name: &str) -> PyResult<()> {
        let values = self.to_f64();
        match values.iter().position(|v| v.abs() > MAX_ABS_COORDINATE) {
            None => Ok(()),
            Some(k) => Err(value_error(format!(
                "{name}: {} at index {} is out of range (|x|, |y| <= {MAX_ABS_COORDINATE:e} m)",
                values.iter().nth(k).expect("found above"),
                unravel(k, values.shape())
            ))),
        }
    }
}

/// The values of an int64 or int32 array in logical order, whatever its layout.
fn int_values(array: &Bound<'_, PyUntypedArray>, name: &str) -> PyResult<Vec<i64>> {
    let borrow_error = |e: numpy::BorrowError| value_error(format!("{name}: {e}"));
    if let Ok(a) = array.cast::<PyArrayDyn<i64>>() {
        let r = a.try_readonly().map_err(borrow_error)?;
        Ok(r.as_array().iter().copied().collect())
    } else {
        let a = array.cast::<PyArrayDyn<i32>>().expect("dtype checked");
        let r = a.try_readonly().map_err(borrow_error)?;
        Ok(r.as_array().iter().map(|&v| i64::from(v)).collect())
    }
}

fn is_int_array(a: &Bound<'_, PyUntypedArray>) -> bool {
    a.cast::<PyArrayDyn<i64>>().is_ok() || a.cast::<PyArrayDyn<i32>>().is_ok()
}

/// Extracts a 1-d integer column (int64 or int32) of at least one row.
pub fn int_column(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<i64>> {
    let array = checked_array(obj, name, "int64", &[Dim::Any("R")], is_int_array)?;
    int_values(array, name)
}

/// Extracts an integer index array (int64 or int32) of shape `dims`, rejecting negatives.
pub fn index_array(obj: &Bound<'_, PyAny>, name: &str, dims: &[Dim]) -> PyResult<Vec<usize>> {
    let array = checked_array(obj, name, "int64", dims, is_int_array)?;
    let values = int_values(array, name)?;
    values
        .iter()
        .enumerate()
        .map(|(k, &v)| {
            usize::try_from(v).map_err(|_| {
                value_error(format!(
                    "{name}: expected non-negative indices, got {v} at index {k}"
                ))
            })
        })
        .collect()
}

/// Rows of a `[N, T, 2]` float array as per-agent position lists.
pub fn tracks_of(array: &FloatArray<'_>) -> Vec<Vec<[f64; 2]>> {
    let values = array.to_f64();
    values
        .outer_iter()
        .map(|agent| agent.outer_iter().map(|p| [p[0], p[1]]).collect())
        .collect()
}

/// World positions `[N, T, 2]` from per-agent tracks of `t` steps.
pub fn positions_array(tracks: &[Vec<[f64; 2]>], t: usize) -> Array3<f64> {
    let mut out = Array3::<f64>::zeros((tracks.len(), t, 2));
    for (i, track) in tracks.iter().enumerate() {
        for (s, p) in track.iter().take(t).enumerate() {
            out[[i, s, 0]] = p[0];
            out[[i, s, 1]] = p[1];
        }
    }
    out
}

/// Indices as an int64 array.
pub fn int64_array(values: &[usize]) -> Array1<i64> {
    values.iter().map(|&v| v as i64).collect()
}

/// Agent widths: `None` gives `default` to every agent, a number gives itself to every agent,
/// an array must have shape `[N]` with positive values.
pub fn widths(obj: Option<&Bound<'_, PyAny>>, n: usize, default: f64) -> PyResult<Vec<f64>> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(vec![default; n]);
    };
    let values = if obj.cast::<PyUntypedArray>().is_err() {
        match obj.extract::<f64>() {
            Ok(w) => vec![w; n],
            Err(_) => {
                return Err(value_error(format!(
                    "widths: expected None, a number or a numpy float array of shape [{n}], got {}",
                    type_name(obj)
                )))
            }
        }
    } else {
        let array = FloatArray::extract(obj, "widths", &[Dim::Is(n)])?;
        array.to_f64().iter().copied().collect()
    };
    if let Some((k, w)) = values
        .iter()
        .enumerate()
        .find(|(_, &w)| !(w.is_finite() && w > 0.0))
    {
        return Err(value_error(format!(
            "widths: expected positive widths in metres, got {w} at index {k}"
        )));
    }
    Ok(values)
}

/// The observed histories of a scene: `history` `[N, T_obs, 2]`, agent ids `0..N`.
pub fn histories(
    history: &Bound<'_, PyAny>,
    widths_arg: Option<&Bound<'_, PyAny>>,
    config: &Config,
) -> PyResult<Vec<AgentHistory>> {
    let array = FloatArray::extract(
        history,
        "history",
        &[Dim::Any("N"), Dim::Is(config.t_obs), Dim::Is(2)],
    )?;
    array.check_coordinates("history")?;
    let tracks = tracks_of(&array);
    let widths = widths(widths_arg, tracks.len(), config.width)?;
    Ok(tracks
        .into_iter()
        .zip(widths)
        .enumerate()
        .map(|(id, (positions, width))| AgentHistory {
            id: (id as i64).into(),
            positions,
            width,
        })
        .collect())
}

/// The future positions of the `n` agents of a scene: `future` `[n, T, 2]`.
pub fn futures(
    future: &Bound<'_, PyAny>,
    n: usize,
    config: &Config,
) -> PyResult<Vec<Vec<[f64; 2]>>> {
    let array = FloatArray::extract(
        future,
        "future",
        &[Dim::Is(n), Dim::Is(config.t_future()), Dim::Is(2)],
    )?;
    array.check_coordinates("future")?;
    Ok(tracks_of(&array))
}

/// A JSON text as a Python object (`json.loads`).
pub fn json_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

/// A Python object as JSON text (`json.dumps`).
pub fn py_to_json(obj: &Bound<'_, PyAny>) -> PyResult<String> {
    let py = obj.py();
    let text = py.import("json")?.call_method1("dumps", (obj,))?;
    Ok(text.cast::<PyString>()?.to_str()?.to_owned())
}

/// A model config as a Python dict.
pub fn config_to_py<'py>(py: Python<'py>, config: &Config) -> PyResult<Bound<'py, PyAny>> {
    json_to_py(py, &config.to_json())
}
