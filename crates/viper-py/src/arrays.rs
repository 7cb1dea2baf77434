//! Reading numpy arrays: shape and dtype checks with clear errors, zero-copy slices.

use std::borrow::Cow;
use std::fmt::Display;

use numpy::{
    PyArray1, PyArray2, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArray2, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use rayon::prelude::*;

/// A `ValueError` carrying `e`'s message.
pub(crate) fn value_error(e: impl Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// `obj` as an ndarray that is C-contiguous and aligned: `numpy.require(obj, None, "CA")`,
/// which returns a conforming array itself (no copy) and copies anything else (a transposed
/// view, a list).
fn c_array<'py>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<Bound<'py, PyUntypedArray>> {
    let py = obj.py();
    let required = py
        .import("numpy")?
        .call_method1("require", (obj, py.None(), "CA"))?;
    required.cast_into::<PyUntypedArray>().map_err(|e| {
        PyTypeError::new_err(format!(
            "{name} must be a numpy array, got {}",
            e.into_inner().get_type()
        ))
    })
}

/// Side N of a square N×N matrix with N ≥ 1.
fn square_side(array: &Bound<'_, PyUntypedArray>, name: &str) -> PyResult<usize> {
    match *array.shape() {
        [0, 0] => Err(PyValueError::new_err(format!(
            "{name} is empty (0×0): no query to evaluate"
        ))),
        [rows, cols] if rows == cols => Ok(rows),
        [rows, cols] => Err(PyValueError::new_err(format!(
            "{name} must be a square N×N matrix, got shape ({rows}, {cols})"
        ))),
        ref other => Err(PyValueError::new_err(format!(
            "{name} must be a 2-D N×N matrix, got a {}-D array of shape {other:?}",
            other.len()
        ))),
    }
}

fn dtype_name(array: &Bound<'_, PyUntypedArray>) -> String {
    array.dtype().to_string()
}

/// A contiguous slice of a readonly array (`np.require` made it C-contiguous and aligned).
fn slice_of<'a, T: numpy::Element, D: numpy::ndarray::Dimension>(
    array: &'a numpy::PyReadonlyArray<'_, T, D>,
    name: &str,
) -> PyResult<&'a [T]> {
    array
        .as_slice()
        .map_err(|_| PyValueError::new_err(format!("{name}: not a contiguous, aligned array")))
}

fn readonly<'py, T: numpy::Element>(
    array: &Bound<'py, PyArray2<T>>,
) -> PyResult<PyReadonlyArray2<'py, T>> {
    array.try_readonly().map_err(value_error)
}

/// A float matrix in its stored precision.
pub(crate) enum FloatArray<'py> {
    F32(PyReadonlyArray2<'py, f32>),
    F64(PyReadonlyArray2<'py, f64>),
}

/// A borrowed float matrix, row-major.
#[derive(Clone, Copy)]
pub(crate) enum FloatSlice<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
}

impl<'py> FloatArray<'py> {
    fn from_array(array: &Bound<'py, PyUntypedArray>) -> PyResult<Option<Self>> {
        if let Ok(a) = array.cast::<PyArray2<f32>>() {
            return Ok(Some(FloatArray::F32(readonly(a)?)));
        }
        if let Ok(a) = array.cast::<PyArray2<f64>>() {
            return Ok(Some(FloatArray::F64(readonly(a)?)));
        }
        Ok(None)
    }

    pub(crate) fn slice(&self, name: &str) -> PyResult<FloatSlice<'_>> {
        Ok(match self {
            FloatArray::F32(a) => FloatSlice::F32(slice_of(a, name)?),
            FloatArray::F64(a) => FloatSlice::F64(slice_of(a, name)?),
        })
    }
}

/// An N×N similarity matrix (float32 or float64), read in place where possible.
pub(crate) fn similarity_matrix<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
) -> PyResult<(usize, FloatArray<'py>)> {
    let array = c_array(obj, name)?;
    let n = square_side(&array, name)?;
    match FloatArray::from_array(&array)? {
        Some(a) => Ok((n, a)),
        None => Err(PyValueError::new_err(format!(
            "{name} must have dtype float32 or float64 (native byte order), got {}",
            dtype_name(&array)
        ))),
    }
}

/// A relevance matrix: a boolean mask (read as its bytes) or a float ground truth.
pub(crate) enum RelevanceArray<'py> {
    Mask(PyReadonlyArray2<'py, u8>),
    Float(FloatArray<'py>),
}

/// A borrowed relevance matrix.
#[derive(Clone, Copy)]
pub(crate) enum RelevanceSlice<'a> {
    /// The bytes of a numpy bool array (0 or 1 each, checked before use).
    Mask(&'a [u8]),
    /// Ground-truth values; relevant where `value > threshold`.
    Float(FloatSlice<'a>, f64),
}

/// An N×N relevance matrix: bool (used as is, `threshold` must be `None`), or float32/float64
/// ground truth with `threshold` (relevant where `G > threshold`, as `viper metrics`).
pub(crate) fn relevance_matrix<'py>(
    obj: &Bound<'py, PyAny>,
    threshold: Option<f64>,
    name: &str,
) -> PyResult<(usize, RelevanceArray<'py>)> {
    let array = c_array(obj, name)?;
    let n = square_side(&array, name)?;
    let py = obj.py();
    if array.dtype().is_equiv_to(&numpy::dtype::<bool>(py)) {
        if threshold.is_some() {
            return Err(PyValueError::new_err(format!(
                "{name} is a boolean mask: pass threshold=None (a threshold applies to float \
                 ground truth)"
            )));
        }
        // Read the mask as bytes: a Rust `bool` must be 0 or 1, which is checked before use.
        let bytes = array.call_method1("view", (py.import("numpy")?.getattr("uint8")?,))?;
        let bytes = bytes
            .cast_into::<PyArray2<u8>>()
            .map_err(|_| PyValueError::new_err(format!("{name}: cannot view the mask as bytes")))?;
        return Ok((n, RelevanceArray::Mask(readonly(&bytes)?)));
    }
    match FloatArray::from_array(&array)? {
        Some(a) => match threshold {
            Some(t) if t.is_finite() => Ok((n, RelevanceArray::Float(a))),
            Some(t) => Err(PyValueError::new_err(format!(
                "threshold must be a finite number, got {t}"
            ))),
            None => Err(PyValueError::new_err(format!(
                "{name} has dtype {}: pass threshold=T (relevant where {name} > T) or a \
                 boolean mask",
                dtype_name(&array)
            ))),
        },
        None => Err(PyValueError::new_err(format!(
            "{name} must have dtype bool, float32 or float64 (native byte order), got {}",
            dtype_name(&array)
        ))),
    }
}

impl RelevanceArray<'_> {
    pub(crate) fn slice(&self, threshold: Option<f64>, name: &str) -> PyResult<RelevanceSlice<'_>> {
        Ok(match self {
            RelevanceArray::Mask(a) => RelevanceSlice::Mask(slice_of(a, name)?),
            RelevanceArray::Float(a) => RelevanceSlice::Float(
                a.slice(name)?,
                threshold.ok_or_else(|| PyValueError::new_err("threshold is required"))?,
            ),
        })
    }
}

/// Entries per parallel work item of the element-wise passes.
const CHUNK: usize = 1 << 16;

/// Index of the first NaN or infinite value, scanning chunks in parallel.
fn first_non_finite<T: Copy + Sync>(
    data: &[T],
    finite: impl Fn(T) -> bool + Sync,
) -> Option<usize> {
    data.par_chunks(CHUNK)
        .enumerate()
        .find_map_first(|(c, chunk)| {
            // branch-free AND over the chunk (vectorises); locate only when it fails
            if chunk.iter().fold(true, |ok, &v| ok & finite(v)) {
                None
            } else {
                chunk
                    .iter()
                    .position(|&v| !finite(v))
                    .map(|k| c * CHUNK + k)
            }
        })
}

/// `ValueError` naming the first non-finite entry of an N-column matrix, if any.
pub(crate) fn check_finite(values: FloatSlice<'_>, n: usize, name: &str) -> PyResult<()> {
    let bad = match values {
        FloatSlice::F32(s) => first_non_finite(s, f32::is_finite),
        FloatSlice::F64(s) => first_non_finite(s, f64::is_finite),
    };
    match bad {
        None => Ok(()),
        Some(k) => Err(PyValueError::new_err(format!(
            "{name}[{}, {}] is not finite (NaN or infinite)",
            k / n,
            k % n
        ))),
    }
}

/// The boolean relevance mask: the caller's bool array in place, or `G > threshold` computed
/// in parallel (the comparison in f64, as `viper metrics`). Checks the mask's bytes and the
/// ground truth's finiteness.
pub(crate) fn relevance_mask<'a>(
    relevance: RelevanceSlice<'a>,
    n: usize,
    name: &str,
) -> PyResult<Cow<'a, [bool]>> {
    match relevance {
        RelevanceSlice::Mask(bytes) => {
            if let Some(k) = bytes
                .par_chunks(CHUNK)
                .enumerate()
                .find_map_first(|(c, chunk)| {
                    if chunk.iter().fold(0u8, |acc, &b| acc | b) <= 1 {
                        None
                    } else {
                        chunk.iter().position(|&b| b > 1).map(|k| c * CHUNK + k)
                    }
                })
            {
                return Err(PyValueError::new_err(format!(
                    "{name}[{}, {}] is not a valid boolean (byte value {})",
                    k / n,
                    k % n,
                    bytes[k]
                )));
            }
            // SAFETY: every byte is 0 or 1 (checked above), the valid bit patterns of `bool`,
            // which has the size and alignment of `u8`; the lifetime is the bytes' lifetime.
            let mask =
                unsafe { std::slice::from_raw_parts(bytes.as_ptr().cast::<bool>(), bytes.len()) };
            Ok(Cow::Borrowed(mask))
        }
        RelevanceSlice::Float(values, threshold) => {
            check_finite(values, n, name)?;
            let mask: Vec<bool> = match values {
                FloatSlice::F32(s) => s.par_iter().map(|&g| f64::from(g) > threshold).collect(),
                FloatSlice::F64(s) => s.par_iter().map(|&g| g > threshold).collect(),
            };
            Ok(Cow::Owned(mask))
        }
    }
}

/// A small float64 array of `ndim` dimensions from any array-like (`numpy.asarray`), as
/// `(shape, row-major values)`.
pub(crate) fn small_f64(
    obj: &Bound<'_, PyAny>,
    ndim: usize,
    name: &str,
) -> PyResult<(Vec<usize>, Vec<f64>)> {
    let py = obj.py();
    let array = py
        .import("numpy")?
        .call_method1("asarray", (obj, "float64"))?;
    let array = array
        .cast_into::<PyUntypedArray>()
        .map_err(|_| PyTypeError::new_err(format!("{name} must be array-like")))?;
    if array.ndim() != ndim {
        return Err(PyValueError::new_err(format!(
            "{name} must be {ndim}-D, got a {}-D array of shape {:?}",
            array.ndim(),
            array.shape()
        )));
    }
    let shape = array.shape().to_vec();
    let values: Vec<f64> = match array.cast::<numpy::PyArrayDyn<f64>>() {
        Ok(a) => a
            .try_readonly()
            .map_err(value_error)?
            .as_array()
            .iter()
            .copied()
            .collect(),
        Err(_) => {
            return Err(PyValueError::new_err(format!(
                "{name}: not a float64 array"
            )))
        }
    };
    Ok((shape, values))
}

/// A small float32 array of `ndim` dimensions from any array-like, as `(shape, values)`.
pub(crate) fn small_f32(
    obj: &Bound<'_, PyAny>,
    ndim: usize,
    name: &str,
) -> PyResult<(Vec<usize>, Vec<f32>)> {
    let (shape, values) = small_f64(obj, ndim, name)?;
    Ok((shape, values.into_iter().map(|v| v as f32).collect()))
}

/// A 1-D int64 numpy array of indices.
pub(crate) fn index_array<'py>(py: Python<'py>, values: &[usize]) -> Bound<'py, PyArray1<i64>> {
    // indices come from slices of at most isize::MAX elements, so they fit in i64
    PyArray1::from_iter(py, values.iter().map(|&v| v as i64))
}
