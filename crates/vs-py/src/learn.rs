//! The method from Python: data sets, standardizer, dynamics models, theta, the servo, FQI,
//! CEM, evaluation and the whole pipeline. Each function converts its arguments, calls the
//! Rust function of the same name in vs-dynamics / vs-fqi, and converts the result back.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use vs_dynamics::bilinear::Variant;
use vs_dynamics::dataset::{DatasetFeatures, DynamicsDataset, FeatureData, FeatureDtype};
use vs_dynamics::extractor::{FeatureExtractor, PixelFeatures, PIXELS};
use vs_dynamics::features::{FeatureMaps, FeaturePyramid, Standardizer, FEATURE_SIZE};
use vs_dynamics::model::ModelFile;
use vs_dynamics::servo::Theta;
use vs_dynamics::train::{train_from_dataset, TrainParams, TrainReport};
use vs_dynamics::ServoPolicy;
use vs_experiment::artifacts::{prepare, Artifact};
use vs_experiment::datagen::{dataset_features, generate, DataParams};
use vs_experiment::on_model::{cem_space, episodes as on_model_episodes, OnModel};
use vs_experiment::pipeline::{run_with_extractor, RunConfig};
use vs_fqi::cem::CemParams;
use vs_fqi::fqi::FqiParams;
use vs_protocol::Progress;
use vs_sim::cars::CarSet;
use vs_sim::task::TaskParams;

use crate::arrays::{checked, finite_f32, to_numpy};
use crate::errors::{guard, run_long, value_err, IntoPy, PyErrSlot};
use crate::extractor::PyExtractor;
use crate::params::{from_json, merged, run_config, servo_spec};

pub(crate) fn progress(show: bool) -> Progress {
    if show {
        Progress::Bar
    } else {
        Progress::Hidden
    }
}

pub(crate) fn car_set(s: &str) -> PyResult<CarSet> {
    s.parse().map_err(value_err)
}

/// "f32", "f16" or "auto" (f32 for pixels, f16 otherwise, as the pipeline's default).
fn feature_dtype(s: &str, kind: &str) -> PyResult<FeatureDtype> {
    match s {
        "f32" => Ok(FeatureDtype::F32),
        "f16" => Ok(FeatureDtype::F16),
        "auto" if kind == PIXELS => Ok(FeatureDtype::F32),
        "auto" => Ok(FeatureDtype::F16),
        _ => Err(value_err(format!(
            "dtype must be \"f32\", \"f16\" or \"auto\", got {s:?}"
        ))),
    }
}

/// The extractor for `features` (a Python callable) or, when None, the one `kind` implies
/// (pixels only: deep features must be passed as a callable).
fn extractor_for(
    features: Option<&Bound<'_, PyAny>>,
    kind: &str,
    slot: &PyErrSlot,
) -> PyResult<Box<dyn FeatureExtractor>> {
    match features {
        Some(f) => Ok(Box::new(PyExtractor::new(f, slot.clone())?)),
        None if kind == PIXELS => Ok(Box::new(PixelFeatures)),
        None => Err(value_err(format!(
            "this model uses {kind:?} features: pass features=<callable>, e.g. \
             vservo.features.open_extractor({kind:?})"
        ))),
    }
}

// ----------------------------------------------------------------------------------------
// Data sets.

/// Trajectories of images and normalized actions for learning the dynamics (SPEC 1).
#[pyclass(name = "DynamicsDataset", module = "vservo._core")]
pub struct PyDataset {
    pub inner: DynamicsDataset,
}

#[pymethods]
impl PyDataset {
    /// Read a data set file (safetensors) written by `save`, `fqi data` or the pipeline cache.
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let inner = py.detach(|| DynamicsDataset::load(&path)).py()?;
        Ok(Self { inner })
    }

    /// Write to `path` atomically.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        py.detach(|| self.inner.save(&path)).py()
    }

    /// Build a data set from arrays: images uint8 (N, T+1, H, W, 3), actions float32
    /// (N, T, 4), car_models uint32 (N,), optional raw features float32 (N, T+1, C, h, w)
    /// named `feature_kind`.
    #[staticmethod]
    #[pyo3(signature = (images, actions, car_models, features=None, feature_kind=None))]
    fn from_arrays(
        images: &Bound<'_, PyAny>,
        actions: &Bound<'_, PyAny>,
        car_models: &Bound<'_, PyAny>,
        features: Option<&Bound<'_, PyAny>>,
        feature_kind: Option<String>,
    ) -> PyResult<Self> {
        guard(|| {
            let im = checked::<u8>(
                images,
                "images",
                "(N, T+1, H, W, 3) uint8",
                &[None, None, None, None, Some(3)],
            )?;
            let (n, t1, h, w) = (im.shape[0], im.shape[1], im.shape[2], im.shape[3]);
            if t1 < 2 {
                return Err(value_err("images need T+1 >= 2 frames per trajectory"));
            }
            let act = finite_f32(
                actions,
                "actions",
                "(N, T, 4) float32",
                &[Some(n), Some(t1 - 1), Some(4)],
            )?;
            let cm = checked::<u32>(car_models, "car_models", "(N,) uint32", &[Some(n)])?;
            let feats = match features {
                None => None,
                Some(f) => {
                    let a = finite_f32(
                        f,
                        "features",
                        "(N, T+1, C, h, w) float32",
                        &[Some(n), Some(t1), None, None, None],
                    )?;
                    Some(DatasetFeatures {
                        kind: feature_kind
                            .clone()
                            .unwrap_or_else(|| "python:array".into()),
                        channels: a.shape[2],
                        height: a.shape[3],
                        width: a.shape[4],
                        data: FeatureData::from_f32(a.as_slice().to_vec(), FeatureDtype::F32),
                    })
                }
            };
            let inner = DynamicsDataset {
                n_traj: n,
                horizon: t1 - 1,
                height: h,
                width: w,
                images: im.as_slice().to_vec(),
                actions: act.as_slice().to_vec(),
                car_models: cm.as_slice().to_vec(),
                features: feats,
                metadata: Default::default(),
            };
            inner.check().py()?;
            Ok(Self { inner })
        })
    }

    /// Number of trajectories N.
    #[getter]
    fn n_traj(&self) -> usize {
        self.inner.n_traj
    }

    /// Steps per trajectory T (each trajectory has T+1 images).
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon
    }

    /// Images, uint8 (N, T+1, H, W, 3) (a copy).
    #[getter]
    fn images<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = &self.inner;
        Ok(to_numpy(
            py,
            d.images.clone(),
            &[d.n_traj, d.horizon + 1, d.height, d.width, 3],
        )?
        .into_any())
    }

    /// Normalized actions, float32 (N, T, 4) (a copy).
    #[getter]
    fn actions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = &self.inner;
        Ok(to_numpy(py, d.actions.clone(), &[d.n_traj, d.horizon, 4])?.into_any())
    }

    /// Car model index of each trajectory, uint32 (N,).
    #[getter]
    fn car_models<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        Ok(to_numpy(py, self.inner.car_models.clone(), &[self.inner.n_traj])?.into_any())
    }

    /// Raw features float32 (N, T+1, C, h, w), or None.
    #[getter]
    fn features<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        let d = &self.inner;
        d.features
            .as_ref()
            .map(|f| {
                Ok(to_numpy(
                    py,
                    f.data.to_f32_vec(),
                    &[d.n_traj, d.horizon + 1, f.channels, f.height, f.width],
                )?
                .into_any())
            })
            .transpose()
    }

    /// Name of the stored features ("pixels", "efficientnet-lite0:block3", ...), or None.
    #[getter]
    fn feature_kind(&self) -> Option<String> {
        self.inner.features.as_ref().map(|f| f.kind.clone())
    }

    /// Provenance entries (seed, car names, ...).
    #[getter]
    fn metadata(&self) -> std::collections::BTreeMap<String, String> {
        self.inner.metadata.clone()
    }

    /// How the features are stored: "f32" or "f16".
    #[getter]
    fn feature_dtype(&self) -> Option<&'static str> {
        self.inner.features.as_ref().map(|f| match f.data.dtype() {
            FeatureDtype::F32 => "f32",
            FeatureDtype::F16 => "f16",
        })
    }

    /// A copy with the raw features of every frame computed by `features` (a callable, see
    /// `vservo.features`); None computes pixel features. `dtype`: "f32", "f16" or "auto"
    /// (f32 for pixels, f16 for anything else).
    #[pyo3(signature = (features=None, progress=true, dtype="auto"))]
    fn with_features(
        &self,
        py: Python<'_>,
        features: Option<&Bound<'_, PyAny>>,
        progress: bool,
        dtype: &str,
    ) -> PyResult<Self> {
        let slot = PyErrSlot::default();
        let mut ex = extractor_for(features, PIXELS, &slot)?;
        let dtype = feature_dtype(dtype, ex.kind())?;
        let ds = &self.inner;
        let f = run_long(py, &slot, || {
            dataset_features(ds, ex.as_mut(), dtype, self::progress(progress))
        })?;
        let mut inner = self.inner.clone();
        inner.features = Some(f);
        Ok(Self { inner })
    }

    fn __repr__(&self) -> String {
        let d = &self.inner;
        format!(
            "DynamicsDataset({} trajectories x {} steps, {}x{} images, features {:?})",
            d.n_traj,
            d.horizon,
            d.width,
            d.height,
            d.features.as_ref().map(|f| f.kind.as_str())
        )
    }
}

/// Roll out the data policy and collect its full-length trajectories (SPEC 1, paper
/// appendix C). `data`: DataParams overrides (trajectories, steps, cars, seed, parallel,
/// policy, ...) onto its defaults.
#[pyfunction]
#[pyo3(signature = (task=None, data=None, features=None, progress=true))]
pub fn generate_dynamics_data(
    py: Python<'_>,
    task: Option<&Bound<'_, PyDict>>,
    data: Option<&Bound<'_, PyDict>>,
    features: Option<&Bound<'_, PyAny>>,
    progress: bool,
) -> PyResult<PyDataset> {
    let task: TaskParams = merged(task, "task")?;
    let params: DataParams = merged(data, "data")?;
    let slot = PyErrSlot::default();
    let mut ex = match features {
        Some(f) => Some(extractor_for(Some(f), PIXELS, &slot)?),
        None => None,
    };
    let inner = run_long(py, &slot, || -> anyhow::Result<DynamicsDataset> {
        let mut ds = generate(&task, &params, self::progress(progress))?;
        if let Some(ex) = ex.as_mut() {
            let dtype = feature_dtype("auto", ex.kind())?;
            ds.features = Some(dataset_features(
                &ds,
                ex.as_mut(),
                dtype,
                self::progress(progress),
            )?);
        }
        Ok(ds)
    })?;
    Ok(PyDataset { inner })
}

// ----------------------------------------------------------------------------------------
// Standardizer and models.

/// Per-channel standardization (y - mean_c) / std_c (SPEC 2).
#[pyclass(name = "Standardizer", module = "vservo._core")]
#[derive(Clone)]
pub struct PyStandardizer {
    pub inner: Standardizer,
}

/// Raw feature maps float32 (N, C, H, W), finite, as maps, with the array's shape.
fn maps_arg(features: &Bound<'_, PyAny>, name: &str) -> PyResult<(Vec<FeatureMaps>, Vec<usize>)> {
    let a = finite_f32(features, name, "(N, C, H, W) float32", &[None; 4])?;
    let (c, h, w) = (a.shape[1], a.shape[2], a.shape[3]);
    let maps = a
        .as_slice()
        .chunks_exact(c * h * w)
        .map(|d| FeatureMaps {
            channels: c,
            height: h,
            width: w,
            data: d.to_vec(),
        })
        .collect();
    Ok((maps, a.shape))
}

/// The pyramid of `model` for raw features float32 (C, h, w) at its base level: standardized
/// by its standardizer (none: identity), then pooled to its levels.
fn model_pyramid(
    model: &ModelFile,
    features: &Bound<'_, PyAny>,
    name: &str,
) -> PyResult<FeaturePyramid> {
    let c = model.dynamics.channels;
    let (h, w) = model
        .dynamics
        .level_sizes()
        .first()
        .copied()
        .unwrap_or((FEATURE_SIZE, FEATURE_SIZE));
    let a = finite_f32(
        features,
        name,
        &format!("({c}, {h}, {w}) float32"),
        &[Some(c), Some(h), Some(w)],
    )?;
    let raw = FeatureMaps::new(c, h, w, a.as_slice().to_vec()).py()?;
    raw_pyramid(model, &raw)
}

/// The pyramid of `model` for raw base-level maps `raw`.
fn raw_pyramid(model: &ModelFile, raw: &FeatureMaps) -> PyResult<FeaturePyramid> {
    let std = model
        .standardizer
        .clone()
        .unwrap_or_else(|| Standardizer::identity(raw.channels));
    FeaturePyramid::build(raw, &std, model.dynamics.n_levels()).py()
}

#[pymethods]
impl PyStandardizer {
    /// Fit mean and population std per channel over raw features float32 (N, C, H, W).
    #[staticmethod]
    fn fit(features: &Bound<'_, PyAny>) -> PyResult<Self> {
        guard(|| {
            let (maps, _) = maps_arg(features, "features")?;
            Ok(Self {
                inner: Standardizer::fit(&maps).py()?,
            })
        })
    }

    /// A standardizer from per-channel mean and std (float32 arrays of length C, std > 0).
    #[new]
    fn new(mean: Vec<f32>, std: Vec<f32>) -> PyResult<Self> {
        let inner = Standardizer { mean, std };
        inner.check().py()?;
        Ok(Self { inner })
    }

    /// Per-channel means, float32 (C,).
    #[getter]
    fn mean<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        Ok(to_numpy(py, self.inner.mean.clone(), &[self.inner.mean.len()])?.into_any())
    }

    /// Per-channel standard deviations, float32 (C,).
    #[getter]
    fn std<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        Ok(to_numpy(py, self.inner.std.clone(), &[self.inner.std.len()])?.into_any())
    }

    /// Standardized copy of raw features float32 (N, C, H, W).
    fn apply<'py>(
        &self,
        py: Python<'py>,
        features: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        guard(|| {
            let (maps, shape) = maps_arg(features, "features")?;
            let mut out = Vec::with_capacity(shape.iter().product());
            for m in maps {
                out.extend(self.inner.apply(&m).py()?.data);
            }
            Ok(to_numpy(py, out, &shape)?.into_any())
        })
    }

    fn __repr__(&self) -> String {
        format!("Standardizer({} channels)", self.inner.channels())
    }
}

/// A trained bilinear feature-dynamics model with its standardizer and feature kind: the
/// file an onboard servo loads (SPEC 3).
#[pyclass(name = "BilinearDynamics", module = "vservo._core")]
pub struct PyModel {
    pub inner: ModelFile,
    pub report: Option<TrainReport>,
}

impl PyModel {
    fn pyramid_of(&self, features: &Bound<'_, PyAny>, name: &str) -> PyResult<FeaturePyramid> {
        model_pyramid(&self.inner, features, name)
    }
}

fn pyramid_list<'py>(py: Python<'py>, p: &FeaturePyramid) -> PyResult<Bound<'py, PyList>> {
    let items = p
        .levels
        .iter()
        .map(|m| to_numpy(py, m.data.clone(), &[m.channels, m.height, m.width]))
        .collect::<PyResult<Vec<_>>>()?;
    PyList::new(py, items)
}

#[pymethods]
impl PyModel {
    /// Read a model file written by `save`, `fqi train` or the pipeline cache.
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let inner = py.detach(|| ModelFile::load(&path)).py()?;
        Ok(Self {
            inner,
            report: None,
        })
    }

    /// Write to `path` atomically.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        py.detach(|| self.inner.save(&path)).py()
    }

    /// The features the model was trained on ("pixels", "efficientnet-lite0:block3", ...).
    #[getter]
    fn feature_kind(&self) -> String {
        self.inner.feature_kind.clone()
    }

    /// Channels C.
    #[getter]
    fn channels(&self) -> usize {
        self.inner.dynamics.channels
    }

    /// (H, W) of each pyramid level, finest first.
    #[getter]
    fn levels(&self) -> Vec<(usize, usize)> {
        self.inner.dynamics.level_sizes()
    }

    /// Number of (channel, level) terms; |theta| = n_cl + 4.
    #[getter]
    fn n_cl(&self) -> usize {
        self.inner.dynamics.n_cl()
    }

    /// "locally_connected" or "fully_connected".
    #[getter]
    fn variant(&self) -> &'static str {
        self.inner.dynamics.variant.as_str()
    }

    /// The training report (losses, validation vs no-change) when trained in this process.
    #[getter]
    fn report<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        self.report.as_ref().map(|r| from_json(py, r)).transpose()
    }

    /// The standardizer of raw features, if the model has one.
    #[getter]
    fn standardizer(&self) -> Option<PyStandardizer> {
        self.inner
            .standardizer
            .clone()
            .map(|inner| PyStandardizer { inner })
    }

    /// The standardized pyramid of raw features float32 (C, H, W) (the model's base, 32 x 32 by
    /// default): a list of (C, H_l, W_l).
    fn pyramid<'py>(
        &self,
        py: Python<'py>,
        features: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyList>> {
        guard(|| pyramid_list(py, &self.pyramid_of(features, "features")?))
    }

    /// The predicted standardized pyramid after action `u` (4 floats in [-1, 1]) from raw
    /// features float32 (C, H, W) at the model's pyramid base.
    fn predict<'py>(
        &self,
        py: Python<'py>,
        features: &Bound<'py, PyAny>,
        u: [f32; 4],
    ) -> PyResult<Bound<'py, PyList>> {
        guard(|| {
            if u.iter().any(|v| !v.is_finite()) {
                return Err(value_err(format!("u must be finite, got {u:?}")));
            }
            let y = self.pyramid_of(features, "features")?;
            pyramid_list(py, &self.inner.dynamics.predict(&y, &u).py()?)
        })
    }

    fn __repr__(&self) -> String {
        let d = &self.inner.dynamics;
        format!(
            "BilinearDynamics({}, {} channels, levels {:?}, {})",
            self.inner.feature_kind,
            d.channels,
            d.level_sizes(),
            d.variant.as_str()
        )
    }
}

/// Train a bilinear model on `dataset` (SPEC 3). The data set's features are used when present
/// (or computed with the `features` callable first); otherwise pixel features of its images.
/// `params`: TrainParams overrides (iterations, seed, batch_size, learning_rate, ...).
#[pyfunction]
#[pyo3(signature = (dataset, dynamics=None, n_f=None, features=None, progress=true, params=None))]
pub fn train_dynamics(
    py: Python<'_>,
    dataset: &PyDataset,
    dynamics: Option<&str>,
    n_f: Option<usize>,
    features: Option<&Bound<'_, PyAny>>,
    progress: bool,
    params: Option<&Bound<'_, PyDict>>,
) -> PyResult<PyModel> {
    // None: the run config's defaults (RunConfig::default()), never restated here.
    let run = RunConfig::default();
    let variant = match dynamics {
        Some(d) => Variant::parse(d).py()?,
        None => run.dynamics,
    };
    let n_f = n_f.unwrap_or(run.n_f);
    let mut p: TrainParams = merged(params, "train")?;
    p.quiet = !progress;
    let slot = PyErrSlot::default();
    let mut ex = match features {
        Some(f) => Some(extractor_for(Some(f), PIXELS, &slot)?),
        None => None,
    };
    let ds = &dataset.inner;
    let (inner, report) = run_long(py, &slot, || -> anyhow::Result<(ModelFile, TrainReport)> {
        let owned;
        let ds = match ex.as_mut() {
            Some(ex) if ds.features.as_ref().map(|f| f.kind.as_str()) != Some(ex.kind()) => {
                let mut d = ds.clone();
                let dtype = feature_dtype("auto", ex.kind())?;
                d.features = Some(dataset_features(
                    ds,
                    ex.as_mut(),
                    dtype,
                    self::progress(progress),
                )?);
                owned = d;
                &owned
            }
            _ => ds,
        };
        Ok(train_from_dataset(ds, &p, variant, n_f)?)
    })?;
    Ok(PyModel {
        inner,
        report: Some(report),
    })
}

// ----------------------------------------------------------------------------------------
// Theta and the servo.

/// The servo's weights theta = (w, lambda) >= 0: one w per (channel, level), flat index
/// k = l * C + c, and lambda for the 4 action components (SPEC 4).
#[pyclass(name = "Theta", module = "vservo._core")]
#[derive(Clone)]
pub struct PyTheta {
    pub inner: Theta,
}

#[pymethods]
impl PyTheta {
    /// theta from w (length n_cl) and lambda (length 4), all finite and >= 0.
    #[new]
    fn new(w: Vec<f64>, lambda_: Vec<f64>) -> PyResult<Self> {
        let mut v = w;
        if lambda_.len() != 4 {
            return Err(value_err(format!(
                "lambda_ must have 4 entries, got {}",
                lambda_.len()
            )));
        }
        v.extend(lambda_);
        Ok(Self {
            inner: Theta::from_slice(&v).py()?,
        })
    }

    /// w = 1, lambda = 1 (the unweighted servo; FQI's start).
    #[staticmethod]
    fn ones(n_cl: usize) -> Self {
        Self {
            inner: Theta::ones(n_cl),
        }
    }

    /// Read a theta JSON file (`theta-<method>.json` of a run directory).
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        guard(|| {
            let text = std::fs::read_to_string(&path)
                .map_err(|e| anyhow::Error::new(e).context(format!("reading {}", path.display())))
                .py()?;
            let inner: Theta = serde_json::from_str(&text)
                .map_err(|e| value_err(format!("{}: not a theta file: {e}", path.display())))?;
            let mut v = inner.w.clone();
            v.extend(inner.lambda);
            Theta::from_slice(&v).map_err(|e| value_err(format!("{}: {e}", path.display())))?;
            Ok(Self { inner })
        })
    }

    /// Write as JSON (the format of the run directory's `theta-<method>.json`).
    fn save(&self, path: PathBuf) -> PyResult<()> {
        let text =
            serde_json::to_string_pretty(&self.inner).map_err(|e| value_err(e.to_string()))?;
        std::fs::write(&path, text)
            .map_err(|e| anyhow::Error::new(e).context(format!("writing {}", path.display())))
            .py()
    }

    /// Feature weights, float64 (n_cl,).
    #[getter]
    fn w<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        Ok(to_numpy(py, self.inner.w.clone(), &[self.inner.w.len()])?.into_any())
    }

    /// Action weights lambda, float64 (4,).
    #[getter]
    fn lambda_<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        Ok(to_numpy(py, self.inner.lambda.to_vec(), &[4])?.into_any())
    }

    /// Number of (channel, level) weights.
    #[getter]
    fn n_cl(&self) -> usize {
        self.inner.w.len()
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }

    fn __eq__(&self, other: &Self) -> bool {
        self.inner == other.inner
    }

    fn __repr__(&self) -> String {
        format!(
            "Theta({} feature weights, lambda {:?})",
            self.inner.w.len(),
            self.inner.lambda
        )
    }
}

/// The servo (SPEC 4): a model, theta and a goal; `act` computes the action.
#[pyclass(name = "ServoPolicy", module = "vservo._core")]
pub struct PyServo {
    servo: ServoPolicy,
    model: ModelFile,
    /// The Mutex makes the class shareable across Python threads (extractors are Send only).
    extractor: std::sync::Mutex<Box<dyn FeatureExtractor>>,
    slot: PyErrSlot,
}

impl PyServo {
    /// The Python servo around `servo` (of model file `file`): the feature callable for
    /// images (`features`, default pixels) checked against the model, then the goal.
    fn with_servo(
        py: Python<'_>,
        servo: ServoPolicy,
        file: ModelFile,
        goal: &Bound<'_, PyAny>,
        features: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let slot = PyErrSlot::default();
        let extractor = extractor_for(features, &file.feature_kind, &slot);
        // A feature-space servo needs no extractor; only images do.
        let extractor: Box<dyn FeatureExtractor> = match extractor {
            Ok(e) => e,
            Err(_) if features.is_none() => Box::new(PixelFeatures),
            Err(e) => return Err(e),
        };
        if features.is_some() {
            // The callable must compute the model's features: kind, channels and map size (a
            // model of one resolution refuses features of another, naming both).
            let frames = (128, 128);
            let path = std::path::Path::new("the servo's model");
            vs_features::check_features(extractor.as_ref(), &file, path, frames, false).py()?;
        }
        let mut me = Self {
            servo,
            model: file,
            extractor: std::sync::Mutex::new(extractor),
            slot,
        };
        me.set_goal_any(py, goal)?;
        Ok(me)
    }

    fn image_pyramid(
        &mut self,
        py: Python<'_>,
        rgb: &Bound<'_, PyAny>,
        name: &str,
    ) -> PyResult<FeaturePyramid> {
        let a = checked::<u8>(rgb, name, "(H, W, 3) uint8", &[None, None, Some(3)])?;
        let (h, w) = (a.shape[0], a.shape[1]);
        let slot = self.slot.clone();
        let ex = self
            .extractor
            .get_mut()
            .map_err(|_| value_err("the servo's extractor failed earlier (poisoned)"))?;
        let img = a.as_slice();
        let maps = run_long(py, &slot, || ex.extract_vec(&[img], w, h))?;
        raw_pyramid(&self.model, &maps[0])
    }

    fn set_goal_any(&mut self, py: Python<'_>, goal: &Bound<'_, PyAny>) -> PyResult<()> {
        let is_image = goal
            .cast::<numpy::PyUntypedArray>()
            .map(|a| {
                numpy::PyUntypedArrayMethods::ndim(a) == 3
                    && numpy::PyUntypedArrayMethods::shape(a)[2] == 3
                    && numpy::PyArrayDescrMethods::is_equiv_to(
                        &numpy::PyUntypedArrayMethods::dtype(a),
                        &numpy::dtype::<u8>(py),
                    )
            })
            .unwrap_or(false);
        let y = if is_image {
            self.image_pyramid(py, goal, "goal")?
        } else {
            model_pyramid(&self.model, goal, "goal")?
        };
        self.servo.set_goal(&y).py()
    }
}

#[pymethods]
impl PyServo {
    /// `model`: a BilinearDynamics; `theta`: a Theta (or None for theta = 1); `goal`: the goal
    /// image x* (uint8 (H, W, 3)) or its raw features (float32 (C, h, w), the model's base);
    /// `features`: the feature callable for images (default: pixels, which pixel models need no callable
    /// for); `servo`: how the servo acts (see [`servo_spec`]).
    #[new]
    #[pyo3(signature = (model, theta, goal, features=None, servo=None))]
    fn new(
        py: Python<'_>,
        model: &PyModel,
        theta: Option<&PyTheta>,
        goal: &Bound<'_, PyAny>,
        features: Option<&Bound<'_, PyAny>>,
        servo: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let file = model.inner.clone();
        let theta = theta
            .map(|t| t.inner.clone())
            .unwrap_or_else(|| Theta::ones(file.dynamics.n_cl()));
        let servo = ServoPolicy::from_model_file(&file, theta, servo_spec(servo)?).py()?;
        Self::with_servo(py, servo, file, goal, features)
    }

    /// Replace the goal (an image or raw features, as in the constructor).
    fn set_goal(&mut self, py: Python<'_>, goal: &Bound<'_, PyAny>) -> PyResult<()> {
        self.set_goal_any(py, goal)
    }

    /// The normalized action (float32 (4,), in [-1, 1]) for raw features float32 (C, h, w) at
    /// the model's pyramid base.
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        features: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let y = model_pyramid(&self.model, features, "features")?;
        let u = guard(|| self.servo.act(&y).py())?;
        Ok(to_numpy(py, u.to_vec(), &[4])?.into_any())
    }

    /// The normalized action for an RGB image uint8 (H, W, 3): features (the model's
    /// extractor), standardization, pyramid, servo.
    fn act_image<'py>(
        &mut self,
        py: Python<'py>,
        rgb: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let kind = self
            .extractor
            .lock()
            .map(|e| e.kind().to_string())
            .unwrap_or_default();
        if kind != self.model.feature_kind {
            return Err(value_err(format!(
                "this servo's model uses {:?} features: pass features=<callable> to ServoPolicy to act on images",
                self.model.feature_kind
            )));
        }
        let y = self.image_pyramid(py, rgb, "rgb")?;
        let u = guard(|| self.servo.act(&y).py())?;
        Ok(to_numpy(py, u.to_vec(), &[4])?.into_any())
    }

    /// The current theta.
    #[getter]
    fn theta(&self) -> PyTheta {
        PyTheta {
            inner: self.servo.theta().clone(),
        }
    }

    /// How the servo acts: a dict {"mode", "window", "feedforward"} (0: none), the form
    /// `servo=` takes.
    #[getter]
    fn servo<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        from_json(py, &self.servo.spec())
    }
}

// ----------------------------------------------------------------------------------------
// FQI, CEM, evaluation, the pipeline.

/// The model and servo every learner and evaluation below flies (the shared setup lives in
/// [`OnModel`]), the extractor of `features`, and the error slot the extractor reports into.
fn on_model<'a>(
    model: &'a PyModel,
    features: Option<&Bound<'_, PyAny>>,
    task: Option<&Bound<'_, PyDict>>,
    parallel: Option<usize>,
    show: bool,
    servo: Option<&Bound<'_, PyAny>>,
) -> PyResult<(OnModel<'a>, Box<dyn FeatureExtractor>, PyErrSlot)> {
    let slot = PyErrSlot::default();
    let on = OnModel {
        model: &model.inner,
        task: merged(task, "task")?,
        parallel,
        servo: servo_spec(servo)?,
        progress: progress(show),
    };
    let ex = extractor_for(features, &model.inner.feature_kind, &slot)?;
    Ok((on, ex, slot))
}

/// A learner's result as a dict, `best_theta` as a Theta.
fn learned<'py>(
    py: Python<'py>,
    r: &impl serde::Serialize,
    best: &Theta,
) -> PyResult<Bound<'py, PyAny>> {
    let d = from_json(py, r)?;
    d.set_item(
        "best_theta",
        PyTheta {
            inner: best.clone(),
        },
    )?;
    Ok(d)
}

/// Fitted Q-iteration for the servo weights (method.md section 5) with the project's fixed
/// seeds, from theta = 1. `params`: FqiParams overrides. Returns a dict (best_theta as a
/// Theta, best_validation_cost, best_index, history).
#[pyfunction]
#[pyo3(signature = (model, features=None, task=None, parallel=None, progress=true, params=None, servo=None))]
#[allow(clippy::too_many_arguments)]
pub fn fqi<'py>(
    py: Python<'py>,
    model: &PyModel,
    features: Option<&Bound<'py, PyAny>>,
    task: Option<&Bound<'py, PyDict>>,
    parallel: Option<usize>,
    progress: bool,
    params: Option<&Bound<'py, PyDict>>,
    servo: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let p: FqiParams = merged(params, "fqi")?;
    let (on, ex, slot) = on_model(model, features, task, parallel, progress, servo)?;
    let r = run_long(py, &slot, || on.fqi(ex, p))?;
    learned(py, &r, &r.best_theta)
}

/// The cross-entropy method on theta (method.md section 5): `space` "unweighted" (one shared
/// w plus lambda) or "full". `params`: CemParams overrides. Returns a dict like `fqi`'s.
#[pyfunction]
#[pyo3(signature = (model, features=None, space="unweighted", task=None, parallel=None, progress=true, params=None, servo=None))]
#[allow(clippy::too_many_arguments)]
pub fn cem<'py>(
    py: Python<'py>,
    model: &PyModel,
    features: Option<&Bound<'py, PyAny>>,
    space: &str,
    task: Option<&Bound<'py, PyDict>>,
    parallel: Option<usize>,
    progress: bool,
    params: Option<&Bound<'py, PyDict>>,
    servo: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let p: CemParams = merged(params, "cem")?;
    let space = cem_space(space).py()?;
    let (on, ex, slot) = on_model(model, features, task, parallel, progress, servo)?;
    let r = run_long(py, &slot, || on.cem(ex, p, space))?;
    learned(py, &r, &r.best_theta)
}

/// The action weights lambda by a coordinate search in log space on a trajectory budget
/// (issue 35), from theta = 1. `params`: the `[lambda_search]` table's overrides (episodes,
/// budget, factor, score). Returns a dict (best_theta as a Theta, best_score, steps,
/// trajectories).
#[pyfunction]
#[pyo3(signature = (model, features=None, task=None, parallel=None, progress=true, params=None, servo=None))]
#[allow(clippy::too_many_arguments)]
pub fn lambda_search<'py>(
    py: Python<'py>,
    model: &PyModel,
    features: Option<&Bound<'py, PyAny>>,
    task: Option<&Bound<'py, PyDict>>,
    parallel: Option<usize>,
    progress: bool,
    params: Option<&Bound<'py, PyDict>>,
    servo: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let p: vs_fqi::search::LambdaSearchParams = merged(params, "lambda_search")?;
    let (on, ex, slot) = on_model(model, features, task, parallel, progress, servo)?;
    let r = run_long(py, &slot, || on.lambda_search(ex, p))?;
    learned(py, &r, &r.best_theta)
}

/// Imitation of a ground-truth teacher (issue 35): DAgger rounds in which IBVS on the
/// ground-truth box (or `teacher`) labels the states the servo visits, theta fitted by
/// inverse optimal control. `params`: the `[imitate]` table's overrides (rounds,
/// rollouts_per_round, reg, first, passes, aggregate, validation_episodes, teacher,
/// teacher_gain, residual_episodes). Returns a dict (teacher, result with best_theta as a
/// Theta, rounds and trajectories, held_out residuals).
#[pyfunction]
#[pyo3(signature = (model, features=None, task=None, parallel=None, progress=true, params=None, servo=None))]
#[allow(clippy::too_many_arguments)]
pub fn imitate<'py>(
    py: Python<'py>,
    model: &PyModel,
    features: Option<&Bound<'py, PyAny>>,
    task: Option<&Bound<'py, PyDict>>,
    parallel: Option<usize>,
    progress: bool,
    params: Option<&Bound<'py, PyDict>>,
    servo: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let p: vs_experiment::imitate::ImitateConfig = merged(params, "imitate")?;
    let (on, ex, slot) = on_model(model, features, task, parallel, progress, servo)?;
    let r = run_long(py, &slot, || on.imitate(ex, p))?;
    learned(py, &r, &r.result.best_theta)
}

/// Mean +- standard error of trajectory cost of the servo with `theta` (None: the zero-action
/// policy) on the `n` fixed test episodes of `car_set` (method.md section 6), or on `seeds`
/// if given. Returns a dict (mean, stderr, costs).
#[pyfunction]
#[pyo3(signature = (model, theta=None, features=None, car_set="train", n=None, seeds=None, task=None, parallel=None, progress=true, servo=None))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate<'py>(
    py: Python<'py>,
    model: &PyModel,
    theta: Option<&PyTheta>,
    features: Option<&Bound<'py, PyAny>>,
    car_set: &str,
    n: Option<usize>,
    seeds: Option<Vec<u64>>,
    task: Option<&Bound<'py, PyDict>>,
    parallel: Option<usize>,
    progress: bool,
    servo: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let car_set: vs_protocol::CarSet = car_set.parse().py()?;
    let episodes = on_model_episodes(car_set, n, seeds).py()?;
    let theta = theta.map(|t| t.inner.clone());
    let (on, ex, slot) = on_model(model, features, task, parallel, progress, servo)?;
    let r = run_long(py, &slot, || on.evaluate(ex, theta, &episodes))?;
    from_json(py, &r)
}

/// The whole `fqi` pipeline (data, features, model, methods, evaluation, report) for a config
/// (a dict of RunConfig overrides, the shape of a run directory's config.toml, or a TOML
/// file's path, over the base config as `fqi --config` reads it), writing the
/// run directory `out` and caching artifacts in `cache`. `features`: a feature callable
/// (default: the config's `features`, which must then be "pixels" or a spec the torch
/// sidecar serves). Returns results.json's content as a dict.
/// `threads` (>= 1) sizes the Rust thread pool of the work (None: all cores).
#[pyfunction]
#[pyo3(signature = (config=None, out=PathBuf::from("runs/python"), cache=PathBuf::from("runs/cache"), features=None, progress=true, threads=None))]
pub fn run_pipeline<'py>(
    py: Python<'py>,
    config: Option<&Bound<'py, PyAny>>,
    out: PathBuf,
    cache: PathBuf,
    features: Option<&Bound<'py, PyAny>>,
    progress: bool,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    let cfg: RunConfig = run_config(config)?;
    let slot = PyErrSlot::default();
    let ex = match features {
        Some(f) => Some(extractor_for(Some(f), PIXELS, &slot)?),
        None => None,
    };
    let pool = thread_pool(threads)?;
    let r = run_long(py, &slot, || -> anyhow::Result<_> {
        in_pool(&pool, || {
            let ex = match ex {
                Some(e) => e,
                None => vs_experiment::pipeline::open_extractor(&cfg)?,
            };
            run_with_extractor(&cfg, ex, &out, &cache, self::progress(progress))
        })
    })?;
    from_json(py, &r)
}

/// A rayon pool of `threads` workers, or None for the global pool (all cores).
pub(crate) fn thread_pool(threads: Option<usize>) -> PyResult<Option<rayon::ThreadPool>> {
    match threads {
        None => Ok(None),
        Some(0) => Err(value_err("threads must be >= 1")),
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .map(Some)
            .map_err(|e| value_err(format!("cannot build a pool of {n} threads: {e}"))),
    }
}

/// Run `f` in `pool` (or here), keeping this thread's cancellation token (Ctrl-C).
pub(crate) fn in_pool<T: Send>(
    pool: &Option<rayon::ThreadPool>,
    f: impl FnOnce() -> T + Send,
) -> T {
    match (pool, vs_dynamics::cancel::current()) {
        (Some(p), Some(token)) => p.install(|| vs_dynamics::cancel::scope(&token, f)),
        (Some(p), None) => p.install(f),
        (None, _) => f(),
    }
}

/// Build the cached artifacts of `config` up to `stage` ("data", "features" or "model") in
/// `cache`, reusing what exists; returns a dict of their paths and `built` (which of them
/// this call created). Sweeps build every shared artifact once this way before its cells.
#[pyfunction]
#[pyo3(signature = (config=None, cache=PathBuf::from("runs/cache"), stage="model", progress=true, threads=None))]
pub fn prepare_artifacts<'py>(
    py: Python<'py>,
    config: Option<&Bound<'py, PyAny>>,
    cache: PathBuf,
    stage: &str,
    progress: bool,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    let cfg: RunConfig = run_config(config)?;
    let stage = match stage {
        "data" => Artifact::Data,
        "features" => Artifact::Features,
        "model" => Artifact::Model,
        _ => {
            return Err(value_err(format!(
                "stage must be \"data\", \"features\" or \"model\", got {stage:?}"
            )))
        }
    };
    let pool = thread_pool(threads)?;
    let slot = PyErrSlot::default();
    let r = run_long(py, &slot, || {
        in_pool(&pool, || {
            prepare(&cfg, &cache, stage, self::progress(progress))
        })
    })?;
    from_json(py, &r)
}

/// The defaults of every parameter struct, as dicts (for docs and for building configs).
#[pyfunction]
pub fn default_params(py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
    let all = serde_json::json!({
        "task": TaskParams::default(),
        "data": DataParams::default(),
        "train": TrainParams::default(),
        "fqi": FqiParams::default(),
        "cem": CemParams::default(),
        "config": RunConfig::default(),
    });
    from_json(py, &all)
}

/// The servo a run directory recorded (its servo.json bundle: model file, theta, box mode),
/// with goal `goal` (image or raw features, as for ServoPolicy). `method`: which of the run's
/// servos (default: the one the bundle serves: the action-weight search, else FQI, when run); `features`: the feature
/// callable for images (needed for deep-feature models).
#[pyfunction]
#[pyo3(signature = (run_dir, goal, method=None, features=None))]
pub fn load_servo(
    py: Python<'_>,
    run_dir: std::path::PathBuf,
    goal: &Bound<'_, PyAny>,
    method: Option<&str>,
    features: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyServo> {
    let s = vs_dynamics::BundleServo::open(&run_dir, method).py()?;
    let servo = ServoPolicy::from_bundle(&s).py()?;
    PyServo::with_servo(py, servo, s.model, goal, features)
}

/// What a run directory's `servo.json` records of one servo: a dict {"model": the model
/// file's path (resolved against the run directory), "features", "fingerprint", "method":
/// the servo's method, "servo": its spec (the `servo=` dict form), "theta": its Theta}.
/// `method`: which servo (default: the one the bundle serves). The model is loaded and
/// checked against the bundle, as `load_servo` does.
#[pyfunction]
#[pyo3(signature = (run_dir, method=None))]
pub fn read_servo_bundle<'py>(
    py: Python<'py>,
    run_dir: PathBuf,
    method: Option<&str>,
) -> PyResult<Bound<'py, PyAny>> {
    let s = vs_dynamics::BundleServo::open(&run_dir, method).py()?;
    let b = &s.bundle;
    let d = from_json(
        py,
        &serde_json::json!({
            "model": b.model_path(&run_dir),
            "features": b.features,
            "fingerprint": b.fingerprint,
            "method": method.unwrap_or(&b.serve),
            "servo": s.servo,
        }),
    )?;
    d.set_item("theta", PyTheta { inner: s.theta })?;
    Ok(d)
}

/// FQI's per-iteration diagnostics of a finished run directory (what `fqi diagnose` prints):
/// `{"rows": [...], "table": markdown, "plot": path of RUN_DIR/fqi-diagnostics.png}`.
#[pyfunction]
pub fn diagnose(py: Python<'_>, run_dir: PathBuf) -> PyResult<Bound<'_, PyAny>> {
    let (rows, table, plot) = vs_experiment::diagnose::diagnose_run(&run_dir).py()?;
    from_json(
        py,
        &serde_json::json!({ "rows": rows, "table": table, "plot": plot }),
    )
}
