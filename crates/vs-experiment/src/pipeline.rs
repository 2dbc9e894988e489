//! The main job (`fqi`): dynamics data -> dynamics model -> FQI (and baselines) ->
//! evaluation on train and novel cars -> a run directory with tables, curves and strips.
//!
//! Its first three stages obtain the expensive artifacts (the data set's images, its
//! features per extractor, the trained model) from [`crate::artifacts`], which caches each by
//! the hash of the configuration that produced it, so a second run with the same settings
//! reuses them, and a sweep over feature layers generates the images once. This module runs
//! the methods on them and writes the run directory.
//!
//! Features come from one [`FeatureExtractor`] (pixels, or a torch extractor served by the
//! sidecar of `vs-features`), opened before any other work so that a missing Python, torch
//! or weights file fails at once; everything downstream knows only the trait.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use vs_dynamics::bundle::{BundledServo, ServoBundle};
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::servo::{BoxMode, Theta};
use vs_dynamics::train::TrainReport;
use vs_dynamics::ServoSpec;

use crate::artifacts::{cache_paths, obtain_model};
pub use crate::artifacts::{open_extractor, print_train_report, stages_line, Stage};
pub use crate::config::{Method, RunConfig, DEFAULT_RUN_FEATURES};
use crate::episode_bag::write_episode;
use crate::report::{
    image_strip, plot_learning_curves, results_markdown, strip_indices, CurvePoint, ResultRow,
};
use crate::resume::{RunDir, RunState};
use crate::sim_source::SimSource;
pub use crate::validate::ConfigError;
use vs_fqi::cem::{Cem, CemSpace};
use vs_fqi::fqi::{Fqi, FqiParams};
use vs_fqi::rollout::{evaluate, PolicySpec, RolloutSource};
use vs_fqi::search::LambdaSearchParams;
use vs_fqi::{Checkpoints, FqiError};
use vs_protocol::{CarSet, Episode, EvalStats, Progress, Seeds};

/// What one method produced.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MethodResult {
    pub method: Method,
    pub theta: Option<Theta>,
    /// Training trajectories the method used (the paper's sample counts).
    pub training_trajectories: usize,
    /// Validation trajectories it ran to select its result (FQI: 10 per validated theta,
    /// S + 1 of them; CEM: 10 per iteration and the final one). Honest accounting counts both.
    #[serde(default)]
    pub selection_trajectories: usize,
    /// FQI's record per sampling iteration: theta, validation cost, the K iterations and the
    /// diagnostics (`fqi diagnose RUN_DIR` prints them); none for other methods.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fqi_history: Option<Vec<vs_fqi::fqi::IterationRecord>>,
    /// imitate's record: its DAgger rounds (fit, residual, validation) and the held-out
    /// residual on both car sets; none for other methods.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imitation: Option<crate::imitate::ImitationRecord>,
    pub train_cars: EvalStats,
    pub novel_cars: EvalStats,
    /// Validation cost per sampling iteration (FQI) or CEM iteration.
    pub curve: Vec<CurvePoint>,
    pub seconds: f64,
    /// How the servo of this method treats the action box (the mode it learned under).
    #[serde(default)]
    pub mode: BoxMode,
}

/// Everything `results.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunResults {
    pub config: RunConfig,
    pub train_report: Option<TrainReport>,
    pub renderer: String,
    pub results: Vec<MethodResult>,
    pub seconds: f64,
    /// Wall time per stage of the process that finished the run (a resumed run's stages
    /// before the interruption are in their methods' `seconds` only); empty in older files.
    #[serde(default)]
    pub stages: Vec<Stage>,
}

fn test_episodes(cfg: &RunConfig, set: CarSet) -> Vec<Episode> {
    Seeds::test(set).into_iter().take(cfg.n_test).collect()
}

/// The servo with `theta`, or the zero-action policy for a method without one.
fn policy_of(theta: Option<&Theta>, mode: BoxMode) -> PolicySpec {
    match theta {
        Some(th) => PolicySpec::Servo {
            theta: th.clone(),
            mode,
        },
        None => PolicySpec::Zero,
    }
}

/// Validation cost per iteration, with `per_iter` training trajectories spent per iteration.
fn learning_curve<'a>(
    history: impl Iterator<Item = (usize, &'a EvalStats)>,
    per_iter: usize,
) -> Vec<CurvePoint> {
    history
        .map(|(iteration, v)| CurvePoint {
            iteration,
            trajectories: iteration * per_iter,
            mean: v.mean,
            stderr: v.stderr,
        })
        .collect()
}

/// `path` as seen from directory `dir` (both made absolute; `..` where they part), so that a
/// run directory moved together with its cache still finds the model.
pub fn relative_to(path: &Path, dir: &Path) -> Result<PathBuf> {
    let abs = |p: &Path| {
        std::path::absolute(p).with_context(|| format!("the absolute path of {}", p.display()))
    };
    let (path, dir) = (abs(path)?, abs(dir)?);
    let (p, d): (Vec<_>, Vec<_>) = (path.components().collect(), dir.components().collect());
    let common = p.iter().zip(&d).take_while(|(a, b)| a == b).count();
    if common == 0 {
        // Nothing shared (another drive): the absolute path.
        return Ok(path);
    }
    let mut rel: PathBuf = d[common..].iter().map(|_| "..").collect();
    rel.extend(&p[common..]);
    Ok(rel)
}

/// The servo bundle of a run ([`ServoBundle`], `servo.json`): the model file (relative to
/// the run directory `run_dir`), the feature spec and fingerprint, and every evaluated
/// servo's theta file and spec; it serves the paper's method when it ran, else the
/// best-informed one that did. None when the run evaluated no servo (the zero action only).
fn servo_bundle(
    cfg: &RunConfig,
    results: &[MethodResult],
    model: &Path,
    run_dir: &Path,
    fingerprint: &str,
) -> Result<Option<ServoBundle>> {
    let servos: BTreeMap<String, BundledServo> = results
        .iter()
        .filter(|r| r.theta.is_some())
        .map(|r| {
            let file = PathBuf::from(format!("theta-{}.json", r.method.key()));
            let servo = BundledServo {
                theta: Some(file),
                servo: ServoSpec {
                    mode: r.mode,
                    ..cfg.servo
                },
            };
            (r.method.key().to_string(), servo)
        })
        .collect();
    let preference = [
        Method::LambdaSearch,
        Method::Fqi,
        Method::Cem,
        Method::CemUnweighted,
        Method::Unweighted,
    ];
    let Some(serve) = preference.iter().find(|m| servos.contains_key(m.key())) else {
        return Ok(None);
    };
    let model = relative_to(model, run_dir)?;
    let bundle = ServoBundle::new(model, &cfg.features, fingerprint, serve.key(), servos)?;
    Ok(Some(bundle))
}

/// A hook that writes an algorithm's state to checkpoint `name` of `run_dir`.
fn saver<'a, C: Serialize>(
    run_dir: &'a RunDir,
    name: &'a str,
) -> impl FnMut(&C) -> std::result::Result<(), FqiError> + 'a {
    move |c: &C| {
        run_dir
            .save_json(name, c)
            .map_err(|e| FqiError::Checkpoint(format!("{e:#}")))
    }
}

fn say_resuming(method: Method, done: usize, of: usize) {
    eprintln!(
        "{:>28}: resuming after iteration {done} of {of}",
        method.label()
    );
}

/// Run one method: learn theta if it learns (resuming from and checkpointing into `run_dir`),
/// then evaluate on both car sets, unless an earlier method of the run (`done`) has the very
/// same servo (theta and box mode, e.g. FQI keeping theta = 1 beside the unweighted servo):
/// the test episodes are noise-free and seeded, so its evaluation is this one's, reused.
/// FQI starts from `fqi_theta0` (`fqi.init`), the other learners from theta = 1.
fn run_method(
    method: Method,
    cfg: &RunConfig,
    fqi_theta0: &Theta,
    src: &mut SimSource,
    run_dir: &RunDir,
    done: &[MethodResult],
    progress: Progress,
) -> Result<MethodResult> {
    let t = Instant::now();
    let n_cl = src.n_cl();
    let mode = cfg.servo.mode;
    // A learning method yields its theta, the trajectories it used, and its learning curve.
    // CEM validates on the protocol's 10 episodes; FQI on its `validation_episodes`.
    let n_val = Seeds::N_VALIDATION;
    let mut fqi_history = None;
    let mut imitation = None;
    let (theta, trajectories, selection, curve) = match method {
        Method::Zero => (None, 0, 0, Vec::new()),
        Method::Unweighted => (Some(Theta::ones(n_cl)), 0, 0, Vec::new()),
        Method::Fqi => {
            let name = format!("learn-{}.json", method.key());
            let mut save = saver(run_dir, &name);
            let resume: Option<vs_fqi::fqi::FqiCheckpoint> = run_dir.load_json_or_restart(&name);
            if let Some(c) = &resume {
                say_resuming(method, c.history.len(), cfg.fqi.sampling_iters);
            }
            let ckpt = Checkpoints {
                resume,
                save: Some(&mut save),
            };
            let p = FqiParams {
                mode,
                ..cfg.fqi.clone()
            };
            let r = Fqi::run_protocol_checkpointed(src, &p, fqi_theta0, progress, ckpt)?;
            let per = cfg.fqi.rollouts_per_iter;
            let validated = || {
                r.history
                    .iter()
                    .filter_map(|h| Some((h.sampling_iter, h.validation.as_ref()?)))
            };
            // (Learning on the validation rollouts, `per` is validation_episodes: FqiParams
            // checks it, so iteration s's x is its s validations.)
            let curve = learning_curve(validated(), per);
            let selection = validated().count() * cfg.fqi.selection.validation_episodes;
            // Without the QP's wall-clock solve times, so that results.json stays bitwise
            // reproducible (threads, resume); the run's stages keep the time.
            let mut history = r.history;
            for step in history.iter_mut().flat_map(|h| h.fqi.iter_mut()) {
                step.qp.solve_time = 0.0;
            }
            fqi_history = Some(history);
            // Learning on the validation rollouts flies no trajectories of its own.
            let training = if cfg.fqi.selection.learn_on_validation {
                0
            } else {
                cfg.fqi.sampling_iters * per
            };
            (Some(r.best_theta), training, selection, curve)
        }
        Method::Cem | Method::CemUnweighted => {
            let mut p = cfg.cem.clone();
            p.mode = mode;
            p.space = if method == Method::Cem {
                CemSpace::Full
            } else {
                CemSpace::Unweighted
            };
            let name = format!("learn-{}.json", method.key());
            let mut save = saver(run_dir, &name);
            let resume: Option<vs_fqi::cem::CemCheckpoint> = run_dir.load_json_or_restart(&name);
            if let Some(c) = &resume {
                say_resuming(method, c.history.len(), p.iterations);
            }
            let ckpt = Checkpoints {
                resume,
                save: Some(&mut save),
            };
            let r = Cem::run_protocol_checkpointed(src, &p, &Theta::ones(n_cl), progress, ckpt)?;
            let per = p.population(n_cl) * p.rollouts_per_candidate;
            let curve = learning_curve(r.history.iter().map(|h| (h.iteration, &h.validation)), per);
            let selection = r.history.len() * n_val;
            (Some(r.best_theta), r.scoring_rollouts, selection, curve)
        }
        Method::LambdaSearch => {
            let p = LambdaSearchParams {
                mode,
                ..cfg.lambda_search.clone()
            };
            let r = vs_fqi::search::lambda_search(src, &p, &Theta::ones(n_cl), progress)?;
            // Every candidate is a validation of the search's episodes: the points of its
            // curve are the moves it kept, at the trajectories flown until each.
            let curve = r
                .steps
                .iter()
                .filter(|s| s.accepted)
                .enumerate()
                .map(|(i, s)| CurvePoint {
                    iteration: i,
                    trajectories: s.trajectories,
                    mean: s.validation.mean,
                    stderr: s.validation.stderr,
                })
                .collect();
            eprintln!(
                "{:>28}: lambda {:?} from {} trajectories",
                method.label(),
                r.best_theta.lambda,
                r.trajectories
            );
            (Some(r.best_theta), 0, r.trajectories, curve)
        }
        Method::Imitate => {
            let rec = crate::imitate::imitate(src, &cfg.imitate, mode, progress)?;
            let r = &rec.result;
            let per = cfg.imitate.params.rollouts_per_round;
            let validated = std::iter::once((0, &r.validation_theta0))
                .chain(r.rounds.iter().map(|x| (x.round + 1, &x.validation)));
            let curve = learning_curve(validated, per);
            let out = (
                Some(r.best_theta.clone()),
                r.training_trajectories,
                r.selection_trajectories,
                curve,
            );
            imitation = Some(rec);
            out
        }
    };
    let same = done
        .iter()
        .find(|r| r.theta == theta && (theta.is_none() || r.mode == mode));
    let (train_cars, novel_cars) = match same {
        Some(r) => {
            eprintln!(
                "{:>28}: the same servo as {}: its test evaluation applies",
                method.label(),
                r.method.label()
            );
            (r.train_cars.clone(), r.novel_cars.clone())
        }
        None => {
            let policy = policy_of(theta.as_ref(), mode);
            (
                evaluate(src, &policy, &test_episodes(cfg, CarSet::Train))?,
                evaluate(src, &policy, &test_episodes(cfg, CarSet::Novel))?,
            )
        }
    };
    eprintln!(
        "{:>28}: train cars {:.2} ± {:.2}, novel cars {:.2} ± {:.2} ({:.0} s)",
        method.label(),
        train_cars.mean,
        train_cars.stderr,
        novel_cars.mean,
        novel_cars.stderr,
        t.elapsed().as_secs_f64()
    );
    Ok(MethodResult {
        method,
        theta,
        training_trajectories: trajectories,
        selection_trajectories: selection,
        fqi_history,
        imitation,
        train_cars,
        novel_cars,
        curve,
        seconds: t.elapsed().as_secs_f64(),
        mode,
    })
}

/// Write a run file atomically (a reader, e.g. a sweep deciding what to reuse, never sees
/// half a results.json).
pub(crate) fn write(path: &Path, text: &str) -> Result<()> {
    vs_dynamics::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Run the whole pipeline for `cfg`, writing into `out`, caching artifacts in `cache`; the
/// extractor comes from `cfg.features` (opened before any other work). The whole config is
/// validated first: a bad value fails with a [`ConfigError`] before the extractor is opened
/// or `out` created.
pub fn run(cfg: &RunConfig, out: &Path, cache: &Path, progress: Progress) -> Result<RunResults> {
    cfg.validate()?;
    let extractor = open_extractor(cfg)?;
    run_with_extractor(cfg, extractor, out, cache, progress)
}

/// [`run`] with a given extractor (e.g. a Python callable from the bindings); `cfg.features`
/// is replaced by the extractor's kind in the recorded config.
///
/// The run directory is created only after the config validated. It holds checkpoints while
/// the run works ([`crate::resume`]); a run that fails before checkpointing anything removes
/// what it created, one that fails later keeps the directory for [`resume`].
pub fn run_with_extractor(
    cfg: &RunConfig,
    extractor: Box<dyn FeatureExtractor>,
    out: &Path,
    cache: &Path,
    progress: Progress,
) -> Result<RunResults> {
    cfg.validate()?;
    let state = RunState {
        requested: cfg.clone(),
        cache: cache.to_path_buf(),
        kind: extractor.kind().to_string(),
        fingerprint: extractor.fingerprint(),
    };
    let run_dir = RunDir::start(out, &state)?;
    execute(cfg, extractor, run_dir, cache, progress, false)
}

/// Continue the interrupted run in `out` from its checkpoints (`fqi --resume DIR`), with the
/// config and extractor it started with and its cache (or `cache`, when given). The results
/// are bitwise those the run would have produced uninterrupted (wall-clock seconds aside).
pub fn resume(out: &Path, cache: Option<&Path>, progress: Progress) -> Result<RunResults> {
    let (run_dir, state) = RunDir::reopen(out)?;
    let cfg = &state.requested;
    cfg.validate()?;
    let extractor = open_extractor(cfg)?;
    if extractor.kind() != state.kind || extractor.fingerprint() != state.fingerprint {
        bail!(
            "{} was run with the extractor {} (fingerprint {}); {:?} now opens {} ({}): cannot resume",
            out.display(),
            state.kind,
            state.fingerprint,
            cfg.features,
            extractor.kind(),
            extractor.fingerprint()
        );
    }
    let cache = cache.unwrap_or(&state.cache);
    eprintln!("resume: {} from its checkpoints", out.display());
    execute(cfg, extractor, run_dir, cache, progress, true)
}

/// The pipeline proper, in the locked run directory `run_dir`.
fn execute(
    cfg: &RunConfig,
    extractor: Box<dyn FeatureExtractor>,
    run_dir: RunDir,
    cache: &Path,
    progress: Progress,
    resuming: bool,
) -> Result<RunResults> {
    match execute_in(cfg, extractor, &run_dir, cache, progress, resuming) {
        Ok(res) => {
            run_dir.finish()?;
            Ok(res)
        }
        Err(e) => Err(run_dir.fail(e)),
    }
}

fn execute_in(
    cfg: &RunConfig,
    mut extractor: Box<dyn FeatureExtractor>,
    run_dir: &RunDir,
    cache: &Path,
    progress: Progress,
    resuming: bool,
) -> Result<RunResults> {
    let t0 = Instant::now();
    let mut cfg = cfg.clone();
    cfg.features = extractor.kind().to_string();
    let cfg = &cfg;
    let out = run_dir.root();
    if !resuming {
        write(
            &out.join("config.toml"),
            &toml::to_string_pretty(cfg).context("serializing the config")?,
        )?;
    }
    let fingerprint = extractor.fingerprint();
    let paths = cache_paths(cfg, &fingerprint, cache)?;
    let mut stages = Vec::new();
    let (model, train_report) = obtain_model(
        cfg,
        &paths,
        extractor.as_mut(),
        run_dir,
        progress,
        &mut stages,
    )?;
    let (model, model_path, mut extractor, train_report) = if cfg.aggregate.enabled() {
        let a = crate::aggregate::obtain_aggregated_model(
            cfg,
            &paths,
            model,
            extractor,
            run_dir,
            progress,
            &mut stages,
        )?;
        (a.model, a.path, a.extractor, a.report)
    } else {
        (model, paths.model.clone(), extractor, train_report)
    };
    let fit = if cfg.fqi.start.init.needs_fit() && cfg.methods.contains(&Method::Fqi) {
        let t = Instant::now();
        let fit = crate::artifacts::model_fit(cfg, &paths, &model, extractor.as_mut(), progress)?;
        stages.push(Stage::new("per-term model fit", t));
        // What the start was computed from, beside the run's results.
        write(
            &run_dir.root().join("model-fit.json"),
            &serde_json::to_string_pretty(&fit)?,
        )?;
        fit
    } else {
        Vec::new()
    };
    // Only FQI starts from it: a run without FQI needs no per-term fit (and has none).
    let theta0 = if cfg.methods.contains(&Method::Fqi) {
        cfg.fqi.theta0(model.dynamics.n_cl(), &fit)?
    } else {
        Theta::ones(model.dynamics.n_cl())
    };
    let t = Instant::now();
    let mut src = SimSource::new(cfg.task.clone(), cfg.parallel, &model, extractor)?;
    src.set_servo(cfg.servo)?;
    stages.push(Stage::new("simulator", t));
    src.set_progress(progress);
    let renderer = src.renderer_info().to_string();
    let mut results = Vec::new();
    for &m in &cfg.methods {
        let name = format!("method-{}.json", m.key());
        if let Some(r) = run_dir.load_json_or_restart::<MethodResult>(&name) {
            eprintln!("{:>28}: evaluated before the interruption", m.label());
            results.push(r);
            continue;
        }
        let r = run_method(m, cfg, &theta0, &mut src, run_dir, &results, progress)?;
        stages.push(Stage {
            name: m.label().into(),
            seconds: r.seconds,
        });
        run_dir.save_json(&name, &r)?;
        results.push(r);
    }
    // Tables in the paper's shape.
    let rows = result_rows(cfg, &results);
    write(&out.join("results.md"), &results_markdown(&rows))?;
    // Learned parameters, one file per learning method, and the bundle that names them with
    // the model they act on, so that the servo loads from this directory alone.
    for r in &results {
        if let Some(th) = &r.theta {
            let name = format!("theta-{}.json", r.method.key());
            write(&out.join(name), &serde_json::to_string_pretty(th)?)?;
        }
    }
    if let Some(bundle) = servo_bundle(cfg, &results, &model_path, out, &fingerprint)? {
        bundle.save(out)?;
    }
    // Learning curves.
    let curves: Vec<(String, Vec<CurvePoint>)> = results
        .iter()
        .filter(|r| !r.curve.is_empty())
        .map(|r| (r.method.label().to_string(), r.curve.clone()))
        .collect();
    if !curves.is_empty() {
        plot_learning_curves(&curves, &out.join("learning_curve.png"))?;
    }
    // Image strips of a few test trajectories: every 10th frame and the last.
    let t = Instant::now();
    if cfg.strips > 0 {
        let dir = out.join("strips");
        std::fs::create_dir_all(&dir)?;
        let size = cfg.task.intrinsics.width;
        for r in &results {
            let policy = policy_of(r.theta.as_ref(), r.mode);
            let key = r.method.key();
            for set in CarSet::ALL {
                let eps: Vec<Episode> = test_episodes(cfg, set)
                    .into_iter()
                    .take(cfg.strips)
                    .collect();
                for (k, (roll, c)) in src
                    .rollouts_captured(&policy, 0.0, 0, &eps)?
                    .into_iter()
                    .enumerate()
                {
                    let frames = &c.frames;
                    let idx = strip_indices(frames.len());
                    let pick: Vec<&[u8]> = idx.iter().map(|&i| frames[i].as_slice()).collect();
                    let img = image_strip(&pick, size)?;
                    let p = dir.join(format!("{key}-{set}-{k}-cost{:.2}.png", roll.total_cost));
                    img.save(&p)
                        .with_context(|| format!("writing {}", p.display()))?;
                    if cfg.strip_bags {
                        let b = dir.join(format!("{key}-{set}-{k}"));
                        if b.exists() {
                            std::fs::remove_dir_all(&b)
                                .with_context(|| format!("replacing {}", b.display()))?;
                        }
                        let t = &cfg.task;
                        write_episode(
                            &b,
                            t.intrinsics,
                            t.bounds,
                            t.dt,
                            frames,
                            &c.actions,
                            &c.poses,
                        )
                        .with_context(|| format!("writing the bag {}", b.display()))?;
                    }
                }
            }
        }
    }
    if cfg.strips > 0 {
        stages.push(Stage::new("strips", t));
    }
    let res = RunResults {
        config: cfg.clone(),
        train_report,
        renderer,
        results,
        seconds: t0.elapsed().as_secs_f64(),
        stages,
    };
    write(
        &out.join("results.json"),
        &serde_json::to_string_pretty(&res)?,
    )?;
    Ok(res)
}

/// The table rows of one run's methods (feature dynamics = features and variant).
pub(crate) fn result_rows(cfg: &RunConfig, results: &[MethodResult]) -> Vec<ResultRow> {
    let feat = format!(
        "{}, {}",
        cfg.features,
        cfg.dynamics.as_str().replace('_', " ")
    );
    results
        .iter()
        .map(|r| ResultRow {
            features: feat.clone(),
            method: r.method.label().to_string(),
            training_trajectories: r.training_trajectories,
            selection_trajectories: r.selection_trajectories,
            train_cars: r.train_cars.clone(),
            novel_cars: r.novel_cars.clone(),
        })
        .collect()
}
