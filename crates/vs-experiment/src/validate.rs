//! The whole run configuration checked before any work starts (issue 11, finding 6): the
//! first value out of range gives one [`ConfigError`] that names its key, the value and the
//! valid range. [`RunConfig::validate`] checks every section (task, data, train, FQI, CEM and
//! the run's own settings); after the explicit ranges below, each section's own validator runs
//! as a backstop, so a rule added there is enforced here too.
//!
//! The ranges in [`limits`] are shared with the `fqi` binary's flag parsers.

use std::fmt::Display;
use std::ops::RangeInclusive;

use vs_dynamics::bilinear::Variant;
use vs_dynamics::error::DynamicsError;
use vs_dynamics::train::TrainParams;
use vs_features::FeatureSpec;
use vs_sim::task::{TaskError, TaskParams};

use crate::config::RunConfig;
use crate::config::{AggregateParams, DataParams};
use vs_fqi::cem::CemParams;
use vs_fqi::fqi::{FqiParams, ThetaInit};
use vs_fqi::FqiError;
use vs_protocol::{InputError, Seeds};

/// A configuration value out of its valid range.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{key} = {value}: valid {valid}")]
pub struct ConfigError {
    /// Where the value lives in the config, e.g. `n_test` or `fqi.sampling_iters`.
    pub key: String,
    /// The value found.
    pub value: String,
    /// The valid range (or the rule the value breaks).
    pub valid: String,
}

fn err(key: impl Into<String>, value: impl Display, valid: impl Into<String>) -> ConfigError {
    ConfigError {
        key: key.into(),
        value: value.to_string(),
        valid: valid.into(),
    }
}

/// The ranges the `fqi` binary's flags share with [`RunConfig::validate`].
pub mod limits {
    use std::ops::RangeInclusive;

    use vs_protocol::Seeds;

    /// Test trajectories per car set (there are 100 test seeds).
    pub const N_TEST: RangeInclusive<usize> = 1..=Seeds::N_TEST;
    /// Image strips per method and car set (at most n_test are drawn).
    pub const N_TEST_OR_NONE: RangeInclusive<usize> = 0..=Seeds::N_TEST;
    /// Tasks stepped and rendered together.
    pub const PARALLEL: RangeInclusive<usize> = 1..=1024;
    /// Threads of the torch sidecar.
    pub const TORCH_THREADS: RangeInclusive<usize> = 1..=1024;
    /// FQI sampling iterations (their training seeds must stay below CEM's).
    pub const SAMPLING_ITERS: RangeInclusive<usize> = 1..=Seeds::MAX_FQI_ITERS;
    /// FQI iterations K per sampling iteration.
    pub const FQI_ITERS: RangeInclusive<usize> = 1..=vs_fqi::fqi::FqiParams::MAX_FQI_ITERS;
    /// Rollouts per FQI sampling iteration or per CEM candidate (1000 seeds per iteration).
    pub const ROLLOUTS: RangeInclusive<usize> = 1..=Seeds::PER_ITER as usize;
    /// CEM iterations (their seeds must stay below the test seeds).
    pub const CEM_ITERS: RangeInclusive<usize> = 1..=Seeds::MAX_CEM_ITERS;
    /// CEM population = factor x |searched parameters|.
    pub const POPULATION_FACTOR: RangeInclusive<usize> =
        1..=vs_fqi::cem::CemParams::MAX_POPULATION_FACTOR;
    /// Dynamics data trajectories.
    pub const DATA_TRAJECTORIES: RangeInclusive<usize> = 1..=100_000;
    /// Episode horizon T.
    pub const HORIZON: RangeInclusive<usize> = 1..=vs_sim::task::TaskParams::MAX_HORIZON;
    /// Adam iterations.
    pub const TRAIN_ITERS: RangeInclusive<usize> =
        1..=vs_dynamics::train::TrainParams::MAX_ITERATIONS;
    /// Mini-batch size.
    pub const BATCH_SIZE: RangeInclusive<usize> =
        1..=vs_dynamics::train::TrainParams::MAX_BATCH_SIZE;
    /// Pyramid levels of 32x32 maps (32, 16, 8, 4, 2, 1).
    pub const LEVELS: RangeInclusive<usize> = 1..=vs_dynamics::train::TrainParams::MAX_LEVELS;
    /// Neighbourhood of the locally connected model (odd).
    pub const N_F: RangeInclusive<usize> = 1..=31;
    /// Car speed, m/s.
    pub const CAR_SPEED: RangeInclusive<f32> = 0.0..=vs_sim::task::TaskParams::MAX_CAR_SPEED;
    /// Stress knobs (issue 36; `task.stress.*`, checked by `TaskParams::validate` through
    /// `StressParams::check`): action delay in steps, image noise std in uint8 levels,
    /// exposure gain (> 0).
    pub const ACTION_DELAY: RangeInclusive<usize> =
        0..=vs_sim::stress::StressParams::MAX_ACTION_DELAY;
    pub const IMAGE_NOISE: RangeInclusive<f32> =
        0.0..=vs_sim::stress::StressParams::MAX_IMAGE_NOISE;
    pub const EXPOSURE_MAX: f32 = vs_sim::stress::StressParams::MAX_EXPOSURE;
    /// Distractor cars (`task.stress.traffic`).
    pub const TRAFFIC: RangeInclusive<usize> = 0..=vs_sim::stress::StressParams::MAX_TRAFFIC;
}

fn in_range<T: PartialOrd + Display>(
    key: &str,
    v: T,
    r: &RangeInclusive<T>,
) -> Result<(), ConfigError> {
    if r.contains(&v) {
        Ok(())
    } else {
        Err(err(key, v, format!("{}..={}", r.start(), r.end())))
    }
}

/// `v` finite and > 0.
fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(err(key, v, "> 0 (finite)"))
    }
}

/// `v` finite and >= 0.
fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(err(key, v, ">= 0 (finite)"))
    }
}

/// A finite `[lo, hi]` pair with lo <= hi (and lo >= `min` when given).
fn ordered_pair(key: &str, p: [f32; 2], min: Option<f32>) -> Result<(), ConfigError> {
    let ok = p.iter().all(|v| v.is_finite()) && p[0] <= p[1] && min.is_none_or(|m| p[0] >= m);
    if ok {
        return Ok(());
    }
    let valid = match min {
        Some(m) => format!("finite [lo, hi] with {m} <= lo <= hi"),
        None => "finite [lo, hi] with lo <= hi".into(),
    };
    Err(err(key, format!("{p:?}"), valid))
}

/// A section validator's own error, under `section`.
fn backstop(section: &str, e: impl Display) -> ConfigError {
    err(section, "(see the rule)", e.to_string())
}

/// An [`InputError::InvalidParam`] of the FQI or CEM parameters, under `section`.
fn from_fqi(section: &str, e: FqiError) -> ConfigError {
    match e {
        FqiError::Input(InputError::InvalidParam {
            name,
            value,
            reason,
        }) => err(format!("{section}.{name}"), value, reason),
        e => backstop(section, e),
    }
}

/// Check the task parameters: [`TaskParams::validate`] (every knob the simulator relies on,
/// the one place of their rules) and the city's own, with the keys under `task.`.
pub fn validate_task(t: &TaskParams) -> Result<(), ConfigError> {
    t.validate().map_err(|e| match e {
        TaskError::InvalidParam { name, value, why } => err(format!("task.{name}"), value, why),
        e => backstop("task", e),
    })?;
    t.city.validate().map_err(|e| {
        err(
            format!("task.city.{}", e.name),
            e.value.clone(),
            e.reason.to_string(),
        )
    })
}

impl DataParams {
    /// Check every value against its range and `task` (trajectories fit its horizon).
    pub fn validate(&self, task: &TaskParams) -> Result<(), ConfigError> {
        validate_data(self, task)
    }
}

/// Check the dynamics data settings against the task (trajectories fit its horizon).
pub fn validate_data(d: &DataParams, task: &TaskParams) -> Result<(), ConfigError> {
    in_range(
        "data.trajectories",
        d.trajectories,
        &limits::DATA_TRAJECTORIES,
    )?;
    in_range("data.steps", d.steps, &(1..=task.horizon))?;
    in_range("data.parallel", d.parallel, &limits::PARALLEL)?;
    let p = &d.policy;
    ordered_pair("data.policy.height", p.height, Some(f32::MIN_POSITIVE))?;
    ordered_pair("data.policy.azimuth", p.azimuth, None)?;
    positive("data.policy.radius_per_height", p.radius_per_height as f64)?;
    if !(p.tightness > 0.0 && p.tightness <= 1.0) {
        return Err(err("data.policy.tightness", p.tightness, "(0, 1]"));
    }
    non_negative("data.policy.noise_std", p.noise_std as f64)
}

/// Check the training settings ([`TrainParams::check`], the one place of their rules, with
/// the keys under `train.`) and the model's shape parameter n_f.
pub fn validate_train(t: &TrainParams, variant: Variant, n_f: usize) -> Result<(), ConfigError> {
    t.check().map_err(|e| match e {
        DynamicsError::InvalidParam { name, value, valid } => {
            err(format!("train.{name}"), value, valid)
        }
        e => backstop("train", e),
    })?;
    if variant == Variant::LocallyConnected && !(limits::N_F.contains(&n_f) && n_f % 2 == 1) {
        return Err(err("n_f", n_f, "an odd number in 1..=31"));
    }
    Ok(())
}

/// Check the FQI settings: [`FqiParams::validate`], the one place of their rules, with the
/// keys under `fqi.`.
pub fn validate_fqi(f: &FqiParams) -> Result<(), ConfigError> {
    f.validate().map_err(|e| from_fqi("fqi", e))
}

/// Check the CEM settings: [`CemParams::validate`], with the keys under `cem.`.
pub fn validate_cem(c: &CemParams) -> Result<(), ConfigError> {
    c.validate().map_err(|e| from_fqi("cem", e))
}

/// Check the aggregation round's settings (its episodes come from the protocol's aggregation
/// seeds, so their number is bounded like the data set's).
pub fn validate_aggregate(a: &AggregateParams) -> Result<(), ConfigError> {
    in_range(
        "aggregate.trajectories",
        a.trajectories,
        &(0..=*limits::DATA_TRAJECTORIES.end()),
    )?;
    if !(a.noise_std.is_finite() && (0.0..=1.0).contains(&a.noise_std)) {
        return Err(err("aggregate.noise_std", a.noise_std, "[0, 1]"));
    }
    Ok(())
}

impl RunConfig {
    /// Check every value of the run before any work starts; the first one out of range is the
    /// error. The feature spec is parsed (an `onnx:FILE` export's sidecar is read), but no
    /// extractor is opened.
    pub fn validate(&self) -> Result<(), ConfigError> {
        FeatureSpec::parse(&self.features, self.feature_weights.clone()).map_err(|e| {
            err(
                "features",
                format!("{:?}", self.features),
                format!(
                    "pixels, efficientnet-lite0:<layer>[@<mode>], vgg16:<layer>[@<mode>] or onnx:FILE ({e})"
                ),
            )
        })?;
        if let Some(t) = self.torch_threads {
            in_range("torch_threads", t, &limits::TORCH_THREADS)?;
        }
        let names = |ms: &[crate::config::Method]| {
            let v: Vec<_> = ms
                .iter()
                .filter_map(|m| serde_json::to_value(m).ok())
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect();
            format!("[{}]", v.join(","))
        };
        const METHODS: &str = "zero, unweighted, cem-unweighted, cem, fqi, imitate, lambda-search";
        if self.methods.is_empty() {
            return Err(err(
                "methods",
                "[]",
                format!("a non-empty list of {METHODS}"),
            ));
        }
        if let Some(i) =
            (1..self.methods.len()).find(|&i| self.methods[..i].contains(&self.methods[i]))
        {
            return Err(err(
                "methods",
                names(&self.methods),
                format!("each of {METHODS} at most once (method #{} repeats)", i + 1),
            ));
        }
        in_range("n_test", self.n_test, &limits::N_TEST)?;
        in_range("parallel", self.parallel, &limits::PARALLEL)?;
        in_range("strips", self.strips, &limits::N_TEST_OR_NONE)?;
        if self.strip_bags && self.strips == 0 {
            return Err(err(
                "strip_bags",
                "true".to_string(),
                "true only with strips > 0 (the bags are the strips' episodes)",
            ));
        }
        validate_task(&self.task)?;
        validate_data(&self.data, &self.task)?;
        validate_train(&self.train, self.dynamics, self.n_f)?;
        validate_fqi(&self.fqi)?;
        validate_cem(&self.cem)?;
        self.imitate
            .validate()
            .map_err(|e| from_fqi("imitate", e))?;
        self.lambda_search
            .validate()
            .map_err(|e| from_fqi("lambda_search", e))?;
        validate_aggregate(&self.aggregate)?;
        if self.fqi.start.init.needs_fit() && self.aggregate.enabled() {
            // The start is scored on the data set's held-out trajectories, which an aggregated
            // model (trained on its own split of more data) may have trained on.
            return Err(err(
                "fqi.init",
                format!("{:?}", self.fqi.start.init),
                "Ones when [aggregate] runs, with fqi.fixed_support = false (a model-derived start is scored on the first data set's hold-out)",
            ));
        }
        if let Some(w) = &self.servo.window {
            if let Err(e) = w.validate() {
                return Err(err(
                    "servo.window",
                    w.sigma,
                    format!("0.01..=4 (the window's std in fractions of the image width), or 0 for none ({e})"),
                ));
            }
        }
        if let Some(f) = &self.servo.feedforward {
            if let Err(e) = f.validate() {
                return Err(err(
                    "servo.feedforward",
                    f.rate,
                    format!("0.001..=1 (the rate of the residuals' exponential mean), or 0 for none ({e})"),
                ));
            }
        }
        if self.fqi.start.fixed_support && self.fqi.start.init == ThetaInit::Ones {
            // theta = 1 weights every term: the key would silently do nothing.
            return Err(err(
                "fqi.fixed_support",
                true,
                "false unless fqi.init gives a sparse start (\"LowAction\", the main job's): theta = 1 weights every term",
            ));
        }
        debug_assert!(Seeds::N_TEST == *limits::N_TEST.end());
        Ok(())
    }
}
