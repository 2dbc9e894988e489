//! The servo's per-(channel, level) terms of a batch of observations, for a model and its
//! goals: what a differentiable re-implementation of the servo's solve (the TRPO baseline on
//! the servo's weights, `vservo.baselines.servo_torch`) needs. Conversion only: the terms
//! are `BilinearDynamics::servo_terms_windowed` on the standardized pyramids the servo builds.

use pyo3::prelude::*;
use vs_dynamics::features::{FeatureMaps, FeaturePyramid, Standardizer};
use vs_dynamics::servo::{ChannelTerms, Theta};
use vs_dynamics::{Parallelism, ServoPolicy};

use crate::arrays::{finite_f32, to_numpy, Checked};
use crate::errors::{guard, AnyError, IntoPy};
use crate::learn::PyModel;

/// The servo terms (SPEC 4; `vs_dynamics::BilinearDynamics::servo_terms`) of a batch: raw
/// features float32 (N, C, h, w) and raw goal features float32 (N, C, h, w) (h x w the model's
/// base; one goal per row), standardized with the model's standardizer and pyramided as `ServoPolicy` does.
/// With z = y* - f(y, 0) and J the Jacobian of (channel c, level l), flat index k = l * C + c,
/// returns (zz float64 (N, n_cl) = z^T z / |y|, jz float64 (N, n_cl, 4) = J^T z / |y|,
/// jj float64 (N, n_cl, 10) = J^T J / |y| as the packed upper triangle, row by row:
/// (0,0) (0,1) (0,2) (0,3) (1,1) (1,2) (1,3) (2,2) (2,3) (3,3)).
/// `servo`: the servo whose terms these are (`servo=` as everywhere; its window weighs the
/// terms, so that they are those of `ServoPolicy(..., servo=servo)`). The terms of one step
/// carry no state: a servo with a feedforward is [`PyServoTermsBatch`]'s, a ValueError here.
#[pyfunction]
#[pyo3(signature = (model, features, goals, servo=None))]
#[allow(clippy::type_complexity)]
pub fn servo_terms<'py>(
    py: Python<'py>,
    model: &PyModel,
    features: &Bound<'py, PyAny>,
    goals: &Bound<'py, PyAny>,
    servo: Option<&Bound<'py, PyAny>>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let d = &model.inner.dynamics;
    let (c, (h, w)) = (d.channels, d.level_sizes()[0]);
    let f = feature_batch(features, "features", ("N", None), c, (h, w))?;
    let n = f.shape[0];
    let g = feature_batch(goals, "goals", ("N", Some(n)), c, (h, w))?;
    let std = model
        .inner
        .standardizer
        .clone()
        .unwrap_or_else(|| Standardizer::identity(c));
    let spec = crate::params::servo_spec(servo)?;
    if spec.feedforward.is_some() {
        return Err(crate::errors::value_err(
            "servo_terms: a servo with a feedforward carries state from step to step: use ServoTermsBatch (or servo={..., \"feedforward\": 0})",
        ));
    }
    let weights = spec.window.map(|w| w.pyramid_weights(&d.level_sizes()));
    let n_cl = d.n_cl();
    let (fs, gs) = (f.as_slice(), g.as_slice());
    let terms = guard(|| {
        py.detach(|| -> Result<Vec<ChannelTerms>, AnyError> {
            let mut out = vec![ChannelTerms::default(); n * n_cl];
            let pyramid =
                |i: usize, data: &[f32]| row_pyramid(data, i, c, (h, w), &std, d.n_levels());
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

/// The servo terms of N tasks over their episodes: one `ServoPolicy` per task (theta = 1; the
/// terms do not depend on theta), so that a servo with state between steps (the feedforward
/// of its prediction residual) gives the terms `ServoPolicy(..., window, feedforward)` acts
/// on. Per step: `set_goals` for the tasks that (re)started, `terms` of every task's current
/// raw features, then `applied` with the actions the tasks took.
#[pyclass(name = "ServoTermsBatch", module = "vservo._core")]
pub struct PyServoTermsBatch {
    servos: Vec<ServoPolicy>,
    std: Standardizer,
    channels: usize,
    size: (usize, usize),
    n_levels: usize,
    n_cl: usize,
}

/// `obj` as a finite float32 (rows, c, h, w) batch of raw features: `rows` is its name in the
/// error's layout and its count (None: any).
fn feature_batch<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    (label, rows): (&str, Option<usize>),
    c: usize,
    (h, w): (usize, usize),
) -> PyResult<Checked<'py, f32>> {
    let layout = format!("({label}, {c}, {h}, {w}) float32");
    finite_f32(obj, name, &layout, &[rows, Some(c), Some(h), Some(w)])
}

impl PyServoTermsBatch {
    fn pyramid(&self, data: &[f32], i: usize) -> Result<FeaturePyramid, AnyError> {
        row_pyramid(data, i, self.channels, self.size, &self.std, self.n_levels)
    }
}

/// The standardized pyramid of row `i` of a (N, c, h, w) batch of raw features, as
/// `ServoPolicy` builds it.
fn row_pyramid(
    data: &[f32],
    i: usize,
    c: usize,
    (h, w): (usize, usize),
    std: &Standardizer,
    n_levels: usize,
) -> Result<FeaturePyramid, AnyError> {
    let n = c * h * w;
    let raw = FeatureMaps::new(c, h, w, data[i * n..(i + 1) * n].to_vec())?;
    Ok(FeaturePyramid::build(&raw, std, n_levels)?)
}

#[pymethods]
impl PyServoTermsBatch {
    /// `n` tasks of `model`'s servo acting as `servo` says (`servo=` as everywhere).
    #[new]
    #[pyo3(signature = (model, n, servo=None))]
    fn new(model: &PyModel, n: usize, servo: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        if n == 0 {
            return Err(crate::errors::value_err("n must be >= 1"));
        }
        let spec = crate::params::servo_spec(servo)?;
        let d = std::sync::Arc::new(model.inner.dynamics.clone());
        let servos = (0..n)
            .map(|_| ServoPolicy::new(d.clone(), Theta::ones(d.n_cl()), spec))
            .collect::<Result<Vec<_>, _>>()
            .py()?;
        Ok(Self {
            servos,
            std: model
                .inner
                .standardizer
                .clone()
                .unwrap_or_else(|| Standardizer::identity(d.channels)),
            channels: d.channels,
            size: d.level_sizes()[0],
            n_levels: d.n_levels(),
            n_cl: d.n_cl(),
        })
    }

    /// New goals (raw goal features float32 (k, C, h, w)) for the tasks `indices` (a new
    /// episode each: the feedforward's state is cleared).
    fn set_goals(&mut self, indices: Vec<usize>, goals: &Bound<'_, PyAny>) -> PyResult<()> {
        let rows = ("k", Some(indices.len()));
        let g = feature_batch(goals, "goals", rows, self.channels, self.size)?;
        for (k, &i) in indices.iter().enumerate() {
            if i >= self.servos.len() {
                return Err(crate::errors::value_err(format!(
                    "task index {i} out of range (n = {})",
                    self.servos.len()
                )));
            }
            let p = self.pyramid(g.as_slice(), k).py()?;
            self.servos[i].set_goal(&p).py()?;
        }
        Ok(())
    }

    /// The terms (zz, jz, jj as `servo_terms` returns them) of every task's current raw
    /// features float32 (n, C, h, w); every task needs a goal.
    #[allow(clippy::type_complexity)]
    fn terms<'py>(
        &mut self,
        py: Python<'py>,
        features: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let n = self.servos.len();
        let rows = ("n", Some(n));
        let f = feature_batch(features, "features", rows, self.channels, self.size)?;
        let (mut zz, mut jz, mut jj) = (
            Vec::with_capacity(n * self.n_cl),
            Vec::with_capacity(n * self.n_cl * 4),
            Vec::with_capacity(n * self.n_cl * 10),
        );
        for i in 0..n {
            let p = self.pyramid(f.as_slice(), i).py()?;
            let terms = guard(|| self.servos[i].observe(&p).map(|t| t.to_vec()).py())?;
            zz.extend(terms.iter().map(|t| t.zz));
            jz.extend(terms.iter().flat_map(|t| t.jz));
            jj.extend(terms.iter().flat_map(|t| t.jj));
        }
        Ok((
            to_numpy(py, zz, &[n, self.n_cl])?.into_any(),
            to_numpy(py, jz, &[n, self.n_cl, 4])?.into_any(),
            to_numpy(py, jj, &[n, self.n_cl, 10])?.into_any(),
        ))
    }

    /// The normalized actions float (n, 4) the tasks took after the last `terms` (the
    /// feedforward predicts from them).
    fn applied(&mut self, actions: &Bound<'_, PyAny>) -> PyResult<()> {
        let n = self.servos.len();
        let a = crate::arrays::checked::<f32>(
            actions,
            "actions",
            "(n, 4) float32",
            &[Some(n), Some(4)],
        )?;
        for (i, s) in self.servos.iter_mut().enumerate() {
            let u: [f64; 4] = std::array::from_fn(|j| a.as_slice()[i * 4 + j] as f64);
            s.applied(&u).py()?;
        }
        Ok(())
    }
}
