//! The onboard binary (`crates/vs-cli/src/bin/onboard.rs`) in a short closed loop in
//! the simulator: its actions equal the `fqi` pipeline's rollout of the same episode with
//! the same model and weights (vs_experiment::sim_source::SimSource), with pixel features and with
//! ONNX features (issue 10, item 4).
//!
//! The binary is built by `cargo test` for the workspace (vs-cli's integration tests need its
//! binaries); the ONNX case needs the venv (VSERVO_PYTHON).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use rand::{Rng, SeedableRng};
use vs_dynamics::bilinear::Variant;
use vs_dynamics::bundle::{BundledServo, ServoBundle};
use vs_dynamics::extractor::{FeatureExtractor, PixelFeatures};
use vs_dynamics::model::ModelFile;
use vs_dynamics::servo::{servo_action, BoxMode, Theta};
use vs_dynamics::train::{train_from_dataset, TrainParams};
use vs_dynamics::FeatureDtype;
use vs_experiment::datagen::{dataset_features, generate, DataParams};
use vs_experiment::sim_source::SimSource;
use vs_features::{OnnxFeatures, OnnxOptions};
use vs_fqi::rollout::{PolicySpec, RolloutSource};
use vs_protocol::{CarSet, Episode, Progress};
use vs_sim::task::TaskParams;

/// The onboard binary beside this test binary.
fn onboard_binary() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().and_then(Path::parent).unwrap();
    let p = dir.join(format!("onboard{}", std::env::consts::EXE_SUFFIX));
    assert!(
        p.is_file(),
        "{} not built: run the workspace's tests (cargo test --workspace builds vs-cli's \
         binaries), or cargo build --bin onboard with the same profile",
        p.display()
    );
    p
}

/// A small model on `extractor`'s features (quality is beside the point: equality is).
fn tiny_model(extractor: &mut dyn FeatureExtractor) -> ModelFile {
    let data = DataParams {
        trajectories: 4,
        steps: 8,
        parallel: 4,
        ..DataParams::default()
    };
    let mut ds = generate(&TaskParams::default(), &data, Progress::Hidden).unwrap();
    ds.features =
        Some(dataset_features(&ds, extractor, FeatureDtype::F32, Progress::Hidden).unwrap());
    let train = TrainParams {
        iterations: 60,
        val_fraction: 0.25,
        quiet: true,
        ..TrainParams::default()
    };
    train_from_dataset(&ds, &train, Variant::LocallyConnected, 5)
        .unwrap()
        .0
}

fn theta_for(n_cl: usize) -> Theta {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    Theta {
        w: (0..n_cl).map(|_| rng.random_range(0.1..2.0)).collect(),
        lambda: [0.3, 0.5, 0.4, 0.6],
    }
}

/// The pipeline's actions and costs for `episode`: its rollout with transitions recorded.
/// Action t >= 1 is the servo on the terms the rollout recorded after step t - 1 (what the
/// source acted on); action 0 is known through phi's u_j^2.
struct PipelineRun {
    actions: Vec<Option<[f32; 4]>>,
    u0_squared: [f64; 4],
    costs: Vec<f64>,
}

fn pipeline_run(
    model: &ModelFile,
    extractor: Box<dyn FeatureExtractor>,
    theta: &Theta,
    episode: &Episode,
) -> PipelineRun {
    pipeline_run_windowed(model, extractor, theta, episode, None, None)
}

fn pipeline_run_windowed(
    model: &ModelFile,
    extractor: Box<dyn FeatureExtractor>,
    theta: &Theta,
    episode: &Episode,
    window: Option<vs_dynamics::Window>,
    feedforward: Option<vs_dynamics::Feedforward>,
) -> PipelineRun {
    let mut src = SimSource::new(TaskParams::default(), 1, model, extractor).unwrap();
    src.set_servo(vs_dynamics::ServoSpec {
        mode: BoxMode::Clip,
        window,
        feedforward,
    })
    .unwrap();
    let policy = PolicySpec::Servo {
        theta: theta.clone(),
        mode: BoxMode::Clip,
    };
    let r = src
        .rollouts(&policy, 0.0, 0, std::slice::from_ref(episode), true)
        .unwrap()
        .remove(0);
    let n_cl = src.n_cl();
    let mut actions = vec![None];
    for tr in &r.transitions[..r.transitions.len() - 1] {
        let u = servo_action(&tr.next, &theta.w, &theta.lambda, BoxMode::Clip).unwrap();
        actions.push(Some(u.map(|x| x.clamp(-1.0, 1.0) as f32)));
    }
    let phi0 = &r.transitions[0].phi;
    PipelineRun {
        actions,
        u0_squared: std::array::from_fn(|j| phi0[n_cl + j]),
        costs: r.costs,
    }
}

/// `onboard --servo paper`: the servo the plain pipeline rollouts fly.
const PAPER: &[&str] = &["--servo", "paper"];

struct OnboardRun {
    actions: Vec<[f32; 4]>,
    costs: Vec<f64>,
}

fn onboard_run(
    dir: &Path,
    model: &ModelFile,
    theta: &Theta,
    features: &str,
    extra: &[&str],
    episode: &Episode,
) -> OnboardRun {
    let mp = dir.join("model.safetensors");
    let tp = dir.join("theta.json");
    model.save(&mp).unwrap();
    theta.save(&tp).unwrap();
    let out = dir.join("actions.json");
    let st = Command::new(onboard_binary())
        .arg("--model")
        .arg(&mp)
        .arg("--theta")
        .arg(&tp)
        .args(["--features", features, "--sim", "--quiet"])
        .args([
            "--cars",
            episode.car_set.name(),
            "--seed",
            &episode.seed.to_string(),
        ])
        .args(extra)
        .arg("--actions-out")
        .arg(&out)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&st.stderr).into_owned();
    assert!(st.status.success(), "onboard failed:\n{log}");
    eprintln!("{}", log.trim());
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let actions = doc["actions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| std::array::from_fn(|j| a[j].as_f64().unwrap() as f32))
        .collect();
    let costs = doc["costs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_f64().unwrap())
        .collect();
    OnboardRun { actions, costs }
}

fn assert_same_loop(onboard: &OnboardRun, pipe: &PipelineRun) {
    assert!(
        onboard.actions.len() > 5,
        "a loop of {} steps",
        onboard.actions.len()
    );
    assert_eq!(onboard.actions.len(), pipe.actions.len(), "episode lengths");
    assert_eq!(onboard.costs, pipe.costs, "per-step costs");
    for (t, (a, p)) in onboard.actions.iter().zip(&pipe.actions).enumerate() {
        match p {
            Some(p) => assert_eq!(a, p, "action at step {t}"),
            None => {
                let sq: [f64; 4] = std::array::from_fn(|j| (a[j] as f64) * (a[j] as f64));
                assert_eq!(sq, pipe.u0_squared, "first action (through phi)");
            }
        }
    }
    // Not a trivial loop: the servo acts.
    assert!(onboard
        .actions
        .iter()
        .any(|a| a.iter().any(|v| v.abs() > 1e-3)));
}

#[test]
fn onboard_pixel_loop_equals_the_pipeline_rollout() {
    let dir = std::env::temp_dir().join(format!("vservo-onboard-px-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = tiny_model(&mut PixelFeatures);
    let theta = theta_for(model.dynamics.n_cl());
    for episode in [
        Episode::new(CarSet::Train, 1_000_003),
        Episode::new(CarSet::Novel, 1_000_004),
    ] {
        let pipe = pipeline_run(&model, Box::new(PixelFeatures), &theta, &episode);
        let onboard = onboard_run(&dir, &model, &theta, "pixels", PAPER, &episode);
        assert_same_loop(&onboard, &pipe);
    }
    // A model of other features is refused before the loop starts.
    let mut other = model.clone();
    other.feature_kind = "efficientnet-lite0:block3".into();
    let mp = dir.join("other.safetensors");
    other.save(&mp).unwrap();
    theta.save(dir.join("t.json")).unwrap();
    let st = Command::new(onboard_binary())
        .arg("--model")
        .arg(&mp)
        .arg("--theta")
        .arg(dir.join("t.json"))
        .args(["--features", "pixels", "--sim"])
        .output()
        .unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        err.contains("efficientnet-lite0:block3") && err.contains("pixels"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `dir/servo.json` for a pixel model `model.safetensors`, serving FQI from `servos`.
fn save_pixel_bundle(dir: &Path, servos: &BTreeMap<String, BundledServo>) {
    ServoBundle::new(
        "model.safetensors".into(),
        "pixels",
        "pixels",
        "fqi",
        servos.clone(),
    )
    .unwrap()
    .save(dir)
    .unwrap();
}

/// `onboard --run DIR` on the benchmark episode of train-car seed 1,000,005: its actions.
fn onboard_run_dir(dir: &Path) -> Vec<[f32; 4]> {
    let out = dir.join("actions-run.json");
    let st = Command::new(onboard_binary())
        .arg("--run")
        .arg(dir)
        .args(["--sim", "--quiet", "--cars", "train", "--seed", "1000005"])
        .arg("--actions-out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "onboard --run failed:\n{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    doc["actions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| std::array::from_fn(|j| a[j].as_f64().unwrap() as f32))
        .collect()
}

#[test]
fn onboard_loads_its_servo_from_a_run_directory() {
    let dir = std::env::temp_dir().join(format!("vservo-onboard-run-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = tiny_model(&mut PixelFeatures);
    let theta = theta_for(model.dynamics.n_cl());
    let episode = Episode::new(CarSet::Train, 1_000_005);
    // onboard_run writes model.safetensors and theta.json into `dir`: the bundle names them.
    let by_files = onboard_run(&dir, &model, &theta, "pixels", PAPER, &episode);
    let mut servos = BTreeMap::new();
    servos.insert(
        "fqi".to_string(),
        BundledServo {
            theta: Some("theta.json".into()),
            servo: vs_dynamics::ServoSpec::paper(),
        },
    );
    save_pixel_bundle(&dir, &servos);
    let actions = onboard_run_dir(&dir);
    assert_eq!(
        actions, by_files.actions,
        "--run DIR acts as --model/--theta"
    );
    // A method the run did not evaluate is an error naming what it did.
    let st = Command::new(onboard_binary())
        .arg("--run")
        .arg(&dir)
        .args(["--method", "cem", "--sim"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && err.contains("fqi"), "{err}");

    // A windowed servo: `--servo window=SIGMA` flies the pipeline's windowed rollout, and a
    // bundle that records the window gives the same loop through `--run`.
    let window = vs_dynamics::Window::centered(0.125).unwrap();
    let pipe = pipeline_run_windowed(
        &model,
        Box::new(PixelFeatures),
        &theta,
        &episode,
        Some(window),
        None,
    );
    let windowed = onboard_run(
        &dir,
        &model,
        &theta,
        "pixels",
        &["--servo", "window=0.125"],
        &episode,
    );
    assert_same_loop(&windowed, &pipe);
    assert_ne!(
        windowed.actions, by_files.actions,
        "the window changed nothing"
    );
    servos.get_mut("fqi").unwrap().servo.window = Some(window);
    save_pixel_bundle(&dir, &servos);
    let actions = onboard_run_dir(&dir);
    assert_eq!(actions, windowed.actions, "--run reads the bundle's window");
    // The feedforward of the prediction residual likewise: `--servo` with it flies the
    // pipeline's rollout (the servo predicts from the action it applied), and `--run` reads
    // it from the bundle.
    let ff = vs_dynamics::Feedforward::from_rate(0.2).unwrap();
    let pipe = pipeline_run_windowed(
        &model,
        Box::new(PixelFeatures),
        &theta,
        &episode,
        Some(window),
        ff,
    );
    let fed = onboard_run(
        &dir,
        &model,
        &theta,
        "pixels",
        &["--servo", "mode=clip,window=0.125,feedforward=0.2"],
        &episode,
    );
    assert_same_loop(&fed, &pipe);
    // Without --servo, --model flies the base config's servo (the main job's).
    let default = onboard_run(&dir, &model, &theta, "pixels", &[], &episode);
    let main_job = vs_experiment::config::main_job_servo().to_string();
    let main = onboard_run(
        &dir,
        &model,
        &theta,
        "pixels",
        &["--servo", &main_job],
        &episode,
    );
    assert_eq!(default.actions, main.actions, "--model's default servo");
    assert_ne!(
        default.actions, by_files.actions,
        "--model's default is not the paper's servo"
    );
    assert_ne!(
        fed.actions, windowed.actions,
        "the feedforward changed nothing"
    );
    servos.get_mut("fqi").unwrap().servo.feedforward = ff;
    save_pixel_bundle(&dir, &servos);
    assert_eq!(
        onboard_run_dir(&dir),
        fed.actions,
        "--run reads the bundle's feedforward"
    );
    // The servo is the bundle's with --run, a bad one is refused saying what is wrong, and
    // the flags of the earlier format say where they went.
    let run = dir.to_str().unwrap();
    for (args, want) in [
        (
            vec!["--run", run, "--servo", "window=0.1", "--sim"],
            "--servo",
        ),
        (
            vec![
                "--model",
                "m",
                "--theta",
                "t",
                "--servo",
                "window=-1",
                "--sim",
            ],
            "sigma",
        ),
        (
            vec![
                "--model",
                "m",
                "--theta",
                "t",
                "--servo",
                "feedforward=2",
                "--sim",
            ],
            "rate",
        ),
        (
            vec![
                "--model", "m", "--theta", "t", "--servo", "mode=box", "--sim",
            ],
            "\"exact\"",
        ),
        (
            vec!["--model", "m", "--theta", "t", "--window", "0.1", "--sim"],
            "--servo window=",
        ),
        (
            vec!["--model", "m", "--theta", "t", "--mode", "exact", "--sim"],
            "--servo mode=",
        ),
    ] {
        let st = Command::new(onboard_binary()).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&st.stderr);
        assert!(
            !st.status.success() && err.contains(want),
            "{args:?}: {err}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
#[ignore = "needs VSERVO_PYTHON with torch"]
fn needs_torch_onboard_onnx_loop_equals_the_pipeline_rollout() {
    let py = common::python();
    let ex = common::exports(&py);
    let dir = ex.dir.join("onboard");
    std::fs::create_dir_all(&dir).unwrap();
    let open = || OnnxFeatures::open(&ex.nhwc, &OnnxOptions::default()).unwrap();
    let mut f = open();
    let backend = f.backend().name();
    let model = tiny_model(&mut f);
    assert_eq!(model.feature_kind, common::SPEC);
    let theta = theta_for(model.dynamics.n_cl());
    let episode = Episode::new(CarSet::Train, 1_000_005);
    let pipe = pipeline_run(&model, Box::new(open()), &theta, &episode);
    let onboard = onboard_run(
        &dir,
        &model,
        &theta,
        &ex.nhwc.display().to_string(),
        &["--backend", backend, "--servo", "paper"],
        &episode,
    );
    assert_same_loop(&onboard, &pipe);
}
