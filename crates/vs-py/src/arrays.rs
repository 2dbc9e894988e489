//! numpy at the boundary: C-contiguous uint8 / float32 arrays, checked on entry with a message
//! that names the argument, the expected and the received shape and dtype; outputs moved into
//! numpy without copying.

use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{
    Element, IntoPyArray, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::errors::value_err;

/// A checked, read-only view of a C-contiguous numpy array of `T`.
pub struct Checked<'py, T: Element> {
    array: numpy::PyReadonlyArrayDyn<'py, T>,
    pub shape: Vec<usize>,
}

impl<T: Element> Checked<'_, T> {
    /// The elements in C order (no copy).
    pub fn as_slice(&self) -> &[T] {
        // Contiguity was checked on entry.
        self.array.as_slice().unwrap_or(&[])
    }
}

fn describe(obj: &Bound<'_, PyAny>) -> String {
    match obj.cast::<PyUntypedArray>() {
        Ok(a) => format!("an array of dtype {} and shape {:?}", a.dtype(), a.shape()),
        Err(_) => format!(
            "a {}",
            obj.get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_else(|_| "?".into())
        ),
    }
}

/// `obj` as a C-contiguous array of `T` whose shape matches `expect` (None = any size on that
/// axis). `name` and `layout` (e.g. "(N, 128, 128, 3) uint8") appear in the error.
pub fn checked<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    layout: &str,
    expect: &[Option<usize>],
) -> PyResult<Checked<'py, T>> {
    let py = obj.py();
    let bad = || {
        value_err(format!(
            "{name} must be a C-contiguous numpy array {layout}, got {}",
            describe(obj)
        ))
    };
    let untyped = obj.cast::<PyUntypedArray>().map_err(|_| bad())?;
    if !untyped.dtype().is_equiv_to(&numpy::dtype::<T>(py)) {
        return Err(bad());
    }
    let shape = untyped.shape().to_vec();
    let shape_ok = shape.len() == expect.len()
        && shape
            .iter()
            .zip(expect)
            .all(|(&d, e)| e.is_none_or(|e| e == d));
    if !shape_ok || !untyped.is_c_contiguous() {
        return Err(bad());
    }
    let typed = obj.cast::<PyArrayDyn<T>>().map_err(|_| bad())?;
    let array = typed
        .try_readonly()
        .map_err(|e| value_err(format!("{name}: {e}")))?;
    Ok(Checked { array, shape })
}

/// A float32 array that must also be finite.
pub fn finite_f32<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    layout: &str,
    expect: &[Option<usize>],
) -> PyResult<Checked<'py, f32>> {
    let a = checked::<f32>(obj, name, layout, expect)?;
    if let Some(i) = a.as_slice().iter().position(|v| !v.is_finite()) {
        return Err(value_err(format!(
            "{name} holds a non-finite value ({}) at flat index {i}",
            a.as_slice()[i]
        )));
    }
    Ok(a)
}

/// Move `data` into a new numpy array of `shape` (no copy).
pub fn to_numpy<'py, T: Element>(
    py: Python<'py>,
    data: Vec<T>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let a = ArrayD::from_shape_vec(IxDyn(shape), data)
        .map_err(|e| value_err(format!("internal shape error: {e}")))?;
    Ok(a.into_pyarray(py))
}
