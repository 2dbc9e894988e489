//! Pixels and files the Python side needs computed as Rust computes them: byte block means
//! of images (vs_dynamics::block_means_u8) and file digests (vs_experiment::cache).

use std::path::PathBuf;

use pyo3::prelude::*;

use crate::arrays::{checked, to_numpy};
use crate::errors::{guard, IntoPy};

/// RGB block means of `images` uint8 (N, H, W, 3) down to `size` x `size`, rounded half up,
/// channels first: uint8 (N, 3, size, size). H and W must be multiples of `size`
/// (vs_dynamics::block_means_u8, the blocks of the pixel features).
#[pyfunction]
pub fn block_means<'py>(
    py: Python<'py>,
    images: &Bound<'py, PyAny>,
    size: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let a = checked::<u8>(
        images,
        "images",
        "(N, H, W, 3) uint8",
        &[None, None, None, Some(3)],
    )?;
    let (n, h, w) = (a.shape[0], a.shape[1], a.shape[2]);
    let mut out = Vec::with_capacity(n * 3 * size * size);
    let frame = h * w * 3;
    for k in 0..n {
        let im = &a.as_slice()[k * frame..(k + 1) * frame];
        out.extend(guard(|| vs_dynamics::block_means_u8(im, w, h, size).py())?);
    }
    Ok(to_numpy(py, out, &[n, 3, size, size])?.into_any())
}

/// Hex SHA-256 of the file at `path` (vs_experiment::cache::file_sha256, the cache's
/// digests). A missing file raises FileNotFoundError.
#[pyfunction]
pub fn file_sha256(path: PathBuf) -> PyResult<String> {
    vs_experiment::cache::file_sha256(&path).py()
}
