//! The run configuration: what a run depends on ([`RunConfig`], written to each run
//! directory as `config.toml`), the methods it compares ([`Method`]) and the dynamics data
//! settings ([`DataParams`]), each with its documented default. Validation lives in
//! [`crate::validate`]; the stages that consume a config in [`crate::pipeline`].
//!
//! There is one base config: [`RunConfig::default`], the main job's. Every entry point
//! (`fqi`, `fqi sweep`, `vservo.run_pipeline`, the Ray sweep) applies a config's keys onto
//! it, so the same file gives the same run from each. The paper's settings are a shipped
//! config, `configs/paper.toml` ([`RunConfig::paper`]), that any of them takes.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use vs_dynamics::bilinear::Variant;
use vs_dynamics::dataset::FeatureDtype;
use vs_dynamics::train::TrainParams;
use vs_dynamics::{Feedforward, ServoSpec, Window};
use vs_fqi::cem::CemParams;
use vs_fqi::fqi::FqiParams;
use vs_fqi::search::LambdaSearchParams;
use vs_protocol::Seeds;
use vs_sim::cars::CarSet;
use vs_sim::policy::DataPolicyParams;
use vs_sim::task::TaskParams;

/// The methods the pipeline can compare (SPEC sections 5-6).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// u = 0: a reference row.
    Zero,
    /// The servo with theta = 1 (every feature weighted equally, lambda = 1).
    Unweighted,
    /// CEM on one shared feature weight and lambda.
    CemUnweighted,
    /// CEM on the full theta (pixels only: |theta| = 13).
    Cem,
    /// Fitted Q-iteration (the paper's method).
    Fqi,
    /// theta fitted to reproduce a ground-truth teacher, DAgger (issue 35; `[imitate]`).
    Imitate,
    /// The action weights lambda by a coordinate search in log space on a trajectory budget
    /// (issue 35; `[lambda_search]`).
    LambdaSearch,
}

impl Method {
    /// Every method, in the order of the results tables.
    pub const ALL: [Method; 7] = [
        Method::Zero,
        Method::Unweighted,
        Method::CemUnweighted,
        Method::Cem,
        Method::Fqi,
        Method::Imitate,
        Method::LambdaSearch,
    ];

    /// The method's name in configs, on the command line and in file names (kebab-case).
    pub fn key(self) -> &'static str {
        match self {
            Method::Zero => "zero",
            Method::Unweighted => "unweighted",
            Method::CemUnweighted => "cem-unweighted",
            Method::Cem => "cem",
            Method::Fqi => "fqi",
            Method::Imitate => "imitate",
            Method::LambdaSearch => "lambda-search",
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            Method::Zero => "zero action",
            Method::Unweighted => "unweighted servo",
            Method::CemUnweighted => "unweighted features + CEM",
            Method::Cem => "weighted features + CEM",
            Method::Fqi => "FQI (ours)",
            Method::Imitate => "imitation of a ground-truth teacher",
            Method::LambdaSearch => "action weights by search",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL
            .into_iter()
            .find(|m| m.key() == s)
            .ok_or_else(|| {
                let keys: Vec<&str> = Method::ALL.iter().map(|m| m.key()).collect();
                format!("unknown method {s:?} (valid: {})", keys.join(", "))
            })
    }
}

/// Everything a run depends on; written to the run directory as `config.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RunConfig {
    /// Features: "pixels", "efficientnet-lite0:<layer>[@<mode>]" or "vgg16:<layer>[@<mode>]"
    /// (modes: `vs_features::RESOLUTION_MODES`; the torch extractors run in vservo's Python
    /// sidecar).
    pub features: String,
    /// Weights file of a torch extractor (VGG16's ImageNet weights; EfficientNet-Lite0 uses
    /// the ones its PyPI package ships when unset).
    pub feature_weights: Option<PathBuf>,
    /// torch threads of the feature sidecar (unset: torch's default).
    pub torch_threads: Option<usize>,
    /// How the data set's features are stored, in memory and in the cache: "f32" or "f16"
    /// (unset: f32 for pixels, which are exact multiples of 1/16, f16 for deep features,
    /// which then take half the memory: 512 channels x 10,000 frames fit in 24 GB).
    pub feature_dtype: Option<FeatureDtype>,
    /// Bilinear dynamics variant.
    pub dynamics: Variant,
    /// Neighbourhood of the locally connected model (SPEC: 5).
    pub n_f: usize,
    /// Methods to run, in table order.
    pub methods: Vec<Method>,
    /// Test trajectories per car set (SPEC: 100).
    pub n_test: usize,
    /// Tasks stepped and rendered together.
    pub parallel: usize,
    /// Test trajectories shown as image strips, per method and car set.
    pub strips: usize,
    /// Also write each strip's episode as a ROS 2 bag (`strips/METHOD-SET-K/`: the frames,
    /// camera info, actions and poses, as `sim episode --bag` writes them).
    pub strip_bags: bool,
    /// Dynamics training writes a checkpoint into the run directory every this many Adam
    /// iterations (0: never), for `fqi --resume`. Not part of the model's identity: results
    /// are bitwise the same for any value.
    pub train_checkpoint_every: usize,
    /// How every method's servo acts (its learning, validation and test): box mode, spatial
    /// window and feedforward of the prediction residual ([`ServoSpec`], the `[servo]`
    /// table: `mode = "clip"`, `window = 0.0625`, `feedforward = 0.2`; 0 is none). Not part
    /// of the data's or the model's identity.
    pub servo: ServoSpec,
    pub task: TaskParams,
    pub data: DataParams,
    pub train: TrainParams,
    pub fqi: FqiParams,
    pub cem: CemParams,
    pub aggregate: AggregateParams,
    /// The `imitate` method: DAgger rounds, regularization, the ground-truth teacher.
    pub imitate: crate::imitate::ImitateConfig,
    /// The `lambda-search` method: episodes per candidate, trajectory budget, step factor.
    pub lambda_search: LambdaSearchParams,
}

impl Default for RunConfig {
    /// The main job (`bash scripts/run.sh`, `fqi` without arguments): [`DEFAULT_RUN_FEATURES`],
    /// the methods zero action, unweighted servo, FQI and the action-weight search (issue 35:
    /// the learned servo it serves; CEM's 2,250 rollouts through a deep extractor take many
    /// times longer than FQI's, so it is opt-in with `methods`),
    /// [`MAIN_JOB_DATA_TRAJECTORIES`] and every servo under [`main_job_servo`]; FQI is the
    /// paper's (S = 2 from theta = 1). Every entry point starts from it; the paper's settings
    /// are [`RunConfig::paper`].
    fn default() -> Self {
        Self {
            features: DEFAULT_RUN_FEATURES.into(),
            feature_weights: None,
            torch_threads: None,
            feature_dtype: None,
            dynamics: Variant::LocallyConnected,
            n_f: 5,
            methods: vec![
                Method::Zero,
                Method::Unweighted,
                Method::Fqi,
                Method::LambdaSearch,
            ],
            n_test: Seeds::N_TEST,
            parallel: 16,
            strips: 3,
            strip_bags: false,
            train_checkpoint_every: 500,
            servo: main_job_servo(),
            task: TaskParams::default(),
            data: DataParams {
                trajectories: MAIN_JOB_DATA_TRAJECTORIES,
                ..DataParams::default()
            },
            train: TrainParams::default(),
            fqi: FqiParams::default(),
            cem: CemParams::default(),
            aggregate: AggregateParams::default(),
            imitate: crate::imitate::ImitateConfig::default(),
            lambda_search: LambdaSearchParams::default(),
        }
    }
}

/// The features of the `fqi` binary's default run: validation's pick among the
/// configurations whose whole default run fits [`MAIN_JOB_BUDGET_MINUTES`] here. Issue 21
/// (2026-12-18, the paper's servo) picked block1; issue 38 (2026-12-24, on the main job's
/// servo and its 1,000 trajectories, docs/results.md "Which features") moved it to block2
/// under a window of 0.0625: 100 held-out validation episodes score 0.31 (model seeds 0, 1,
/// 2: 0.31, 0.36, 0.37) against block1's 0.56, 0.51, 0.63 at its own best window 0.125 (on
/// test the two tie over those seeds: 0.50 / 0.65 against 0.50 / 0.67), at about 3.4
/// times block1's cost a frame. Deeper layers stay options (`--features`).
pub const DEFAULT_RUN_FEATURES: &str = "efficientnet-lite0:block2";
/// The main job's budget (issue 21): its default features are validation's pick among the
/// configurations whose whole default run fits this many minutes on the project's 2-core
/// machine (`fqi sweep --budget-minutes`).
pub const MAIN_JOB_BUDGET_MINUTES: f64 = 20.0;

/// The main job's dynamics data trajectories (the paper: 100). Chosen on validation (issue 22):
/// with S = 10, 1,000 trajectories gave validation 1.32 against 1.88 with 100, for ~3 more
/// minutes of data, features and training; the run stays well inside the 20-minute budget.
pub const MAIN_JOB_DATA_TRAJECTORIES: usize = 1_000;
/// The main job's servo window (`servo.window`, [`main_job_servo`]; the paper and the library
/// default: none), chosen on validation with the main job's features. Issue 22 chose 0.125
/// for block1 (docs/results.md "The servo's spatial window": theta = 1 with the feedforward
/// scores 0.56 at 0.125 against 0.70 at 0.0625 and 0.82 at 0.1875 on 100 held-out
/// validation episodes). For block2, on the main job's model (issue 38, docs/results.md
/// "Which features"), the same episodes score 0.31 at 0.0625 against 0.36 at 0.046875,
/// 0.76 at 0.09375 and 0.89 at 0.125.
pub const MAIN_JOB_SERVO_WINDOW: f64 = 0.0625;
/// The main job's servo feedforward rate (`servo.feedforward`, [`main_job_servo`]; the paper and
/// the library default: none). Chosen on validation (issue 22, docs/results.md "The servo's
/// feedforward"): on 100 held-out validation episodes of the main job's model under
/// [`MAIN_JOB_SERVO_WINDOW`], theta = 1 scores 0.56 at rates 0.1 and 0.2 and 0.70 at 0.5,
/// against 1.14 without (0.60 at 0.2 against 0.66 at 0.1 on the 100-trajectory model). With
/// it FQI keeps its start in every run, and theta = 1 (0.56) beats the sparse `LowAction`
/// start (0.77), so the main job runs the paper's FQI (S = 2 from theta = 1): S = 10 from
/// theta = 1 kept theta = 1 too, at 4x the trajectories. (Those numbers are block1's, the main
/// job's features until issue 38; on block2's model under its window 0.0625 the same episodes
/// score 0.32 at rate 0.1, 0.31 at 0.2 and 0.41 at 0.3, so 0.2 stays.)
pub const MAIN_JOB_SERVO_FEEDFORWARD: f64 = 0.2;

/// The main job's servo: clip, [`MAIN_JOB_SERVO_WINDOW`] and [`MAIN_JOB_SERVO_FEEDFORWARD`].
pub fn main_job_servo() -> ServoSpec {
    ServoSpec {
        mode: vs_dynamics::BoxMode::Clip,
        window: Some(Window {
            sigma: MAIN_JOB_SERVO_WINDOW,
            center: Window::CENTER,
            growth: 1.0,
        }),
        feedforward: Some(Feedforward {
            rate: MAIN_JOB_SERVO_FEEDFORWARD,
            gain: 1.0,
        }),
    }
}

/// `configs/paper.toml`: the paper's settings as keys over the base config.
pub const PAPER_CONFIG: &str = include_str!("../../../configs/paper.toml");

/// Keys a config could hold before 2026-12-24, with the key that holds their value now.
const MOVED_KEYS: [(&str, &str); 4] = [
    ("servo_window", "servo.window"),
    ("servo_feedforward", "servo.feedforward"),
    ("fqi.mode", "servo.mode"),
    ("cem.mode", "servo.mode"),
];

impl RunConfig {
    /// The paper's settings ([`PAPER_CONFIG`], `configs/paper.toml`, over the base config):
    /// pixels, the paper's 100 data trajectories, the paper's servo (clip, no window, no
    /// feedforward), and the methods of its comparison (zero, unweighted, CEM on the
    /// unweighted servo, FQI).
    pub fn paper() -> Self {
        Self::from_toml(PAPER_CONFIG).expect("configs/paper.toml applies onto the base config")
    }

    /// The feature storage type: `feature_dtype`, or f32 for pixels and f16 otherwise.
    pub fn dtype(&self) -> FeatureDtype {
        self.feature_dtype
            .unwrap_or(if self.features == vs_dynamics::extractor::PIXELS {
                FeatureDtype::F32
            } else {
                FeatureDtype::F16
            })
    }
}

/// One round of data aggregation (issue 22, "dynamics where the servo flies"): after the
/// model of [`DataParams`] is trained, the unweighted servo (theta = 1, the FQI methods' box
/// mode) acts through it for `trajectories` episodes with exploration noise, on the training
/// cars from the protocol's aggregation seeds ([`Seeds::aggregate`]); the episodes that last
/// the data set's `steps` without a failure join the data set (their first `steps` steps),
/// and the model is trained again on the whole, with the same training settings. Every
/// method then acts on that model. Off (`trajectories = 0`) by default: the paper's data set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AggregateParams {
    /// Servo episodes to run (0: no aggregation).
    pub trajectories: usize,
    /// Standard deviation of the exploration noise on the servo's normalized action (FQI's
    /// default, 0.2).
    pub noise_std: f64,
    /// Seed of the exploration noise (default [`Seeds::aggregate_noise`]).
    pub noise_seed: u64,
}

impl Default for AggregateParams {
    fn default() -> Self {
        Self {
            trajectories: 0,
            noise_std: 0.2,
            noise_seed: Seeds::aggregate_noise(),
        }
    }
}

impl AggregateParams {
    /// Whether a round runs.
    pub fn enabled(&self) -> bool {
        self.trajectories > 0
    }
}

/// How to generate the dynamics data set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DataParams {
    /// Trajectories (paper: 100).
    pub trajectories: usize,
    /// Steps per trajectory (paper: 100).
    pub steps: usize,
    /// Which cars (paper: the 5 training cars).
    pub cars: CarSet,
    /// Seed of the first trajectory; trajectory i uses `seed + i` (retries move further on).
    /// Default [`Seeds::DATA_BASE`], below the validation seeds.
    pub seed: u64,
    /// The data policy's knobs.
    pub policy: DataPolicyParams,
    /// Tasks stepped and rendered together.
    pub parallel: usize,
}

impl Default for DataParams {
    fn default() -> Self {
        Self {
            trajectories: 100,
            steps: 100,
            cars: CarSet::Train,
            seed: Seeds::DATA_BASE,
            policy: DataPolicyParams::default(),
            parallel: 16,
        }
    }
}

/// Why a config (a file's TOML, or a Python dict) could not be applied onto its default.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum OverrideError {
    /// Keys the config does not have (typos, which serde's defaults would drop silently),
    /// as `a.b` paths, with the valid keys beside the first of them.
    #[error(
        "unknown parameter {}; valid{}: {}",
        keys.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", "),
        keys[0].rsplit_once('.').map(|(t, _)| format!(" in `{t}`")).unwrap_or_default(),
        valid.join(", ")
    )]
    UnknownKeys {
        keys: Vec<String>,
        valid: Vec<String>,
    },
    /// A key of an earlier config format, with the key that holds its value now.
    #[error("`{old}` is `{new}` now (the [servo] table: mode, window, feedforward)")]
    Moved {
        old: &'static str,
        new: &'static str,
    },
    /// The text is not TOML, or a value has the wrong type; `line` is 1-based with the line's
    /// text, when the parser knows it.
    #[error("{}{message}", line.as_ref().map(|(n, src)| format!("line {n} ({src}): ")).unwrap_or_default())]
    Parse {
        line: Option<(usize, String)>,
        message: String,
    },
}

/// Keys of `given` (recursively, `a.b` paths) that `known` lacks, each with the keys
/// `known` has at its level.
fn unknown_keys(
    given: &serde_json::Value,
    known: &serde_json::Value,
    prefix: &str,
) -> Vec<(String, Vec<String>)> {
    let mut out = Vec::new();
    if let (Some(g), Some(k)) = (given.as_object(), known.as_object()) {
        for (key, v) in g {
            let path = format!("{prefix}{key}");
            match k.get(key) {
                None => out.push((path, k.keys().cloned().collect())),
                Some(kv) if v.is_object() && kv.is_object() => {
                    out.extend(unknown_keys(v, kv, &format!("{path}.")))
                }
                Some(_) => {}
            }
        }
    }
    out
}

/// Overwrite `base`'s entries by `over`'s, recursively (nested tables merge).
pub fn merge(base: &mut serde_json::Value, over: serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// The overrides that set every seed of a run to `seed` (the data set, the model's training,
/// FQI's and CEM's exploration noise, CEM's sampling), as `fqi --seed` and a sweep's `seed`
/// axis set them; validation and test episodes keep their fixed seeds.
pub fn seed_overrides(seed: u64) -> serde_json::Value {
    serde_json::json!({
        "data": { "seed": seed },
        "train": { "seed": seed },
        "fqi": { "noise_seed": seed },
        "cem": { "seed": seed, "noise_seed": seed },
        "aggregate": { "noise_seed": seed },
    })
}

/// `base` with the entries of `overrides` (a JSON object, nested objects merge) applied
/// through serde: the one way a config file, a command line or a Python dict changes a
/// default. Unknown keys are an error naming them.
pub fn overlay<T: Serialize + serde::de::DeserializeOwned>(
    base: &T,
    overrides: serde_json::Value,
) -> Result<T, OverrideError> {
    let parse = |e: serde_json::Error| OverrideError::Parse {
        line: None,
        message: e.to_string(),
    };
    let mut value = serde_json::to_value(base).map_err(parse)?;
    let mut unknown = unknown_keys(&overrides, &value, "");
    unknown.sort();
    if let Some((old, new)) = unknown
        .iter()
        .find_map(|(k, _)| MOVED_KEYS.iter().find(|(old, _)| old == k))
    {
        return Err(OverrideError::Moved { old, new });
    }
    if let Some((_, valid)) = unknown.first() {
        let mut valid = valid.clone();
        valid.sort();
        return Err(OverrideError::UnknownKeys {
            keys: unknown.into_iter().map(|(k, _)| k).collect(),
            valid,
        });
    }
    merge(&mut value, overrides);
    serde_json::from_value(value).map_err(parse)
}

impl RunConfig {
    /// Config file `path` (TOML; a run directory's `config.toml` works) applied onto the base
    /// config: what `fqi --config FILE`, `vservo.run_pipeline(FILE)` and the other entry
    /// points read. The error names the file, and the line or the key.
    pub fn from_file(path: &std::path::Path) -> anyhow::Result<RunConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Self::from_toml(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// A config file's TOML applied onto the base config ([`RunConfig::default`]), as
    /// [`RunConfig::from_file`] reads it.
    pub fn from_toml(text: &str) -> Result<RunConfig, OverrideError> {
        Self::from_toml_over(text, &Self::default())
    }

    /// A config file's TOML applied onto `base` (every entry point's is
    /// [`RunConfig::default`], so a file with one key changes that key of the main job and
    /// nothing else). Syntax and type errors name the line; unknown keys are errors.
    pub fn from_toml_over(text: &str, base: &RunConfig) -> Result<RunConfig, OverrideError> {
        // Typed first, for errors that name the line and the expected type.
        let located = |e: toml::de::Error| OverrideError::Parse {
            line: e.span().map(|s| {
                let n = text[..s.start.min(text.len())].matches('\n').count();
                (n + 1, text.lines().nth(n).unwrap_or("").trim().to_string())
            }),
            message: e.message().replace('\n', " "),
        };
        toml::from_str::<RunConfig>(text).map_err(located)?;
        let given: serde_json::Value = toml::from_str(text).map_err(located)?;
        overlay(base, given)
    }
}
