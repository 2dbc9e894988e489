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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Method;

    /// The flags' ranges (limits, used by the `fqi` binary's parsers) are the parameter
    /// structs' own rules: each bound is accepted, one past it is refused.
    #[test]
    fn the_flag_limits_are_the_parameters_own_rules() {
        type Set = fn(&mut RunConfig, usize);
        let cases: [(&str, RangeInclusive<usize>, Set); 5] = [
            ("fqi.sampling_iters", limits::SAMPLING_ITERS, |c, v| {
                c.fqi.sampling_iters = v
            }),
            ("fqi.fqi_iters", limits::FQI_ITERS, |c, v| {
                c.fqi.fqi_iters = v
            }),
            ("fqi.rollouts_per_iter", limits::ROLLOUTS, |c, v| {
                c.fqi.rollouts_per_iter = v
            }),
            ("cem.iterations", limits::CEM_ITERS, |c, v| {
                c.cem.iterations = v
            }),
            (
                "cem.population_factor",
                limits::POPULATION_FACTOR,
                |c, v| c.cem.population_factor = v,
            ),
        ];
        for (key, range, set) in cases {
            for (v, ok) in [
                (*range.start(), true),
                (*range.end(), true),
                (*range.start() - 1, false),
                (*range.end() + 1, false),
            ] {
                let mut c = RunConfig::default();
                set(&mut c, v);
                match c.validate() {
                    Ok(()) => assert!(ok, "{key} = {v} passed"),
                    Err(e) => {
                        assert!(!ok, "{key} = {v} refused: {e}");
                        assert_eq!(e.key, key, "{e}");
                    }
                }
            }
        }
    }

    #[test]
    fn the_default_configs_are_valid() {
        RunConfig::default().validate().unwrap();
        RunConfig::paper().validate().unwrap();
    }

    /// The main job flies the paper's FQI (S = 2 from theta = 1) on the servo under its window
    /// and feedforward; a config that starts FQI from LowAction held to its support and turns
    /// on `[aggregate]` (which needs the paper's theta = 1) is told which key to change, and
    /// runs once it sets the paper's start.
    #[test]
    fn the_main_job_runs_the_papers_fqi_on_its_servo_and_aggregation_names_what_to_change() {
        let main = RunConfig::default();
        assert_eq!(main.fqi.start.init, ThetaInit::Ones);
        assert!(!main.fqi.start.fixed_support);
        assert_eq!(main.fqi.sampling_iters, 2);
        assert_eq!(
            main.servo.window,
            vs_dynamics::Window::centered(0.0625).ok()
        );
        assert_eq!(
            main.servo.feedforward,
            vs_dynamics::Feedforward::from_rate(0.2).unwrap()
        );
        let sparse = "[fqi]\ninit = \"LowAction\"\nfixed_support = true\n";
        let sparse_main = RunConfig::from_toml_over(sparse, &main).unwrap();
        sparse_main.validate().unwrap();
        let agg = "[aggregate]\ntrajectories = 100\n";
        let e = RunConfig::from_toml_over(agg, &sparse_main)
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.key, "fqi.init", "{e}");
        assert!(e.to_string().contains("fqi.fixed_support = false"), "{e}");
        let only_init = format!("{agg}[fqi]\ninit = \"Ones\"\n");
        let e = RunConfig::from_toml_over(&only_init, &sparse_main)
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.key, "fqi.fixed_support", "{e}");
        let both = format!("{agg}[fqi]\ninit = \"Ones\"\nfixed_support = false\n");
        RunConfig::from_toml_over(&both, &sparse_main)
            .unwrap()
            .validate()
            .unwrap();
        RunConfig::from_toml_over(agg, &main)
            .unwrap()
            .validate()
            .unwrap();
        // `window = 0` and `feedforward = 0` turn the main job's off.
        let off =
            RunConfig::from_toml_over("[servo]\nwindow = 0\nfeedforward = 0.0\n", &main).unwrap();
        off.validate().unwrap();
        assert_eq!(off.servo, vs_dynamics::ServoSpec::paper());
    }

    /// Each entry breaks one value; validation must name exactly that key. (Before this
    /// module, `n_test = 0` failed after the model was loaded, and several of these -
    /// `fqi.sampling_iters = 101`, `cem.iterations = 801`, `task.car_speed = -1`,
    /// `data.policy.tightness = 0` - were never checked at all.)
    fn set_window(c: &mut RunConfig, sigma: f64) {
        c.servo.window = Some(vs_dynamics::Window {
            sigma,
            center: vs_dynamics::Window::CENTER,
            growth: 1.0,
        });
    }

    fn set_rate(c: &mut RunConfig, rate: f64) {
        c.servo.feedforward = Some(vs_dynamics::Feedforward { rate, gain: 1.0 });
    }

    #[test]
    fn every_bad_value_is_named_with_its_valid_range() {
        type Edit = fn(&mut RunConfig);
        let cases: Vec<(&str, Edit)> = vec![
            ("features", |c| c.features = "resnet:layer9".into()),
            ("torch_threads", |c| c.torch_threads = Some(0)),
            ("methods", |c| c.methods.clear()),
            ("methods", |c| {
                c.methods = vec![Method::Fqi, Method::Zero, Method::Fqi]
            }),
            ("servo.window", |c| set_window(c, 0.005)),
            ("servo.window", |c| set_window(c, -0.5)),
            ("servo.window", |c| set_window(c, f64::NAN)),
            ("servo.window", |c| set_window(c, 4.5)),
            ("servo.feedforward", |c| set_rate(c, -0.1)),
            ("servo.feedforward", |c| set_rate(c, 1.5)),
            ("servo.feedforward", |c| set_rate(c, f64::NAN)),
            ("n_test", |c| c.n_test = 0),
            ("n_test", |c| c.n_test = 101),
            ("parallel", |c| c.parallel = 0),
            ("strips", |c| c.strips = 101),
            ("strip_bags", |c| {
                c.strips = 0;
                c.strip_bags = true
            }),
            ("task.dt", |c| c.task.dt = 0.0),
            ("task.horizon", |c| c.task.horizon = 0),
            ("task.car_speed", |c| c.task.car_speed = -1.0),
            ("task.car_speed", |c| c.task.car_speed = f32::NAN),
            ("task.lane_offset", |c| c.task.lane_offset = [6.0, 2.0]),
            ("task.min_distance", |c| c.task.min_distance = f32::INFINITY),
            ("task.reset_margin_start", |c| {
                c.task.reset_margin_start = -5.0
            }),
            ("task.physics.quad_radius", |c| {
                c.task.physics.quad_radius = 0.0
            }),
            ("task.city.roads.nx/ny", |c| c.task.city.roads.nx = 1),
            // Finite but far too large: the city would exhaust memory.
            ("task.city.roads.nx/ny", |c| {
                c.task.city.roads.nx = 9_000_000_000_000_000_000
            }),
            ("task.city.outer_margin", |c| {
                c.task.city.outer_margin = 1e30
            }),
            ("task.city.lot_min", |c| {
                c.task.city.roads.nx = 32;
                c.task.city.roads.ny = 32;
                c.task.city.roads.block_max = 1000.0;
            }),
            ("task.intrinsics", |c| c.task.intrinsics.width = 0),
            ("task.intrinsics", |c| c.task.intrinsics.cx = f32::NAN),
            ("task.intrinsics", |c| c.task.intrinsics.far = f32::INFINITY),
            ("task.bounds", |c| c.task.bounds.linear[1] = -1.0),
            ("data.trajectories", |c| c.data.trajectories = 0),
            ("data.steps", |c| c.data.steps = 0),
            ("data.steps", |c| c.data.steps = c.task.horizon + 1),
            ("data.parallel", |c| c.data.parallel = 0),
            ("data.policy.height", |c| {
                c.data.policy.height = [18.0, 12.0]
            }),
            ("data.policy.height", |c| c.data.policy.height = [0.0, 12.0]),
            ("data.policy.azimuth", |c| {
                c.data.policy.azimuth = [f32::NAN, 1.0]
            }),
            ("data.policy.radius_per_height", |c| {
                c.data.policy.radius_per_height = 0.0
            }),
            ("data.policy.tightness", |c| c.data.policy.tightness = 0.0),
            ("data.policy.noise_std", |c| c.data.policy.noise_std = -0.1),
            ("train.iterations", |c| c.train.iterations = 0),
            ("train.batch_size", |c| c.train.batch_size = 0),
            ("train.learning_rate", |c| c.train.learning_rate = 0.0),
            ("train.lr_decay", |c| c.train.lr_decay = f64::NAN),
            ("train.lr_decay_every", |c| c.train.lr_decay_every = 0),
            ("train.beta1", |c| c.train.beta1 = 1.0),
            ("train.beta2", |c| c.train.beta2 = -0.1),
            ("train.epsilon", |c| c.train.epsilon = 0.0),
            ("train.weight_decay", |c| c.train.weight_decay = -1e-4),
            ("train.val_fraction", |c| c.train.val_fraction = 1.0),
            ("train.levels", |c| c.train.levels = 0),
            ("train.levels", |c| c.train.levels = 7),
            ("n_f", |c| c.n_f = 4),
            ("n_f", |c| c.n_f = 0),
            ("fqi.sampling_iters", |c| c.fqi.sampling_iters = 0),
            ("fqi.sampling_iters", |c| c.fqi.sampling_iters = 101),
            ("fqi.rollouts_per_iter", |c| c.fqi.rollouts_per_iter = 1001),
            ("fqi.fqi_iters", |c| c.fqi.fqi_iters = 0),
            ("fqi.noise_std", |c| c.fqi.noise_std = f64::INFINITY),
            ("fqi.gamma", |c| c.fqi.gamma = 1.0),
            ("fqi.nu", |c| c.fqi.nu = -1.0),
            ("fqi.qp.tol_feas", |c| c.fqi.qp.tol_feas = 0.0),
            ("fqi.qp.max_iter", |c| c.fqi.qp.max_iter = 0),
            ("fqi.qp.direct_solve_method", |c| {
                c.fqi.qp.direct_solve_method = "mkl".into()
            }),
            ("cem.iterations", |c| c.cem.iterations = 0),
            ("cem.iterations", |c| c.cem.iterations = 801),
            ("cem.population_factor", |c| c.cem.population_factor = 0),
            ("cem.elite_frac", |c| c.cem.elite_frac = 0.0),
            ("cem.elite_frac", |c| c.cem.elite_frac = 1.5),
            ("cem.rollouts_per_candidate", |c| {
                c.cem.rollouts_per_candidate = 0
            }),
            ("cem.noise_std", |c| c.cem.noise_std = -0.2),
        ];
        for (key, edit) in cases {
            let mut c = RunConfig::default();
            edit(&mut c);
            let e = c.validate().expect_err(key);
            assert_eq!(e.key, key, "{e}");
            let line = e.to_string();
            assert!(!line.contains('\n') && !e.valid.is_empty(), "{line}");
        }
        // The fully connected variant ignores n_f.
        let mut c = RunConfig {
            dynamics: Variant::FullyConnected,
            n_f: 0,
            ..RunConfig::default()
        };
        c.validate().unwrap();
        c.n_test = 0;
        assert_eq!(
            c.validate().unwrap_err().to_string(),
            "n_test = 0: valid 1..=100"
        );
    }
}
