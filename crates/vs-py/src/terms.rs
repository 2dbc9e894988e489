//! The servo's per-(channel, level) terms of a batch of observations, for a model and its
//! goals: what a differentiable re-implementation of the servo's solve (the TRPO baseline on
//! the servo's weights, `vservo.baselines.servo_torch`) needs. Conversion only: the terms
//! are `BilinearDynamics::servo_terms_windowed` on the standardized pyramids the servo builds.

use pyo3::prelude::*;
use vs_dynamics::features::{FeatureMaps, FeaturePyramid, Standardizer};
use vs_dynamics::servo::ChannelTerms;
use vs_dynamics::Parallelism;

use crate::arrays::{finite_f32, to_numpy};
use crate::errors::{guard, AnyError, IntoPy};
use crate::learn::PyModel;

/// The servo terms (SPEC 4; `vs_dynamics::BilinearDynamics::servo_terms`) of a batch: raw
/// features float32 (N, C, h, w) and raw goal features float32 (N, C, h, w) (h x w the model's
/// base; one goal per row), standardized with the model's standardizer and pyramided as `ServoPolicy` does.
/// With z = y* - f(y, 0) and J the Jacobian of (channel c, level l), flat index k = l * C + c,
/// returns (zz float64 (N, n_cl) = z^T z / |y|, jz float64 (N, n_cl, 4) = J^T z / |y|,
/// jj float64 (N, n_cl, 10) = J^T J / |y| as the packed upper triangle, row by row:
/// (0,0) (0,1) (0,2) (0,3) (1,1) (1,2) (1,3) (2,2) (2,3) (3,3)).
/// `window`: the sigma of the servo's spatial window (`vs_dynamics::Window::from_sigma`; None
/// or 0: none), so that the terms are those of `ServoPolicy(..., window=sigma)`.
#[pyfunction]
#[pyo3(signature = (model, features, goals, window=None))]
#[allow(clippy::type_complexity)]
pub fn servo_terms<'py>(
    py: Python<'py>,
    model: &PyModel,
    features: &Bound<'py, PyAny>,
    goals: &Bound<'py, PyAny>,
    window: Option<f64>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let d = &model.inner.dynamics;
    let (c, (h, w)) = (d.channels, d.level_sizes()[0]);
    let layout = format!("(N, {c}, {h}, {w}) float32");
    let f = finite_f32(
        features,
        "features",
        &layout,
        &[None, Some(c), Some(h), Some(w)],
    )?;
    let n = f.shape[0];
    let g = finite_f32(
        goals,
        "goals",
        &layout,
        &[Some(n), Some(c), Some(h), Some(w)],
    )?;
    let std = model
        .inner
        .standardizer
        .clone()
        .unwrap_or_else(|| Standardizer::identity(c));
    let weights = crate::learn::servo_window(window)?.map(|w| w.pyramid_weights(&d.level_sizes()));
    let n_cl = d.n_cl();
    let (fs, gs) = (f.as_slice(), g.as_slice());
    let terms = guard(|| {
        py.detach(|| -> Result<Vec<ChannelTerms>, AnyError> {
            let mut out = vec![ChannelTerms::default(); n * n_cl];
            let size = c * h * w;
            let pyramid = |i: usize, data: &[f32]| -> Result<FeaturePyramid, AnyError> {
                let raw = FeatureMaps::new(c, h, w, data[i * size..(i + 1) * size].to_vec())?;
                Ok(FeaturePyramid::build(&raw, &std, d.n_levels())?)
            };
            for (i, chunk) in out.chunks_exact_mut(n_cl).enumerate() {
                d.servo_terms_windowed(
                    &pyramid(i, fs)?,
                    &pyramid(i, gs)?,
                    weights.as_ref(),
                    chunk,
                    Parallelism::Auto,
                )?;
            }
            Ok(out)
        })
        .py()
    })?;
    let zz: Vec<f64> = terms.iter().map(|t| t.zz).collect();
    let jz: Vec<f64> = terms.iter().flat_map(|t| t.jz).collect();
    let jj: Vec<f64> = terms.iter().flat_map(|t| t.jj).collect();
    Ok((
        to_numpy(py, zz, &[n, n_cl])?.into_any(),
        to_numpy(py, jz, &[n, n_cl, 4])?.into_any(),
        to_numpy(py, jj, &[n, n_cl, 10])?.into_any(),
    ))
}
