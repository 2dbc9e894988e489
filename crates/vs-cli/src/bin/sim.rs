//! `sim`: run and record car-following episodes (SPEC section 1).
//!
//! ```text
//! sim episode --cars train --seed 3 --policy zero --out out/ep3
//! ```
//! writes `frame_000.png` (the goal image x*) .. `frame_T.png`, an animated
//! `episode.gif` and `episode.json` (per step: action, cost, done, car pose in the camera
//! frame, bbox, the quad's and the car's world poses, the step's stamp; plus car model, seed,
//! total cost and the task parameters). `--bag DIR` also writes the episode as a ROS 2 bag
//! (MCAP, CDR; `vs_cli::bag`): `/camera/image_raw` (rgb8) and `/camera/camera_info` per
//! frame, `/vservo/cmd_vel` (TwistStamped, m/s and rad/s in the quad's body frame) per step,
//! stamped with the frame it was decided on, and `/quad/pose`, `/car/pose` (PoseStamped in
//! the world) per frame; stamps are simulation time, t * dt from 0.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, RgbImage, RgbaImage};
use indicatif::{ProgressBar, ProgressStyle};
use vs_cli::bag;
use vs_sim::camera::CameraMount;
use vs_sim::cars::{car_models, CarSet};
use vs_sim::episodes::{EpisodeError, EpisodeQueue};
use vs_sim::frame::Frame;
use vs_sim::policy::{DataPolicy, DataPolicyParams, Policy, ZeroPolicy};
use vs_sim::task::{
    build_driver, build_world, trajectory_cost, GroundTruth, TaskCore, TaskParams, Termination,
};
use vs_sim::vec_env::VecCarFollowing;

#[derive(Parser)]
#[command(
    name = "sim",
    about = "Car-following simulator (vservo, SPEC section 1)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
enum PolicyKind {
    /// Hover: zero action.
    Zero,
    /// The dynamics-data policy (random start around the car, fly to a random target, noise).
    Datagen,
}

#[derive(Subcommand)]
enum Command {
    /// Run one episode and write its frames, a GIF and a JSON log.
    Episode {
        /// Car set the car model is drawn from.
        #[arg(long, default_value = "train", value_parser = vs_cli::car_set_parser())]
        cars: CarSet,
        /// Episode seed (car model, place on the road, turns; policy noise).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, value_enum, default_value = "zero")]
        policy: PolicyKind,
        /// Output directory (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Task parameters as TOML (missing fields take the defaults).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override the car speed, m/s.
        #[arg(long)]
        car_speed: Option<f32>,
        /// GIF frame delay, milliseconds.
        #[arg(long, default_value_t = 100)]
        gif_delay_ms: u32,
        /// Also write the episode as a ROS 2 bag directory (metadata.yaml + MCAP); it must
        /// not exist yet.
        #[arg(long)]
        bag: Option<PathBuf>,
    },
    /// Time the vectorised runner: `n` tasks x `steps` steps of the data policy, with and
    /// without rendering.
    Bench {
        #[arg(long, default_value_t = 16)]
        n: usize,
        #[arg(long, default_value_t = 100)]
        steps: usize,
        #[arg(long, default_value = "train", value_parser = vs_cli::car_set_parser())]
        cars: CarSet,
    },
}

#[derive(serde::Serialize)]
struct StepLog {
    t: usize,
    /// Simulation time of the state after this step, t * dt in nanoseconds (the bag's stamp
    /// of frame t; this step's action is stamped with frame t - 1's).
    stamp_ns: u64,
    action: [f32; 4],
    cost: f32,
    done: bool,
    termination: Option<Termination>,
    car_in_camera: [f32; 3],
    bbox: Option<[u32; 4]>,
    occluded: bool,
    collided: bool,
    /// The quad's body pose (x forward, y left, z up) in the world: [x, y, z, qx, qy, qz, qw].
    quad_pose: [f32; 7],
    /// The car's pose in the world, as quad_pose.
    car_pose: [f32; 7],
}

#[derive(serde::Serialize)]
struct EpisodeLog {
    seed: u64,
    car_set: CarSet,
    car_model: usize,
    car_model_name: &'static str,
    policy: PolicyKind,
    steps: usize,
    total_cost: f32,
    termination: Option<Termination>,
    goal_car_in_camera: [f32; 3],
    reset: TruthLog,
    log: Vec<StepLog>,
    params: TaskParams,
}

#[derive(serde::Serialize)]
struct TruthLog {
    car_in_camera: [f32; 3],
    bbox: Option<[u32; 4]>,
    occluded: bool,
    stamp_ns: u64,
    quad_pose: [f32; 7],
    car_pose: [f32; 7],
}

impl TruthLog {
    fn new(t: &GroundTruth, mount: &CameraMount) -> Self {
        let p = t.car_in_camera;
        let (quad_pose, car_pose) = bag::truth_poses(t, mount);
        Self {
            car_in_camera: [p.x, p.y, p.z],
            bbox: t.bbox,
            occluded: t.occluded,
            stamp_ns: 0,
            quad_pose,
            car_pose,
        }
    }
}

fn save_png(frame: &Frame, path: &Path) -> Result<()> {
    let img = RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())
        .context("frame size mismatch")?;
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

fn rgba(frame: &Frame) -> RgbaImage {
    let mut out = RgbaImage::new(frame.width, frame.height);
    for (px, rgb) in out.pixels_mut().zip(frame.rgb.chunks_exact(3)) {
        px.0 = [rgb[0], rgb[1], rgb[2], 255];
    }
    out
}

#[allow(clippy::too_many_arguments)]
fn episode(
    cars: CarSet,
    seed: u64,
    policy_kind: PolicyKind,
    out: &Path,
    config: Option<&Path>,
    car_speed: Option<f32>,
    gif_delay_ms: u32,
    bag_dir: Option<&Path>,
) -> Result<()> {
    let mut params = match config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<TaskParams>(&text)
                .with_context(|| format!("parsing {}", p.display()))?
        }
        None => TaskParams::default(),
    };
    if let Some(v) = car_speed {
        params.car_speed = v;
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let horizon = params.horizon;
    // One task in the project's one episode loop.
    let mut env =
        VecCarFollowing::new(params.clone(), 1).context("building the task (city + renderer)")?;
    let state = env.initial_state(cars, seed)?;
    // The data policy also chooses where the quad starts (a random pose around the car).
    let (mut policy, state): (Box<dyn Policy>, _) = match policy_kind {
        PolicyKind::Zero => (Box::new(ZeroPolicy), state),
        PolicyKind::Datagen => {
            let mut p = DataPolicy::new(DataPolicyParams::default(), &params, seed);
            let state = p.start(state, env.core(0));
            (Box::new(p), state)
        }
    };
    let goal = state.goal;
    let car_model = state.car_model;
    policy.reset(&state);
    let mut queue = EpisodeQueue::new(1);
    let mut episode = Some(state);
    queue.refill(&mut env, |_, _, _| Ok::<_, EpisodeError>(episode.take()))?;
    let truth = |env: &VecCarFollowing| env.results()[0].truth.context("task has no ground truth");
    let mount = params.mount.mount();
    let dt_ns = bag::step_ns(params.dt);
    let reset = TruthLog::new(&truth(&env)?, &mount);
    let mut bag = match bag_dir {
        Some(d) => {
            let mut b = bag::EpisodeBag::create(d, params.intrinsics, params.bounds)
                .with_context(|| format!("creating the bag {}", d.display()))?;
            b.frame(0, env.observation(0))?;
            b.poses(0, &reset.quad_pose, &reset.car_pose)?;
            Some(b)
        }
        None => None,
    };
    let mut frames = vec![rgba(env.observation(0))];
    save_png(env.observation(0), &out.join("frame_000.png"))?;
    let bar = ProgressBar::new(horizon as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} steps {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut log = Vec::with_capacity(horizon);
    let termination = loop {
        let s = env.core(0).state().context("task lost its state")?.clone();
        let u = policy.act(env.observation(0), &s);
        let r = queue.step(&mut env, &mut [u])?[0];
        let info = r.step.info;
        let t = truth(&env)?;
        let p = t.car_in_camera;
        let (quad_pose, car_pose) = bag::truth_poses(&t, &mount);
        let stamp_ns = info.t as u64 * dt_ns;
        if let Some(b) = bag.as_mut() {
            b.action(stamp_ns - dt_ns, &info.action)?;
            b.frame(stamp_ns, env.observation(0))?;
            b.poses(stamp_ns, &quad_pose, &car_pose)?;
        }
        log.push(StepLog {
            t: info.t,
            stamp_ns,
            action: info.action,
            cost: info.cost,
            done: info.done,
            termination: info.termination,
            car_in_camera: [p.x, p.y, p.z],
            bbox: t.bbox,
            occluded: t.occluded,
            collided: t.collided,
            quad_pose,
            car_pose,
        });
        frames.push(rgba(env.observation(0)));
        save_png(
            env.observation(0),
            &out.join(format!("frame_{:03}.png", info.t)),
        )?;
        bar.inc(1);
        if r.ended {
            break info.termination;
        }
    };
    bar.finish_and_clear();
    if let Some(b) = bag {
        let d = b.finish()?;
        println!("{}: ROS 2 bag (MCAP) of the episode", d.display());
    }
    let costs: Vec<f32> = log.iter().map(|s| s.cost).collect();
    let total_cost = trajectory_cost(&costs);

    let gif_path = out.join("episode.gif");
    let file = std::fs::File::create(&gif_path)
        .with_context(|| format!("creating {}", gif_path.display()))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)?;
    let delay = Delay::from_numer_denom_ms(gif_delay_ms, 1);
    enc.encode_frames(
        frames
            .into_iter()
            .map(|img| image::Frame::from_parts(img, 0, 0, delay)),
    )
    .with_context(|| format!("writing {}", gif_path.display()))?;

    let summary = EpisodeLog {
        seed,
        car_set: cars,
        car_model,
        car_model_name: car_models()[car_model].name,
        policy: policy_kind,
        steps: log.len(),
        total_cost,
        termination,
        goal_car_in_camera: [goal.x, goal.y, goal.z],
        reset,
        log,
        params,
    };
    let json_path = out.join("episode.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    println!(
        "{}: car {} ({:?}), {} steps, total cost {:.4}, ended by {:?}",
        out.display(),
        summary.car_model_name,
        cars,
        summary.steps,
        total_cost,
        termination
    );
    Ok(())
}

/// Data-policy actions for every task of `venv` (finished tasks get zeros).
fn datagen_actions(venv: &VecCarFollowing, policies: &mut [DataPolicy], out: &mut [[f32; 4]]) {
    for (i, (p, a)) in policies.iter_mut().zip(out.iter_mut()).enumerate() {
        *a = match venv.core(i).state() {
            Some(s) if !s.done => p.act(venv.observation(i), s),
            _ => [0.0; 4],
        };
    }
}

fn bench(n: usize, steps: usize, cars: CarSet) -> Result<()> {
    let params = TaskParams {
        horizon: steps.max(1),
        ..TaskParams::default()
    };
    let t0 = std::time::Instant::now();
    let (city, renderer) = build_world(&params)?;
    let mut venv =
        VecCarFollowing::with_renderer(params.clone(), n, city.clone(), renderer.clone())?;
    println!(
        "world + renderer + {n} tasks: {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    let mut policies: Vec<DataPolicy> = (0..n)
        .map(|i| DataPolicy::new(DataPolicyParams::default(), &params, i as u64))
        .collect();
    let mut items = Vec::with_capacity(n);
    for (i, p) in policies.iter_mut().enumerate() {
        items.push((
            i,
            p.start(venv.initial_state(cars, i as u64)?, venv.core(0)),
        ));
    }
    venv.reset_at(items)?;
    let mut actions = vec![[0.0f32; 4]; n];
    let t1 = std::time::Instant::now();
    let mut stepped = 0usize;
    for _ in 0..steps {
        datagen_actions(&venv, &mut policies, &mut actions);
        stepped += venv.step(&actions)?.iter().filter(|r| r.active).count();
    }
    let dt = t1.elapsed().as_secs_f64();
    println!(
        "rendered: {stepped} task-steps in {dt:.2} s = {:.0} steps/s ({:.2} ms per batch of {n})",
        stepped as f64 / dt,
        1e3 * dt / steps as f64
    );
    // The same stepping without rendering (state, physics, cost, ground truth).
    let driver = build_driver(&params, &city)?;
    let params = std::sync::Arc::new(params);
    let mut core = TaskCore::new(params.clone(), driver, &city)?;
    let mut pol = DataPolicy::new(DataPolicyParams::default(), &params, 0);
    let mut count = 0usize;
    let t2 = std::time::Instant::now();
    let frame = Frame::new(1, 1);
    let mut ep = 0u64;
    while count < n * steps {
        let s = pol.start(core.initial_state(cars, ep)?, &core);
        core.reset_to(s)?;
        ep += 1;
        loop {
            let u = pol.act(&frame, core.state().context("no state")?);
            count += 1;
            let info = core.step(&u)?;
            let _ = core.ground_truth(&frame);
            if info.done || count >= n * steps {
                break;
            }
        }
    }
    let dt = t2.elapsed().as_secs_f64();
    println!(
        "no render: {count} task-steps in {dt:.3} s = {:.0} steps/s (one thread)",
        count as f64 / dt
    );
    Ok(())
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Episode {
            cars,
            seed,
            policy,
            out,
            config,
            car_speed,
            gif_delay_ms,
            bag,
        } => episode(
            cars,
            seed,
            policy,
            &out,
            config.as_deref(),
            car_speed,
            gif_delay_ms,
            bag.as_deref(),
        ),
        Command::Bench { n, steps, cars } => bench(n, steps, cars),
    }
}
