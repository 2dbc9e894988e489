//! `fqi`: the main job. With no subcommand it runs the whole pipeline (dynamics data ->
//! dynamics model -> FQI and baselines -> evaluation -> run directory). `fqi data` and
//! `fqi train` run the first two stages alone; `fqi --resume DIR` continues an interrupted
//! run from its checkpoints.
//!
//! Every flag and config value is checked before any work starts: a bad one gives one line
//! on stderr that names it and its valid range, and exit status 2 (clap's usage errors too).
//! Failures during the work exit with status 1.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use serde_json::{json, Value};
use tracing_subscriber::filter::{LevelFilter, Targets};
use tracing_subscriber::prelude::*;
use vs_cli::{float_in, int_in, parse_args, parse_seed};
use vs_dynamics::bilinear::Variant;
use vs_dynamics::dataset::DynamicsDataset;
use vs_experiment::config::{overlay, seed_overrides};
use vs_experiment::datagen::{dataset_features, generate};
use vs_experiment::pipeline::{
    open_extractor, print_train_report, resume, run, ConfigError, Method, RunConfig, RunResults,
};
use vs_experiment::resume::{CHECKPOINTS, RUN_STATE};
use vs_experiment::sweep::{run_grid, Grid};
use vs_experiment::validate::{limits, validate_data, validate_task, validate_train};
use vs_protocol::Progress;
use vs_sim::cars::CarSet;

/// The default artifact cache.
const CACHE: &str = "runs/cache";

#[derive(Parser, Debug)]
#[command(
    name = "fqi",
    version,
    about = "Learn a visual servo with fitted Q-iteration and evaluate it against baselines"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    global: GlobalArgs,
    /// Continue the interrupted run in this directory from its checkpoints, with the config
    /// it started with (combines with --cache and --quiet only).
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    #[command(flatten)]
    run: RunArgs,
}

/// Options every command takes.
#[derive(Args, Debug)]
struct GlobalArgs {
    /// A TOML config (a run directory's config.toml works) applied onto the default run
    /// (efficientnet-lite0:block2, methods zero,unweighted,fqi,lambda-search): the keys it leaves out keep
    /// the default run's values; flags override both.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// No progress bars.
    #[arg(long, global = true)]
    quiet: bool,
}

// Parsed once per process: the variants' size difference costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
enum Command {
    /// Generate the dynamics data set with the simulator's data policy.
    Data(DataArgs),
    /// Train a bilinear dynamics model from a data set.
    Train(TrainArgs),
    /// Run a grid of pipeline runs one after another and write the merged table: `fqi sweep
    /// sweeps/resolution.toml` (cells onto the base config, the main job's, as `python -m
    /// vservo.sweep` runs them on Ray: either resumes a sweep the other began), or over
    /// feature extractors alone `fqi sweep --layers efficientnet-lite0:block1,...`.
    /// Run options given apply to every cell before its grid point.
    Sweep(SweepArgs),
    /// Print why FQI learned what it did, per sampling iteration, from a finished run
    /// directory (Bellman error split, the action-dependent share of Q, its Monte-Carlo
    /// correlation with the returns, alpha, b, validation cost), and plot validation cost
    /// per iteration with the chosen theta marked (RUN_DIR/fqi-diagnostics.png).
    Diagnose(DiagnoseArgs),
    /// Fly a finished run's served servo, the paper's servo on its model, ground-truth-box
    /// IBVS and the zero action on each stress condition (car speed, action delay, image
    /// noise, exposure, camera height) and write RUN_DIR/stress.md and stress.json. Cells of
    /// an existing stress.json flown on the same --n-test (and IBVS gain) are kept; only the
    /// missing ones fly (`--conditions traffic` later adds a row).
    Stress(StressArgs),
}

#[derive(Args, Debug)]
struct StressArgs {
    /// A run directory written by `fqi` (holding config.toml and servo.json).
    run_dir: PathBuf,
    /// Test episodes per car set and condition.
    #[arg(long, default_value_t = 100, value_parser = int_in(1..=100))]
    n_test: usize,
    /// Only these conditions (comma-separated names; default: all).
    #[arg(long, value_delimiter = ',')]
    conditions: Vec<String>,
    /// IBVS's gain (the one `baselines classical` selected on validation).
    #[arg(long, default_value_t = vs_cli::stress::IBVS_GAIN)]
    ibvs_gain: f64,
}

#[derive(Args, Debug)]
struct DiagnoseArgs {
    /// A run directory written by `fqi` (holding results.json).
    run_dir: PathBuf,
}

#[derive(Args, Debug)]
struct SweepArgs {
    /// A grid file (sweeps/*.toml: [sweep], [base], [grid], [budgets.NAME]).
    #[arg(required_unless_present = "layers", conflicts_with = "layers")]
    grid: Option<PathBuf>,
    /// Instead of a grid file: feature extractors, comma-separated (e.g.
    /// pixels,efficientnet-lite0:block2), a grid of that one axis.
    #[arg(long, value_delimiter = ',')]
    layers: Vec<String>,
    /// A [budgets.NAME] table of the grid file, merged over its [base].
    #[arg(long, requires = "grid")]
    budget: Option<String>,
    /// The main job's budget in minutes: validation also picks among the runs whose whole run
    /// (as a fresh run, the shared data set counted once in each) fits it.
    #[arg(long, default_value_t = vs_experiment::config::MAIN_JOB_BUDGET_MINUTES as f32,
          value_parser = float_in(0.1..=10_000.0))]
    budget_minutes: f32,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Run directory (default: runs/<timestamp>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Cache of data sets and models, shared between runs [default: runs/cache].
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Methods to run, comma-separated [default: zero,unweighted,fqi,lambda-search].
    #[arg(long, value_delimiter = ',', value_parser = vs_cli::method_parser())]
    methods: Option<Vec<Method>>,
    /// Bilinear dynamics variant.
    #[arg(long, value_parser = parse_variant)]
    dynamics: Option<Variant>,
    /// FQI sampling iterations S (1..=100).
    #[arg(long, value_parser = int_in(limits::SAMPLING_ITERS))]
    sampling_iters: Option<usize>,
    /// FQI iterations K per sampling iteration.
    #[arg(long, value_parser = int_in(limits::FQI_ITERS))]
    fqi_iters: Option<usize>,
    /// CEM iterations (1..=800).
    #[arg(long, value_parser = int_in(limits::CEM_ITERS))]
    cem_iters: Option<usize>,
    /// Test trajectories per car set (1..=100).
    #[arg(long, value_parser = int_in(limits::N_TEST))]
    n_test: Option<usize>,
    /// Dynamics data: trajectories.
    #[arg(long, value_parser = int_in(limits::DATA_TRAJECTORIES))]
    data_trajectories: Option<usize>,
    /// Dynamics model: Adam iterations.
    #[arg(long, value_parser = int_in(limits::TRAIN_ITERS))]
    train_iters: Option<usize>,
    /// Tasks stepped and rendered together.
    #[arg(long, value_parser = int_in(limits::PARALLEL))]
    parallel: Option<usize>,
    /// Car speed, m/s (paper 1.0; the authors' code 2.5; 0..=30).
    #[arg(long, value_parser = float_in(limits::CAR_SPEED), allow_negative_numbers = true)]
    car_speed: Option<f32>,
    /// Features: pixels, efficientnet-lite0:<block1..block7>[@MODE] or
    /// vgg16:<conv1_2|conv2_2|conv3_3|conv4_3|conv5_3>[@MODE], MODE the resolution: dilate
    /// (default, 32x32), os8 (16x16), native (the plain network's own size, block7 4x4),
    /// os8-32 / native-32 (resized to 32x32), upsample (EfficientNet-Lite0); torch extractors
    /// run in vservo's Python sidecar (`bash scripts/setup-python.sh`, or set VSERVO_PYTHON); or
    /// onnx:FILE.onnx (an export of `python -m vservo.export`, run natively, no Python)
    /// [default: efficientnet-lite0:block2, validation's pick within the 20-minute budget].
    #[arg(long)]
    features: Option<String>,
    /// Weights file of a torch extractor (VGG16: torchvision's vgg16-397923af.pth).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// torch threads of the feature sidecar.
    #[arg(long, value_parser = int_in(limits::TORCH_THREADS))]
    torch_threads: Option<usize>,
    /// Seed of the data set, the model's training and the exploration noise of FQI and CEM
    /// (validation and test episodes keep their fixed seeds, so runs stay comparable).
    #[arg(long, value_parser = parse_seed, allow_negative_numbers = true)]
    seed: Option<u64>,
}

#[derive(Args, Debug)]
struct DataArgs {
    /// Output file (safetensors).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 100, value_parser = int_in(limits::DATA_TRAJECTORIES))]
    trajectories: usize,
    /// Steps per trajectory (at most the task horizon).
    #[arg(long, default_value_t = 100, value_parser = int_in(limits::HORIZON))]
    steps: usize,
    #[arg(long, value_parser = vs_cli::car_set_parser(), default_value = "train")]
    cars: CarSet,
    #[arg(long, default_value_t = 0, value_parser = parse_seed, allow_negative_numbers = true)]
    seed: u64,
    /// Also store these features of every frame (pixels, efficientnet-lite0:<layer>, ...).
    #[arg(long)]
    features: Option<String>,
    /// Weights file of a torch extractor.
    #[arg(long)]
    weights: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct TrainArgs {
    /// Data set written by `fqi data`.
    #[arg(long)]
    data: PathBuf,
    /// Output model file (safetensors).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 10_000, value_parser = int_in(limits::TRAIN_ITERS))]
    iterations: usize,
    #[arg(long, value_parser = parse_variant, default_value = "locally_connected")]
    dynamics: Variant,
    /// Neighbourhood of the locally connected model (odd, 1..=31).
    #[arg(long, default_value_t = 5, value_parser = int_in(limits::N_F))]
    n_f: usize,
    #[arg(long, default_value_t = 0, value_parser = parse_seed, allow_negative_numbers = true)]
    seed: u64,
}

fn parse_variant(s: &str) -> Result<Variant, String> {
    Variant::parse(&s.replace('-', "_")).map_err(|e| e.to_string())
}

/// A command-line mistake found before any work: one line, exit status 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct Usage(String);

/// Config keys under which the run flags land, for error lines that name the flag.
const RUN_FLAGS: &[(&str, &str)] = &[
    ("methods", "--methods"),
    ("fqi.sampling_iters", "--sampling-iters"),
    ("fqi.fqi_iters", "--fqi-iters"),
    ("cem.iterations", "--cem-iters"),
    ("n_test", "--n-test"),
    ("data.trajectories", "--data-trajectories"),
    ("train.iterations", "--train-iters"),
    ("parallel", "--parallel"),
    ("data.parallel", "--parallel"),
    ("task.car_speed", "--car-speed"),
    ("features", "--features"),
    ("torch_threads", "--torch-threads"),
];
const DATA_FLAGS: &[(&str, &str)] = &[
    ("data.trajectories", "--trajectories"),
    ("data.steps", "--steps"),
    ("features", "--features"),
];
const TRAIN_FLAGS: &[(&str, &str)] = &[("train.iterations", "--iterations"), ("n_f", "--n-f")];
const STRESS_FLAGS: &[(&str, &str)] = &[
    ("conditions", "--conditions"),
    ("n_test", "--n-test"),
    ("ibvs_gain", "--ibvs-gain"),
];

/// The error line of a config value out of range, naming its flag where it has one.
fn config_line(e: &ConfigError, flags: &[(&str, &str)]) -> String {
    match flags.iter().find(|(k, _)| *k == e.key) {
        Some((_, flag)) => format!(
            "error: invalid {flag} ({} = {}): valid {}",
            e.key, e.value, e.valid
        ),
        None => format!(
            "error: invalid config value {} = {}: valid {}",
            e.key, e.value, e.valid
        ),
    }
}

/// The run's config: [`RunConfig::default`] (the base config, the main job's), with a config
/// file's keys applied onto it.
fn load_config(path: &Option<PathBuf>) -> Result<RunConfig> {
    let Some(p) = path else {
        return Ok(RunConfig::default());
    };
    let cfg = RunConfig::from_file(p).map_err(|e| Usage(format!("error: --config {e}")));
    vs_cli::print_spelling_notes();
    Ok(cfg?)
}

/// The run flags given (other than --out and --cache), each with the config overrides it
/// stands for (config.toml's key paths): the one place a run flag meets the config.
fn run_overrides(r: &RunArgs) -> Vec<(&'static str, Value)> {
    let mut given = Vec::new();
    let mut add = |flag: &'static str, over: Option<Value>| {
        if let Some(o) = over {
            given.push((flag, o));
        }
    };
    add(
        "--methods",
        r.methods.as_ref().map(|m| json!({ "methods": m })),
    );
    add("--dynamics", r.dynamics.map(|d| json!({ "dynamics": d })));
    add(
        "--sampling-iters",
        r.sampling_iters
            .map(|x| json!({ "fqi": { "sampling_iters": x } })),
    );
    add(
        "--fqi-iters",
        r.fqi_iters.map(|x| json!({ "fqi": { "fqi_iters": x } })),
    );
    add(
        "--cem-iters",
        r.cem_iters.map(|x| json!({ "cem": { "iterations": x } })),
    );
    add("--n-test", r.n_test.map(|x| json!({ "n_test": x })));
    add(
        "--data-trajectories",
        r.data_trajectories
            .map(|x| json!({ "data": { "trajectories": x } })),
    );
    add(
        "--train-iters",
        r.train_iters
            .map(|x| json!({ "train": { "iterations": x } })),
    );
    add(
        "--parallel",
        r.parallel
            .map(|x| json!({ "parallel": x, "data": { "parallel": x } })),
    );
    add(
        "--car-speed",
        r.car_speed.map(|x| json!({ "task": { "car_speed": x } })),
    );
    add(
        "--features",
        r.features.as_ref().map(|x| json!({ "features": x })),
    );
    add(
        "--weights",
        r.weights.as_ref().map(|x| json!({ "feature_weights": x })),
    );
    add(
        "--torch-threads",
        r.torch_threads.map(|x| json!({ "torch_threads": x })),
    );
    add("--seed", r.seed.map(seed_overrides));
    given
}

/// The run flags given (other than --out and --cache), by name.
fn run_flags_given(r: &RunArgs) -> Vec<&'static str> {
    run_overrides(r).into_iter().map(|(flag, _)| flag).collect()
}

fn main() -> ExitCode {
    // RUST_LOG as `target=level` pairs and a default level (`warn`, `vs_fqi=debug,info`); the
    // regular-expression filters of EnvFilter are not needed, and their regex engine is not
    // compiled (a bad RUST_LOG falls back to warn, as before).
    let filter = std::env::var("RUST_LOG")
        .ok()
        .and_then(|s| s.parse::<Targets>().ok())
        .unwrap_or_else(|| Targets::new().with_default(LevelFilter::WARN));
    tracing_subscriber::registry()
        .with(tracing_subscriber::fmt::layer().with_writer(std::io::stderr))
        .with(filter)
        .init();
    let cli: Cli = parse_args();
    let flags = match &cli.command {
        Some(Command::Data(_)) => DATA_FLAGS,
        Some(Command::Train(_)) => TRAIN_FLAGS,
        Some(Command::Stress(_)) => STRESS_FLAGS,
        _ => RUN_FLAGS,
    };
    match real_main(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if let Some(c) = e.downcast_ref::<ConfigError>() {
                eprintln!("{}", config_line(c, flags));
                ExitCode::from(2)
            } else if let Some(u) = e.downcast_ref::<Usage>() {
                eprintln!("{u}");
                ExitCode::from(2)
            } else {
                eprintln!("Error: {e:#}");
                ExitCode::FAILURE
            }
        }
    }
}

fn print_results(out: &Path, res: &RunResults) -> Result<()> {
    println!("{}", std::fs::read_to_string(out.join("results.md"))?);
    eprintln!(
        "stages: {}",
        vs_experiment::pipeline::stages_line(&res.stages)
    );
    eprintln!("run directory: {} ({:.0} s)", out.display(), res.seconds);
    Ok(())
}

fn real_main(cli: Cli) -> Result<()> {
    let progress = if cli.global.quiet {
        Progress::Hidden
    } else {
        Progress::Bar
    };
    if let Some(dir) = &cli.resume {
        let mut extra = run_flags_given(&cli.run);
        if cli.global.config.is_some() {
            extra.push("--config");
        }
        if cli.run.out.is_some() {
            extra.push("--out");
        }
        if cli.command.is_some() || !extra.is_empty() {
            return Err(Usage(format!(
                "error: --resume takes its settings from {}; it combines with --cache and --quiet only (got {})",
                dir.display(),
                if extra.is_empty() { "a subcommand".to_string() } else { extra.join(", ") }
            ))
            .into());
        }
        let state = dir.join(CHECKPOINTS).join(RUN_STATE);
        if !state.exists() {
            return Err(Usage(format!(
                "error: invalid --resume {}: valid a run directory with checkpoints ({} is missing{})",
                dir.display(),
                state.display(),
                if dir.join("results.json").exists() { "; that run finished" } else { "" }
            ))
            .into());
        }
        let res = resume(dir, cli.run.cache.as_deref(), progress)?;
        return print_results(dir, &res);
    }
    let mut cfg = load_config(&cli.global.config)?;
    match cli.command {
        Some(Command::Data(a)) => {
            cfg.data.trajectories = a.trajectories;
            cfg.data.steps = a.steps;
            cfg.data.cars = a.cars;
            cfg.data.seed = a.seed;
            validate_task(&cfg.task)?;
            validate_data(&cfg.data, &cfg.task)?;
            let t = std::time::Instant::now();
            // Open the extractor first: a missing Python or weights file fails before any work.
            let mut extractor = match &a.features {
                Some(f) => {
                    cfg.features = f.clone();
                    cfg.feature_weights = a.weights.clone();
                    vs_features::FeatureSpec::parse(&cfg.features, cfg.feature_weights.clone())
                        .map_err(|e| Usage(format!("error: invalid --features {f:?}: {e}")))?;
                    Some(open_extractor(&cfg)?)
                }
                None => None,
            };
            let mut ds = generate(&cfg.task, &cfg.data, progress)?;
            if let Some(ex) = extractor.as_mut() {
                ds.features = Some(dataset_features(&ds, ex.as_mut(), cfg.dtype(), progress)?);
            }
            ds.save(&a.out)
                .with_context(|| format!("saving {}", a.out.display()))?;
            eprintln!(
                "wrote {} trajectories x {} steps to {} in {:.1} s",
                ds.n_traj,
                ds.horizon,
                a.out.display(),
                t.elapsed().as_secs_f64()
            );
        }
        Some(Command::Train(a)) => {
            cfg.train.iterations = a.iterations;
            cfg.train.seed = a.seed;
            cfg.train.quiet = cli.global.quiet;
            validate_train(&cfg.train, a.dynamics, a.n_f)?;
            let ds = DynamicsDataset::load(&a.data)
                .with_context(|| format!("loading {}", a.data.display()))?;
            let (model, report) =
                vs_dynamics::train::train_from_dataset(&ds, &cfg.train, a.dynamics, a.n_f)?;
            print_train_report(&report);
            model
                .save(&a.out)
                .with_context(|| format!("saving {}", a.out.display()))?;
            eprintln!("wrote model to {}", a.out.display());
        }
        Some(Command::Diagnose(a)) => {
            let (_, table, plot) = vs_experiment::diagnose::diagnose_run(&a.run_dir)?;
            println!("{table}");
            eprintln!("plot: {}", plot.display());
        }
        Some(Command::Stress(a)) => {
            let r =
                vs_cli::stress::stress(&a.run_dir, a.n_test, a.conditions, a.ibvs_gain, progress)?;
            println!("{}", vs_experiment::stress::stress_markdown(&r));
            eprintln!(
                "wrote {}/stress.md and stress.json ({:.0} s)",
                a.run_dir.display(),
                r.seconds
            );
        }
        Some(Command::Sweep(a)) => {
            if a.grid.is_some() {
                // A grid file's cells apply onto the base config, as on Ray
                // (`python -m vservo.sweep`), so either scheduler resumes the other's sweep;
                // its [base] is where shared settings go.
                if cli.global.config.is_some() {
                    return Err(Usage(
                        "error: --config: a grid file's [base] holds the cells' shared settings"
                            .into(),
                    )
                    .into());
                }
                cfg = RunConfig::default();
            }
            apply_run_args(&mut cfg, &a.run, cli.global.quiet)?;
            let out = a
                .run
                .out
                .clone()
                .unwrap_or_else(|| PathBuf::from("runs/sweep"));
            let cache = a.run.cache.clone().unwrap_or_else(|| CACHE.into());
            let budget = f64::from(a.budget_minutes) * 60.0;
            let grid = match &a.grid {
                Some(path) => {
                    let text = std::fs::read_to_string(path)
                        .with_context(|| format!("reading {}", path.display()))?;
                    let name = path
                        .file_stem()
                        .map_or("sweep".into(), |s| s.to_string_lossy());
                    Grid::from_toml(&text, &name, a.budget.as_deref())
                        .with_context(|| format!("grid file {}", path.display()))?
                }
                None => {
                    let values: Vec<serde_json::Value> =
                        a.layers.iter().map(|l| l.as_str().into()).collect();
                    Grid::axis("layers", "features", &values)?
                }
            };
            let res = run_grid(&grid, &cfg, &out, &cache, Some(budget), progress)?;
            println!("{}", std::fs::read_to_string(out.join("results.md"))?);
            for (label, fresh) in res.cells.iter().zip(&res.fresh_seconds) {
                println!("{label}: {fresh:.0} s as a fresh run");
            }
            if let Some((f, v)) = &res.validation_pick {
                println!("validation picks {f} (FQI validation cost {v:.3})");
            }
            match &res.budget_pick {
                Some((f, v)) => println!(
                    "within {:.0} min a run, validation picks {f} (FQI validation cost {v:.3})",
                    a.budget_minutes
                ),
                None => println!("no run with FQI fits {:.0} min", a.budget_minutes),
            }
            eprintln!("sweep directory: {} ({:.0} s)", out.display(), res.seconds);
        }
        None => {
            let r = &cli.run;
            apply_run_args(&mut cfg, r, cli.global.quiet)?;
            cfg.validate()?;
            let out = match &r.out {
                Some(o) => o.clone(),
                None => {
                    let secs = std::time::SystemTime::now()
                        .duration_since(std::time::UNIX_EPOCH)?
                        .as_secs();
                    PathBuf::from(format!("runs/run-{secs}"))
                }
            };
            let cache = r.cache.clone().unwrap_or_else(|| CACHE.into());
            let res = run(&cfg, &out, &cache, progress)?;
            print_results(&out, &res)?;
        }
    }
    Ok(())
}

/// Apply the run flags given on the command line to `cfg` (through the config's one
/// overlay, as a config file or Python's dicts are applied).
fn apply_run_args(cfg: &mut RunConfig, r: &RunArgs, quiet: bool) -> Result<()> {
    for (flag, over) in run_overrides(r) {
        *cfg = overlay(cfg, over).with_context(|| flag)?;
    }
    cfg.train.quiet = quiet;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_help_names_the_default_run() {
        let help = Cli::command().render_long_help().to_string();
        let want = vs_experiment::pipeline::DEFAULT_RUN_FEATURES;
        assert!(help.contains(want), "--help does not name {want}:\n{help}");
        let methods = RunConfig::default()
            .methods
            .iter()
            .map(|m| m.key())
            .collect::<Vec<_>>()
            .join(",");
        assert!(help.contains(&methods), "--help does not name {methods}");
    }

    #[test]
    fn no_config_means_the_default_run() {
        assert_eq!(load_config(&None).unwrap(), RunConfig::default());
    }
}
