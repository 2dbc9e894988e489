//! `fqi`: the main job. With no subcommand it runs the whole pipeline (dynamics data ->
//! dynamics model -> FQI and baselines -> evaluation -> run directory). `fqi data` and
//! `fqi train` run the first two stages alone.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use vs_dynamics::bilinear::Variant;
use vs_dynamics::dataset::DynamicsDataset;
use vs_fqi::datagen::{dataset_features, generate};
use vs_fqi::pipeline::{open_extractor, print_train_report, run, sweep, Method, RunConfig};
use vs_fqi::Progress;
use vs_sim::cars::CarSet;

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
    #[command(flatten)]
    run: RunArgs,
}

/// Options every command takes.
#[derive(Args, Debug)]
struct GlobalArgs {
    /// Start from this TOML config (a run directory's config.toml works); flags override it.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// No progress bars.
    #[arg(long, global = true)]
    quiet: bool,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Generate the dynamics data set with the simulator's data policy.
    Data(DataArgs),
    /// Train a bilinear dynamics model from a data set.
    Train(TrainArgs),
    /// Run the pipeline once per feature extractor (the run options apply to each) and
    /// write the merged table: `fqi sweep --layers efficientnet-lite0:block1,...`.
    Sweep(SweepArgs),
}

#[derive(Args, Debug)]
struct SweepArgs {
    /// Feature extractors, comma-separated (e.g. pixels,efficientnet-lite0:block2).
    #[arg(long, value_delimiter = ',', required = true)]
    layers: Vec<String>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Run directory (default: runs/<timestamp>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Cache of data sets and models, shared between runs.
    #[arg(long, default_value = "runs/cache")]
    cache: PathBuf,
    /// Methods to run, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',')]
    methods: Option<Vec<Method>>,
    /// Bilinear dynamics variant.
    #[arg(long, value_parser = parse_variant)]
    dynamics: Option<Variant>,
    /// FQI sampling iterations S.
    #[arg(long)]
    sampling_iters: Option<usize>,
    /// FQI iterations K per sampling iteration.
    #[arg(long)]
    fqi_iters: Option<usize>,
    /// CEM iterations.
    #[arg(long)]
    cem_iters: Option<usize>,
    /// Test trajectories per car set.
    #[arg(long)]
    n_test: Option<usize>,
    /// Dynamics data: trajectories.
    #[arg(long)]
    data_trajectories: Option<usize>,
    /// Dynamics model: Adam iterations.
    #[arg(long)]
    train_iters: Option<usize>,
    /// Tasks stepped and rendered together.
    #[arg(long)]
    parallel: Option<usize>,
    /// Car speed, m/s (paper 1.0; the authors' code 2.5).
    #[arg(long)]
    car_speed: Option<f32>,
    /// Features: pixels, efficientnet-lite0:<block1..block7>[@upsample] or
    /// vgg16:<conv1_2|conv2_2|conv3_3|conv4_3|conv5_3> (torch extractors run in vservo's
    /// Python sidecar: `bash scripts/setup-python.sh`, or set VSERVO_PYTHON), or
    /// onnx:FILE.onnx (an export of `python -m vservo.export`, run natively, no Python).
    #[arg(long)]
    features: Option<String>,
    /// Weights file of a torch extractor (VGG16: torchvision's vgg16-397923af.pth).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// torch threads of the feature sidecar.
    #[arg(long)]
    torch_threads: Option<usize>,
    /// Seed of the data set, the model's training and the exploration noise of FQI and CEM
    /// (validation and test episodes keep their fixed seeds, so runs stay comparable).
    #[arg(long)]
    seed: Option<u64>,
}

#[derive(Args, Debug)]
struct DataArgs {
    /// Output file (safetensors).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 100)]
    trajectories: usize,
    #[arg(long, default_value_t = 100)]
    steps: usize,
    #[arg(long, value_parser = parse_cars, default_value = "train")]
    cars: CarSet,
    #[arg(long, default_value_t = 0)]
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
    #[arg(long, default_value_t = 10_000)]
    iterations: usize,
    #[arg(long, value_parser = parse_variant, default_value = "locally_connected")]
    dynamics: Variant,
    #[arg(long, default_value_t = 5)]
    n_f: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn parse_variant(s: &str) -> Result<Variant, String> {
    Variant::parse(&s.replace('-', "_")).map_err(|e| e.to_string())
}

fn parse_cars(s: &str) -> Result<CarSet, String> {
    match s {
        "train" => Ok(CarSet::Train),
        "novel" => Ok(CarSet::Novel),
        _ => Err(format!("unknown car set {s:?} (train or novel)")),
    }
}

fn load_config(path: &Option<PathBuf>) -> Result<RunConfig> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading config {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing config {}", p.display()))
        }
        None => Ok(RunConfig::default()),
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let progress = if cli.global.quiet {
        Progress::Hidden
    } else {
        Progress::Bar
    };
    let mut cfg = load_config(&cli.global.config)?;
    match cli.command {
        Some(Command::Data(a)) => {
            cfg.data.trajectories = a.trajectories;
            cfg.data.steps = a.steps;
            cfg.data.cars = a.cars;
            cfg.data.seed = a.seed;
            let t = std::time::Instant::now();
            // Open the extractor first: a missing Python or weights file fails before any work.
            let mut extractor = match &a.features {
                Some(f) => {
                    cfg.features = f.clone();
                    cfg.feature_weights = a.weights.clone();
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
            let ds = DynamicsDataset::load(&a.data)
                .with_context(|| format!("loading {}", a.data.display()))?;
            cfg.train.iterations = a.iterations;
            cfg.train.seed = a.seed;
            cfg.train.quiet = cli.global.quiet;
            let (model, report) =
                vs_dynamics::train::train_from_dataset(&ds, &cfg.train, a.dynamics, a.n_f)?;
            print_train_report(&report);
            model
                .save(&a.out)
                .with_context(|| format!("saving {}", a.out.display()))?;
            eprintln!("wrote model to {}", a.out.display());
        }
        Some(Command::Sweep(a)) => {
            apply_run_args(&mut cfg, &a.run, cli.global.quiet);
            let out = a
                .run
                .out
                .clone()
                .unwrap_or_else(|| PathBuf::from("runs/sweep"));
            let res = sweep(&cfg, &a.layers, &out, &a.run.cache, progress)?;
            println!("{}", std::fs::read_to_string(out.join("results.md"))?);
            if let Some((f, v)) = &res.validation_pick {
                println!("validation picks {f} (FQI validation cost {v:.3})");
            }
            eprintln!("sweep directory: {} ({:.0} s)", out.display(), res.seconds);
        }
        None => {
            let r = &cli.run;
            apply_run_args(&mut cfg, r, cli.global.quiet);
            let out = match &r.out {
                Some(o) => o.clone(),
                None => {
                    let secs = std::time::SystemTime::now()
                        .duration_since(std::time::UNIX_EPOCH)?
                        .as_secs();
                    PathBuf::from(format!("runs/run-{secs}"))
                }
            };
            let res = run(&cfg, &out, &r.cache, progress)?;
            println!("{}", std::fs::read_to_string(out.join("results.md"))?);
            eprintln!("run directory: {} ({:.0} s)", out.display(), res.seconds);
        }
    }
    Ok(())
}

/// Apply the run flags given on the command line to `cfg`.
fn apply_run_args(cfg: &mut RunConfig, r: &RunArgs, quiet: bool) {
    if let Some(m) = &r.methods {
        cfg.methods = m.clone();
    }
    if let Some(v) = r.dynamics {
        cfg.dynamics = v;
    }
    if let Some(v) = r.sampling_iters {
        cfg.fqi.sampling_iters = v;
    }
    if let Some(v) = r.fqi_iters {
        cfg.fqi.fqi_iters = v;
    }
    if let Some(v) = r.cem_iters {
        cfg.cem.iterations = v;
    }
    if let Some(v) = r.n_test {
        cfg.n_test = v;
    }
    if let Some(v) = r.data_trajectories {
        cfg.data.trajectories = v;
    }
    if let Some(v) = r.train_iters {
        cfg.train.iterations = v;
    }
    if let Some(v) = r.parallel {
        cfg.parallel = v;
        cfg.data.parallel = v;
    }
    if let Some(v) = &r.features {
        cfg.features = v.clone();
    }
    if let Some(v) = &r.weights {
        cfg.feature_weights = Some(v.clone());
    }
    if let Some(v) = r.torch_threads {
        cfg.torch_threads = Some(v);
    }
    if let Some(v) = r.seed {
        cfg.data.seed = v;
        cfg.train.seed = v;
        cfg.fqi.noise_seed = v;
        cfg.cem.seed = v;
        cfg.cem.noise_seed = v;
    }
    if let Some(v) = r.car_speed {
        cfg.task.car_speed = v;
    }
    cfg.train.quiet = quiet;
}
