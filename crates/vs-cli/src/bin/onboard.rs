//! The onboard controller (issue 10): camera frame in, action out, with no Python, torch,
//! simulator or renderer in the loop.
//!
//!     cargo run --release --bin onboard -- --run RUN_DIR --frames DIR
//!     cargo run --release --bin onboard -- --model MODEL --theta THETA \
//!         --features FILE.onnx --frames DIR
//!     cargo run --release --bin onboard -- --model MODEL \
//!         --theta THETA --features FILE.onnx --sim [--seed S --cars train|novel]
//!     cargo run --release --bin onboard -- --run RUN_DIR --features FILE.onnx \
//!         --bag IN [--image-topic /camera/image_raw] --out OUT [--goal IMAGE]
//!
//! The first frame is the goal image x* (set once); every frame (the first included) then
//! goes frame -> features (the ONNX export, or `pixels`) -> standardized pyramid ->
//! `ServoPolicy::act` -> action, timed per frame (features + servo, batch 1). Frames come from
//! a directory of 128x128 PNGs in name order (e.g. what `sim episode --out DIR` writes), or
//! from the simulator itself: `--sim` runs the closed loop on
//! the benchmark episode of `--seed` (the pipeline's seeds, SPEC 7) and applies each action.
//! `--bag IN` reads the frames of a ROS 2 bag instead (issue 36; `vs_cli::bag`, vs-bag):
//! `sensor_msgs/msg/Image` (rgb8, bgr8, mono8, rgba8, bgra8) or `CompressedImage` (jpeg, png)
//! on `--image-topic` (default `/camera/image_raw`, what `sim episode --bag` writes), in
//! recorded order, each resized to 128x128 where it differs; `--out OUT` writes one
//! `geometry_msgs/msg/TwistStamped` per frame on `/vservo/cmd_vel` (the action in m/s and
//! rad/s, in the quad's body frame, by the task's action bounds: the run's config with
//! --run, else the default task's), stamped with its image's header stamp and logged at its
//! image's log time: a ROS 2 bag too. `--goal IMAGE` (with --frames or --bag) takes the goal
//! x* from an image file instead of the first frame.
//!
//! Output: one line per frame, `t u_vx u_vy u_vz u_wz` (normalized actions), then a summary
//! on stderr (frames/s of features + servo, the backend); `--actions-out FILE.json` also
//! writes the actions (and, with `--sim`, the simulator's per-step costs).
//!
//! Options: `--backend ort|tract`, `--threads N` (intra-op threads of the feature runtime),
//! `--servo SPEC` (with --model: how the servo acts, e.g.
//! `mode=clip,window=0.125,feedforward=0.2` or `paper`; default the base config's, the main
//! job's; with --run the bundle records it), `--method M` (with --run: which of the
//! run's servos, default the one its bundle serves), `--loops N`
//! (replay the frame directory N times for a steadier rate), `--quiet` (no per-frame lines).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use vs_dynamics::bundle::BundleServo;
use vs_dynamics::extractor::{FeatureExtractor, PixelFeatures, PIXELS};
use vs_dynamics::features::{FeatureMaps, FeaturePyramid};
use vs_dynamics::model::ModelFile;
use vs_dynamics::policy::ServoPolicy;
use vs_dynamics::servo::Theta;
use vs_dynamics::ServoSpec;
use vs_features::{check_model, Backend, FeatureSpec, OnnxFeatures, OnnxOptions};

/// The frames the onboard loop takes (width, height): the benchmark camera's.
const IMAGE: (usize, usize) = (128, 128);
const USAGE: &str = "usage: onboard (--run RUN_DIR [--method M] | --model MODEL --theta THETA \
[--servo mode=clip,window=SIGMA,feedforward=RATE|paper]) [--features FILE.onnx|pixels] (--frames DIR [--loops N] | --sim [--seed S] [--cars train|novel]) [--backend ort|tract] \
[--threads N] [--actions-out FILE.json] [--quiet]
       onboard ... --bag IN [--image-topic T] [--out OUT] [--goal IMAGE]";

#[derive(Debug, Default)]
enum ServoSource {
    /// `--run DIR [--method M]`: the servo the run recorded (servo.json).
    Run {
        dir: PathBuf,
        method: Option<String>,
    },
    /// `--model MODEL --theta THETA [--servo SPEC]`.
    Files {
        model: PathBuf,
        theta: PathBuf,
        servo: ServoSpec,
    },
    #[default]
    Missing,
}

#[derive(Debug, Default)]
struct Args {
    /// Where the servo comes from: a run directory's bundle, or a model and theta file.
    servo: ServoSource,
    features: String,
    frames: Option<PathBuf>,
    /// `--bag IN`: a ROS 2 bag's image topic.
    bag: Option<PathBuf>,
    image_topic: String,
    /// `--out OUT`: the actions as a ROS 2 bag (with --bag).
    out: Option<PathBuf>,
    /// `--goal IMAGE`: x* from an image file instead of the first frame.
    goal: Option<PathBuf>,
    sim: bool,
    seed: u64,
    cars: String,
    loops: usize,
    backend: Option<Backend>,
    threads: Option<usize>,
    actions_out: Option<PathBuf>,
    quiet: bool,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        seed: 1_000_000, // the first test episode (SPEC 7)
        cars: "train".into(),
        image_topic: vs_cli::bag::IMAGE_TOPIC.into(),
        loops: 1,
        ..Args::default()
    };
    let mut it = std::env::args().skip(1);
    let mut model = None;
    let mut theta = None;
    let mut spec = None;
    let mut run = None;
    let mut method = None;
    let mut features = None;
    while let Some(k) = it.next() {
        let mut val = |name: &str| {
            it.next()
                .with_context(|| format!("{name} needs a value\n{USAGE}"))
        };
        match k.as_str() {
            "--run" => run = Some(PathBuf::from(val("--run")?)),
            "--method" => method = Some(val("--method")?),
            "--model" => model = Some(PathBuf::from(val("--model")?)),
            "--theta" => theta = Some(PathBuf::from(val("--theta")?)),
            "--features" => features = Some(val("--features")?),
            "--frames" => a.frames = Some(PathBuf::from(val("--frames")?)),
            "--bag" => a.bag = Some(PathBuf::from(val("--bag")?)),
            "--image-topic" => a.image_topic = val("--image-topic")?,
            "--out" => a.out = Some(PathBuf::from(val("--out")?)),
            "--goal" => a.goal = Some(PathBuf::from(val("--goal")?)),
            "--sim" => a.sim = true,
            "--seed" => a.seed = val("--seed")?.parse().context("--seed")?,
            "--cars" => a.cars = val("--cars")?,
            "--loops" => a.loops = val("--loops")?.parse().context("--loops")?,
            "--backend" => a.backend = Some(Backend::parse(&val("--backend")?)?),
            "--threads" => a.threads = Some(val("--threads")?.parse().context("--threads")?),
            "--servo" => {
                let v = val("--servo")?;
                spec = Some(v.parse::<ServoSpec>().with_context(|| format!("--servo {v:?}"))?);
            }
            old @ ("--mode" | "--window" | "--feedforward") => bail!(
                "{old} is part of --servo now: --servo {}=VALUE (e.g. --servo mode=clip,window=0.125,feedforward=0.2)",
                &old[2..]
            ),
            "--actions-out" => a.actions_out = Some(PathBuf::from(val("--actions-out")?)),
            "--quiet" => a.quiet = true,
            "-h" | "--help" => {
                println!("{USAGE}");
                std::process::exit(0);
            }
            other => bail!("unknown argument {other:?}\n{USAGE}"),
        }
    }
    a.servo = match (run, model, theta) {
        (Some(dir), None, None) => {
            if spec.is_some() {
                bail!("--servo comes from the run's bundle with --run\n{USAGE}");
            }
            ServoSource::Run { dir, method }
        }
        (None, Some(model), Some(theta)) => {
            if method.is_some() {
                bail!("--method needs --run\n{USAGE}");
            }
            ServoSource::Files {
                model,
                theta,
                servo: spec.unwrap_or_else(|| vs_experiment::config::RunConfig::default().servo),
            }
        }
        (Some(_), _, _) => bail!("give --run DIR or --model and --theta, not both\n{USAGE}"),
        _ => bail!("--run DIR, or --model and --theta, are required\n{USAGE}"),
    };
    // Pixel servos need no feature file; deep ones name their ONNX export.
    a.features = features.unwrap_or_else(|| PIXELS.to_string());
    if usize::from(a.sim) + usize::from(a.frames.is_some()) + usize::from(a.bag.is_some()) != 1 {
        bail!("give exactly one of --frames DIR, --bag IN and --sim\n{USAGE}");
    }
    if a.out.is_some() && a.bag.is_none() {
        bail!("--out OUT writes the actions as a ROS 2 bag: it goes with --bag IN\n{USAGE}");
    }
    if a.goal.is_some() && a.sim {
        bail!(
            "--goal goes with --frames or --bag: the simulator's goal is its episode's x*\n{USAGE}"
        );
    }
    if a.loops != 1 && a.bag.is_some() {
        bail!("--loops replays a frame directory; a bag is read once");
    }
    if a.loops == 0 {
        bail!("--loops must be at least 1");
    }
    Ok(a)
}

/// Where frames come from; `advance` applies the action to the world (if any) and gives
/// the next frame, or None at the end.
trait FrameSource {
    fn first(&mut self) -> Result<Vec<u8>>;
    fn advance(&mut self, action: [f32; 4]) -> Result<Option<Vec<u8>>>;
    /// Per-step costs (simulator only).
    fn costs(&self) -> Vec<f64> {
        Vec::new()
    }
    /// The last frame's (log time, header stamp) in nanoseconds (bags only).
    fn stamp(&self) -> Option<(u64, u64)> {
        None
    }
}

/// The image topic of a ROS 2 bag, frame by frame, in recorded order.
struct BagFrames<'a> {
    camera: vs_cli::bag::BagCamera<'a>,
    stamp: Option<(u64, u64)>,
}

impl<'a> BagFrames<'a> {
    fn new(bag: &'a vs_bag::BagReader, topic: &str) -> Result<Self> {
        let size = (IMAGE.0 as u32, IMAGE.1 as u32);
        Ok(Self {
            camera: vs_cli::bag::BagCamera::new(bag, topic, size)?,
            stamp: None,
        })
    }

    fn next(&mut self) -> Result<Option<Vec<u8>>> {
        Ok(self.camera.next_frame()?.map(|(log, stamp, rgb)| {
            self.stamp = Some((log, stamp));
            rgb
        }))
    }
}

impl FrameSource for BagFrames<'_> {
    fn first(&mut self) -> Result<Vec<u8>> {
        self.next()?
            .context("the image topic ended before its first frame")
    }

    fn advance(&mut self, _action: [f32; 4]) -> Result<Option<Vec<u8>>> {
        self.next()
    }

    fn stamp(&self) -> Option<(u64, u64)> {
        self.stamp
    }
}

/// 128x128 RGB PNGs of a directory, in file-name order, replayed `loops` times.
struct DirFrames {
    files: Vec<PathBuf>,
    next: usize,
    loops: usize,
}

impl DirFrames {
    fn new(dir: &Path, loops: usize) -> Result<Self> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading the frame directory {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")))
            .collect();
        files.sort();
        if files.is_empty() {
            bail!("no .png frames in {}", dir.display());
        }
        Ok(Self {
            files,
            next: 0,
            loops,
        })
    }

    fn read(&self, i: usize) -> Result<Vec<u8>> {
        let p = &self.files[i % self.files.len()];
        let img = image::open(p)
            .with_context(|| format!("reading frame {}", p.display()))?
            .to_rgb8();
        if img.dimensions() != (128, 128) {
            bail!(
                "frame {} is {}x{}, the servo takes 128x128",
                p.display(),
                img.width(),
                img.height()
            );
        }
        Ok(img.into_raw())
    }
}

impl FrameSource for DirFrames {
    fn first(&mut self) -> Result<Vec<u8>> {
        self.next = 1;
        self.read(0)
    }

    fn advance(&mut self, _action: [f32; 4]) -> Result<Option<Vec<u8>>> {
        if self.next >= self.files.len() * self.loops {
            return Ok(None);
        }
        self.next += 1;
        self.read(self.next - 1).map(Some)
    }
}

mod sim {
    use super::*;
    use vs_sim::cars::CarSet;
    use vs_sim::episodes::{EpisodeError, EpisodeQueue};
    use vs_sim::task::TaskParams;
    use vs_sim::vec_env::VecCarFollowing;

    /// The benchmark episode `seed` (default task parameters, as the `fqi` pipeline), one
    /// task, each action applied by the simulator, in the project's one episode loop.
    pub struct SimFrames {
        env: VecCarFollowing,
        queue: EpisodeQueue,
    }

    impl SimFrames {
        pub fn new(cars: &str, seed: u64) -> Result<Self> {
            let set: CarSet = cars
                .parse()
                .map_err(|e: String| anyhow::anyhow!("--cars: {e}"))?;
            let mut env = VecCarFollowing::new(TaskParams::default(), 1)
                .context("building the simulator (renderer, city)")?;
            let mut episode = Some(env.initial_state(set, seed)?);
            let mut queue = EpisodeQueue::new(1);
            queue.refill(&mut env, |_, _, _| Ok::<_, EpisodeError>(episode.take()))?;
            Ok(Self { env, queue })
        }
    }

    impl FrameSource for SimFrames {
        fn first(&mut self) -> Result<Vec<u8>> {
            // A fresh reset starts at the goal view: the first observation is x*.
            Ok(self.env.goal(0).rgb.clone())
        }

        fn advance(&mut self, action: [f32; 4]) -> Result<Option<Vec<u8>>> {
            if self.queue.episode_at(0).is_none() {
                return Ok(None);
            }
            if self.queue.step(&mut self.env, &mut [action])?[0].ended {
                return Ok(None);
            }
            Ok(Some(self.env.observation(0).rgb.clone()))
        }

        fn costs(&self) -> Vec<f64> {
            let o = self.queue.outcome(0).or_else(|| self.queue.progress(0));
            o.map_or_else(Vec::new, |o| {
                o.costs.iter().map(|&c| f64::from(c)).collect()
            })
        }
    }
}

fn open_features(a: &Args) -> Result<Box<dyn FeatureExtractor>> {
    // The project's one feature-spec parser; a bare FILE.onnx means onnx:FILE.onnx here.
    let spec = if a.features == PIXELS || a.features.starts_with("onnx:") {
        a.features.clone()
    } else {
        format!("onnx:{}", a.features)
    };
    let path = match FeatureSpec::parse(&spec, None)? {
        FeatureSpec::Pixels => return Ok(Box::new(PixelFeatures)),
        FeatureSpec::Onnx { path, .. } => path,
        FeatureSpec::Torch { .. } => anyhow::bail!("onboard runs pixels or an ONNX export"),
    };
    let opts = OnnxOptions {
        backend: a.backend,
        threads: a.threads,
        ort_library: None,
    };
    let ex = OnnxFeatures::open(&path, &opts)?;
    eprintln!(
        "onboard: features {} ({}, {} channels) on {} with {} thread(s)",
        path.display(),
        ex.kind(),
        ex.channels(),
        ex.backend().name(),
        ex.threads()
    );
    Ok(Box::new(ex))
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() -> Result<()> {
    let a = parse_args()?;
    vs_cli::print_spelling_notes();
    // Load and check everything before the first frame.
    let (model, model_path, theta, spec) = match &a.servo {
        ServoSource::Run { dir, method } => {
            let s = BundleServo::open(dir, method.as_deref())
                .with_context(|| format!("loading the servo of the run {}", dir.display()))?;
            let path = s.bundle.model_path(dir);
            (s.model, path, s.theta, s.servo)
        }
        ServoSource::Files {
            model,
            theta,
            servo,
        } => {
            let m = ModelFile::load(model)
                .with_context(|| format!("loading the model {}", model.display()))?;
            let t =
                Theta::load(theta).with_context(|| format!("loading theta {}", theta.display()))?;
            (m, model.clone(), t, *servo)
        }
        ServoSource::Missing => unreachable!("parse_args always sets the servo"),
    };
    let mut features = open_features(&a)?;
    check_model(features.as_ref(), &model, &model_path, IMAGE)?;
    let standardizer = model
        .standardizer
        .clone()
        .context("the model has no standardizer")?;
    let levels = model.dynamics.n_levels();
    let mut servo = ServoPolicy::from_model_file(&model, theta, spec)
        .with_context(|| format!("the servo weights for the model {}", model_path.display()))?;
    // The output twist's units: the task's action bounds (the run's config with --run).
    let bounds = match &a.servo {
        ServoSource::Run { dir, .. } if a.out.is_some() && dir.join("config.toml").is_file() => {
            let p = dir.join("config.toml");
            vs_experiment::config::RunConfig::from_file(&p)
                .with_context(|| format!("the action bounds of the run: {}", p.display()))?
                .task
                .bounds
        }
        _ => vs_experiment::config::RunConfig::default().task.bounds,
    };
    let (w, h) = IMAGE;
    let goal_image = match &a.goal {
        Some(p) => Some(vs_cli::bag::read_image(p, (w as u32, h as u32))?),
        None => None,
    };
    let bag_reader;
    let mut source: Box<dyn FrameSource + '_> = match (&a.frames, &a.bag, a.sim) {
        (Some(dir), _, _) => Box::new(DirFrames::new(dir, a.loops)?),
        (None, Some(path), _) => {
            bag_reader = vs_bag::BagReader::open(path)
                .with_context(|| format!("opening the bag {}", path.display()))?;
            Box::new(BagFrames::new(&bag_reader, &a.image_topic)?)
        }
        (None, None, true) => Box::new(sim::SimFrames::new(&a.cars, a.seed)?),
        (None, None, false) => {
            bail!("give exactly one of --frames DIR, --bag IN and --sim\n{USAGE}")
        }
    };
    if let Some(out) = &a.out {
        // Refuse an existing output before the first frame, not after the last.
        if out.exists() && std::fs::read_dir(out).map_or(true, |mut d| d.next().is_some()) {
            bail!(
                "{} exists already: name a new directory for the output bag",
                out.display()
            );
        }
    }

    let (fh, fw) = features.map_size(w, h)?;
    let mut raw = vec![FeatureMaps::zeros(features.channels(), fh, fw)];
    let mut frame = source.first()?;
    // The goal image x*: the first frame (whose features then serve its own step), or --goal.
    features.extract(&[goal_image.as_ref().unwrap_or(&frame)], w, h, &mut raw)?;
    let mut y = FeaturePyramid::build(&raw[0], &standardizer, levels)?;
    servo.set_goal(&y)?;
    let mut y_is_frame = goal_image.is_none();

    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    let mut actions: Vec<[f32; 4]> = Vec::new();
    let mut stamps: Vec<(u64, u64)> = Vec::new();
    let (mut t_feat, mut t_servo) = (Vec::new(), Vec::new());
    let t_all = Instant::now();
    loop {
        // The goal frame's features are y already; every later frame is featurized here.
        let t0 = Instant::now();
        let featurized = !y_is_frame;
        if featurized {
            features.extract(&[&frame], w, h, &mut raw)?;
            y.rebuild(&raw[0], &standardizer)?;
        }
        y_is_frame = false;
        let t1 = Instant::now();
        let u = servo.act(&y)?;
        let t2 = Instant::now();
        if featurized {
            t_feat.push((t1 - t0).as_secs_f64());
        }
        t_servo.push((t2 - t1).as_secs_f64());
        if !a.quiet {
            writeln!(out, "{} {} {} {} {}", actions.len(), u[0], u[1], u[2], u[3])?;
        }
        actions.push(u);
        if let Some(s) = source.stamp() {
            stamps.push(s);
        }
        match source.advance(u)? {
            Some(f) => frame = f,
            None => break,
        }
    }
    out.flush()?;
    let wall = t_all.elapsed().as_secs_f64();
    let n = t_feat.len();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let loop_s = mean(&t_feat) + mean(&t_servo);
    eprintln!(
        "onboard: {} frames; features {:.2} ms (median {:.2}), servo {:.3} ms (median {:.3}) \
         per frame: {:.0} frames/s closed loop (features + servo, batch 1); wall {:.2} s with \
         frame I/O",
        actions.len(),
        1e3 * mean(&t_feat),
        1e3 * median(&t_feat),
        1e3 * mean(&t_servo),
        1e3 * median(&t_servo),
        if n > 0 { 1.0 / loop_s } else { f64::NAN },
        wall
    );
    if let Some(path) = &a.out {
        let t = Instant::now();
        vs_cli::bag::write_actions(path, &stamps, &actions, &bounds)
            .with_context(|| format!("writing the output bag {}", path.display()))?;
        eprintln!(
            "onboard: {} actions written to the ROS 2 bag {} ({:.3} s); {:.0} frames/s end to \
             end (bag read and decode, features, servo, bag write)",
            actions.len(),
            path.display(),
            t.elapsed().as_secs_f64(),
            actions.len() as f64 / (wall + t.elapsed().as_secs_f64())
        );
    }
    if let Some(p) = &a.actions_out {
        let doc = serde_json::json!({
            "model": model_path,
            "run": match &a.servo { ServoSource::Run { dir, .. } => Some(dir), _ => None },
            "theta": match &a.servo { ServoSource::Files { theta, .. } => Some(theta), _ => None },
            "features": a.features,
            "kind": features.kind(),
            "actions": actions,
            "costs": source.costs(),
            "features_ms_mean": 1e3 * mean(&t_feat),
            "servo_ms_mean": 1e3 * mean(&t_servo),
            "frames_per_s": if n > 0 { 1.0 / loop_s } else { f64::NAN },
        });
        std::fs::write(p, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
