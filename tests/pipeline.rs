//! End to end across the crates: simulator data -> pixel dynamics -> servo rollouts -> FQI
//! and evaluation, on a small setting.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

use vs_dynamics::bilinear::Variant;
use vs_dynamics::dataset::DynamicsDataset;
use vs_dynamics::extractor::{FeatureExtractor, PixelFeatures};
use vs_dynamics::features::FeatureMaps;
use vs_dynamics::model::ModelFile;
use vs_dynamics::servo::{BoxMode, Theta};
use vs_dynamics::train::{train_from_dataset, TrainParams, TrainReport};
use vs_experiment::datagen::{generate, DataParams};
use vs_experiment::sim_source::SimSource;
use vs_fqi::fqi::{Fqi, FqiParams};
use vs_fqi::rollout::{evaluate, PolicySpec, RolloutSource};
use vs_protocol::{Episode, Progress, Seeds};
use vs_sim::cars::CarSet;
use vs_sim::task::TaskParams;

struct Trained {
    ds: DynamicsDataset,
    model: ModelFile,
    report: TrainReport,
}

/// A small data set (16 trajectories x 40 steps) and a pixel model trained on it, shared.
fn trained() -> &'static Trained {
    static T: OnceLock<Trained> = OnceLock::new();
    T.get_or_init(|| {
        let data = DataParams {
            trajectories: 16,
            steps: 40,
            parallel: 8,
            ..DataParams::default()
        };
        let ds =
            generate(&TaskParams::default(), &data, Progress::Hidden).expect("data generation");
        let train = TrainParams {
            iterations: 1500,
            val_fraction: 0.25,
            quiet: true,
            ..TrainParams::default()
        };
        let (model, report) =
            train_from_dataset(&ds, &train, Variant::LocallyConnected, 5).expect("training");
        Trained { ds, model, report }
    })
}

#[test]
fn generated_data_has_full_trajectories_of_train_cars() {
    let t = trained();
    assert_eq!(t.ds.n_traj, 16);
    assert_eq!(t.ds.horizon, 40);
    assert_eq!(t.ds.images.len(), 16 * 41 * 128 * 128 * 3);
    let train = vs_sim::cars::models_in(CarSet::Train);
    assert!(t
        .ds
        .car_models
        .iter()
        .all(|m| train.contains(&(*m as usize))));
    // The data policy moves the camera: consecutive images differ, actions are not all zero.
    assert!(t.ds.actions.iter().any(|a| a.abs() > 0.1));
    assert_ne!(t.ds.image(0, 0), t.ds.image(0, 40));
    // Features of every frame through the extractor seam, in frame order.
    assert!(t.ds.features.is_none(), "generation stores images only");
    let f = vs_experiment::datagen::dataset_features(
        &t.ds,
        &mut PixelFeatures,
        vs_dynamics::FeatureDtype::F32,
        Progress::Hidden,
    )
    .unwrap();
    assert_eq!(
        (f.kind.as_str(), f.channels, f.height, f.width),
        ("pixels", 3, 32, 32)
    );
    assert_eq!(f.data.len(), 16 * 41 * 3 * 32 * 32);
    let direct = vs_dynamics::features::pixel_features(t.ds.image(3, 7), 128, 128).unwrap();
    assert_eq!(f.frame(3 * 41 + 7), direct);
}

#[test]
fn pixel_dynamics_beat_the_no_change_baseline_on_simulated_data() {
    let r = &trained().report;
    let (val, base) = (r.val_loss.unwrap(), r.val_baseline_loss.unwrap());
    assert!(
        val < 0.9 * base,
        "validation loss {val} is not clearly below the no-change baseline {base}"
    );
}

#[test]
fn model_file_round_trips_through_disk() {
    let t = trained();
    let dir = std::env::temp_dir().join(format!("vservo-pipeline-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("model.safetensors");
    t.model.save(&p).unwrap();
    assert_eq!(ModelFile::load(&p).unwrap(), t.model);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn evaluation_is_deterministic_and_shares_initial_states_across_car_sets() {
    let t = trained();
    let mut src =
        SimSource::new(TaskParams::default(), 4, &t.model, Box::new(PixelFeatures)).unwrap();
    let servo = PolicySpec::Servo {
        theta: Theta::ones(src.n_cl()),
        mode: BoxMode::Clip,
    };
    let eps: Vec<Episode> = Seeds::test(vs_protocol::CarSet::Train)
        .into_iter()
        .take(5)
        .collect();
    let a = evaluate(&mut src, &servo, &eps).unwrap();
    let b = evaluate(&mut src, &servo, &eps).unwrap();
    assert_eq!(a, b, "same seeds must give the same costs");
    // Same seeds, the other car set: same initial car and quad poses, a novel car model.
    let env = src.env();
    for ep in &eps {
        let s_train = env.initial_state(CarSet::Train, ep.seed).unwrap();
        let s_novel = env.initial_state(CarSet::Novel, ep.seed).unwrap();
        assert_eq!(s_train.car.position, s_novel.car.position);
        assert_eq!(s_train.quad, s_novel.quad);
        assert!(vs_sim::cars::models_in(CarSet::Novel).contains(&s_novel.car_model));
    }
    // The zero-action policy ignores the image, so its cost differs from the servo's.
    let z = evaluate(&mut src, &PolicySpec::Zero, &eps).unwrap();
    assert_ne!(z.costs, a.costs);
}

/// Pixel features that count the frames they were asked for.
struct Counting(Arc<AtomicUsize>);

impl FeatureExtractor for Counting {
    fn kind(&self) -> &str {
        PixelFeatures.kind()
    }
    fn channels(&self) -> usize {
        PixelFeatures.channels()
    }
    fn extract_frames(
        &mut self,
        frames: vs_dynamics::Frames<'_>,
        out: &mut [FeatureMaps],
    ) -> vs_dynamics::Result<()> {
        self.0.fetch_add(frames.images.len(), Ordering::Relaxed);
        PixelFeatures.extract_frames(frames, out)
    }
}

#[test]
fn zero_action_rollouts_extract_no_features_unless_recorded() {
    let t = trained();
    let frames = Arc::new(AtomicUsize::new(0));
    let mut src = SimSource::new(
        TaskParams::default(),
        4,
        &t.model,
        Box::new(Counting(frames.clone())),
    )
    .unwrap();
    let eps: Vec<Episode> = Seeds::test(vs_protocol::CarSet::Train)
        .into_iter()
        .take(3)
        .collect();
    let z = evaluate(&mut src, &PolicySpec::Zero, &eps).unwrap();
    assert_eq!(frames.load(Ordering::Relaxed), 0);
    // The same costs as through a source whose features are computed.
    let mut plain =
        SimSource::new(TaskParams::default(), 4, &t.model, Box::new(PixelFeatures)).unwrap();
    let servo = PolicySpec::Servo {
        theta: Theta::ones(plain.n_cl()),
        mode: BoxMode::Clip,
    };
    evaluate(&mut plain, &servo, &eps).unwrap();
    assert_eq!(evaluate(&mut plain, &PolicySpec::Zero, &eps).unwrap(), z);
    // Recorded zero-action transitions carry the servo terms, so their features are computed.
    let r = src.rollouts(&PolicySpec::Zero, 0.0, 0, &eps, true).unwrap();
    let steps: usize = r.iter().map(|r| r.transitions.len()).sum();
    assert_eq!(frames.load(Ordering::Relaxed), 2 * eps.len() + steps);
    assert_eq!(r.iter().map(|r| r.total_cost).collect::<Vec<_>>(), z.costs);
}

#[test]
fn fqi_on_simulator_rollouts_learns_from_its_own_rollouts_and_returns_what_it_validated() {
    let t = trained();
    let mut src =
        SimSource::new(TaskParams::default(), 4, &t.model, Box::new(PixelFeatures)).unwrap();
    let params = FqiParams {
        sampling_iters: 1,
        rollouts_per_iter: 3,
        fqi_iters: 2,
        ..FqiParams::default()
    };
    let train = Seeds::training_schedule(0, 1, 3).unwrap();
    let val: Vec<Episode> = Seeds::validation().into_iter().take(3).collect();
    let theta0 = Theta::ones(src.n_cl());
    let r = Fqi::run(&mut src, &params, &theta0, &train, &val, Progress::Hidden).unwrap();
    assert_eq!(
        r.history.len(),
        2,
        "one validation before the sampling iteration and one after"
    );
    let servo = |theta: &Theta| PolicySpec::Servo {
        theta: theta.clone(),
        mode: params.mode,
    };
    // Record 0 is theta0 with its own validation (rerun independently: same costs).
    assert_eq!(r.history[0].theta, theta0);
    assert_eq!(
        r.history[0].validation,
        Some(evaluate(&mut src, &servo(&theta0), &val).unwrap())
    );
    // FQI learned from exactly the transitions of theta0's noisy rollouts with the
    // iteration's noise seed.
    let noisy = src
        .rollouts(
            &servo(&theta0),
            params.noise_std,
            params.noise_seed,
            &train[0],
            true,
        )
        .unwrap();
    let n: usize = noisy.iter().map(|r| r.transitions.len()).sum();
    assert_eq!(r.history[0].n_samples, n);
    let mean_cost = noisy.iter().map(|r| r.total_cost).sum::<f64>() / 3.0;
    assert_eq!(r.history[0].train_mean_cost, Some(mean_cost));
    assert!(r.history[0]
        .fqi
        .iter()
        .all(|s| s.qp.status.is_solved() && s.alpha >= 0.0));
    // It moved theta, and record 1 holds that theta with its own validation.
    let learned = &r.history[1].theta;
    assert_ne!(learned, &theta0, "FQI left theta unchanged");
    assert_eq!(
        r.history[1].validation,
        Some(evaluate(&mut src, &servo(learned), &val).unwrap())
    );
    // The returned theta is the validated one with the lower cost (the first on a tie).
    let cost = |i: usize| r.history[i].validation.as_ref().unwrap().mean;
    let best = usize::from(cost(1) < cost(0));
    assert_eq!(r.best_index, best);
    assert_eq!(&r.best_theta, &r.history[best].theta);
    assert_eq!(r.best_validation_cost, cost(best));
}

#[test]
fn a_corrupt_model_is_an_error_on_the_evaluation_path_not_a_zero_action() {
    // A NaN bias (as a corrupted file would hold, were it not rejected at load) makes the
    // servo's system NaN: evaluation must fail, not score the run as the zero-action policy.
    let t = trained();
    let mut bad = t.model.clone();
    bad.dynamics.levels[0].b[0] = f32::NAN;
    let servo = PolicySpec::Servo {
        theta: Theta::ones(bad.dynamics.n_cl()),
        mode: BoxMode::Clip,
    };
    let eps: Vec<Episode> = Seeds::test(vs_protocol::CarSet::Train)
        .into_iter()
        .take(1)
        .collect();
    let result = SimSource::new(TaskParams::default(), 1, &bad, Box::new(PixelFeatures))
        .and_then(|mut src| evaluate(&mut src, &servo, &eps));
    let e = result.expect_err("a NaN model was evaluated");
    assert!(e.to_string().contains("NaN"), "{e}");
}

/// The one sweep engine, sequentially (`fqi sweep GRID`): each cell runs once into
/// `OUT/cells/<cell>`, the merged tables name every (cell, method), and a second sweep reuses
/// the finished cells instead of running them again.
#[test]
fn a_grid_sweep_runs_each_cell_once_and_then_reuses_it() {
    use vs_experiment::config::RunConfig;
    use vs_experiment::sweep::{run_grid, Grid, CELLS};
    let grid = Grid::from_toml(
        r#"
[base]
parallel = 4
strips = 0
n_test = 2
task = { horizon = 20 }
data = { trajectories = 6, steps = 10, parallel = 4 }
train = { iterations = 150 }
fqi = { sampling_iters = 1, rollouts_per_iter = 2, fqi_iters = 2 }

[grid]
methods = [["zero", "unweighted"], ["fqi"]]
"#,
        "tiny",
        None,
    )
    .unwrap();
    let dir = std::env::temp_dir().join(format!("vservo-sweep-{}", std::process::id()));
    let (out, cache) = (dir.join("out"), dir.join("cache"));
    let base = RunConfig::paper();
    let res = run_grid(&grid, &base, &out, &cache, Some(1e6), Progress::Hidden).unwrap();
    assert_eq!(res.cells.len(), 2);
    assert_eq!(
        res.runs[1].config.methods,
        vec![vs_experiment::config::Method::Fqi]
    );
    assert!(res.validation_pick.is_some() && res.budget_pick == res.validation_pick);
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(
        md.contains("FQI (ours)") && md.contains("unweighted servo"),
        "{md}"
    );
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 3, "{csv}");
    let stamp = |c: &vs_experiment::sweep::Cell| {
        std::fs::metadata(out.join(CELLS).join(&c.name).join("results.json"))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before: Vec<_> = grid.cells.iter().map(stamp).collect();
    // Reuse looks at what the run computes, not at whether it printed progress (`fqi sweep
    // --quiet` and Ray's cells differ there), nor at anything else being equal by chance.
    let cell_dir = out.join(CELLS).join(&grid.cells[0].name);
    let mut cfg = grid.cells[0].config(&base).unwrap();
    cfg.train.quiet = !cfg.train.quiet;
    assert!(vs_experiment::sweep::finished_run(&cell_dir, &cfg).is_some());
    cfg.n_test = 1;
    assert!(vs_experiment::sweep::finished_run(&cell_dir, &cfg).is_none());
    let again = run_grid(&grid, &base, &out, &cache, None, Progress::Hidden).unwrap();
    assert_eq!(grid.cells.iter().map(stamp).collect::<Vec<_>>(), before);
    let json = |r: &vs_experiment::pipeline::RunResults| serde_json::to_value(r).unwrap();
    assert_eq!(json(&again.runs[0]), json(&res.runs[0]));
    std::fs::remove_dir_all(&dir).ok();
}

/// A round of data aggregation (`aggregate.trajectories`): the servo's kept trajectories are
/// the simulator's own (replayed open-loop from their seeds, the recorded actions give the
/// recorded frames, bitwise), and a run with it acts on a model trained on both data sets,
/// cached apart from the first model and named in the run's servo bundle.
#[test]
fn aggregation_appends_the_servos_own_trajectories_and_the_run_acts_on_the_model_of_both() {
    use vs_experiment::aggregate::{aggregated_model_path, servo_dataset};
    use vs_experiment::config::{Method, RunConfig};
    use vs_sim::vec_env::VecCarFollowing;
    let t = trained();
    let mut cfg = RunConfig::paper();
    cfg.parallel = 4;
    cfg.data.steps = t.ds.horizon;
    cfg.aggregate.trajectories = 4;
    let (ds, _) = servo_dataset(&cfg, &t.model, Box::new(PixelFeatures), Progress::Hidden).unwrap();
    let seeds: Vec<u64> = ds.metadata["seeds"]
        .split(',')
        .map(|s| s.parse().unwrap())
        .collect();
    let discarded: usize = ds.metadata["discarded_episodes"].parse().unwrap();
    assert!(
        ds.n_traj >= 1,
        "no servo episode lasted {} steps",
        ds.horizon
    );
    assert_eq!((seeds.len(), ds.n_traj + discarded), (ds.n_traj, 4));
    assert_eq!(ds.horizon, t.ds.horizon);
    let mut moved = false;
    for (k, &seed) in seeds.iter().enumerate() {
        let mut env = VecCarFollowing::new(cfg.task.clone(), 1).unwrap();
        env.reset(&[(CarSet::Train, seed)]).unwrap();
        assert!(
            env.observation(0).rgb == ds.image(k, 0),
            "trajectory {k}: first frame"
        );
        for s in 0..ds.horizon {
            let u = ds.action(k, s);
            moved |= u.iter().any(|&x| x != 0.0);
            env.step(&[u]).unwrap();
            assert!(
                env.observation(0).rgb == ds.image(k, s + 1),
                "trajectory {k}: frame {} is not the one its action gives",
                s + 1
            );
        }
    }
    assert!(moved, "the servo never acted");

    // The whole run.
    let mut cfg: RunConfig = vs_experiment::config::overlay(
        &RunConfig::paper(),
        serde_json::json!({
            "parallel": 4, "strips": 0, "n_test": 2, "methods": ["unweighted"],
            "task": { "horizon": 20 },
            "data": { "trajectories": 6, "steps": 10, "parallel": 4 },
            "train": { "iterations": 150 },
            "aggregate": { "trajectories": 4 },
        }),
    )
    .unwrap();
    cfg.methods = vec![Method::Unweighted];
    let dir = std::env::temp_dir().join(format!("vservo-aggregate-{}", std::process::id()));
    let (out, cache) = (dir.join("out"), dir.join("cache"));
    let res = vs_experiment::pipeline::run(&cfg, &out, &cache, Progress::Hidden).unwrap();
    let names: Vec<&str> = res.stages.iter().map(|s| s.name.as_str()).collect();
    assert!(
        names.contains(&"aggregation: dynamics training"),
        "{names:?}"
    );
    let bundle = vs_dynamics::bundle::ServoBundle::load(&out).unwrap();
    let first = vs_experiment::artifacts::cache_paths(&cfg, "", &cache)
        .unwrap()
        .model;
    let agg = aggregated_model_path(&cfg, &first).unwrap();
    let bundled = if bundle.model.is_absolute() {
        bundle.model.clone()
    } else {
        out.join(&bundle.model)
    };
    assert_eq!(
        std::fs::canonicalize(&bundled).unwrap(),
        std::fs::canonicalize(&agg).unwrap()
    );
    let (m0, m1) = (
        ModelFile::load(&first).unwrap(),
        ModelFile::load(&agg).unwrap(),
    );
    assert_ne!(
        m0.dynamics, m1.dynamics,
        "the second training changed nothing"
    );
    assert!(res.train_report.is_some(), "the aggregated model's report");
    // A second run reuses the aggregated model.
    let again =
        vs_experiment::pipeline::run(&cfg, &dir.join("out2"), &cache, Progress::Hidden).unwrap();
    let names: Vec<&str> = again.stages.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"aggregated model (cached)"), "{names:?}");
    assert_eq!(again.results[0].train_cars, res.results[0].train_cars);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_model_derived_fqi_start_is_the_models_held_out_fit_and_the_first_theta_fqi_validates() {
    use vs_dynamics::quality::{channel_fit, ChannelFit};
    use vs_dynamics::train::dataset_transitions;
    use vs_experiment::config::RunConfig;
    use vs_fqi::fqi::ThetaInit;
    let cfg: RunConfig = vs_experiment::config::overlay(
        &RunConfig::paper(),
        serde_json::json!({
            "parallel": 4, "strips": 0, "n_test": 2, "methods": ["fqi"],
            "task": { "horizon": 20 },
            "data": { "trajectories": 6, "steps": 10, "parallel": 4 },
            "train": { "iterations": 150, "val_fraction": 0.34 },
            "fqi": { "init": "InverseAction", "sampling_iters": 1, "rollouts_per_iter": 2,
                     "validation_episodes": 3 },
        }),
    )
    .unwrap();
    let dir = std::env::temp_dir().join(format!("vservo-init-{}", std::process::id()));
    let (out, cache) = (dir.join("out"), dir.join("cache"));
    let res = vs_experiment::pipeline::run(&cfg, &out, &cache, Progress::Hidden).unwrap();
    let names: Vec<&str> = res.stages.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"per-term model fit"), "{names:?}");
    // The recorded fit is the model's on the trajectories its training held out ...
    let recorded: Vec<ChannelFit> =
        serde_json::from_str(&std::fs::read_to_string(out.join("model-fit.json")).unwrap())
            .unwrap();
    let paths = vs_experiment::artifacts::cache_paths(&cfg, "", &cache).unwrap();
    let model = ModelFile::load(&paths.model).unwrap();
    let mut ds = DynamicsDataset::load(&paths.data).unwrap();
    ds.features = Some(vs_dynamics::dataset::DatasetFeatures::load(&paths.features).unwrap());
    let set = dataset_transitions(&ds, &cfg.train, model.standardizer.clone()).unwrap();
    assert_eq!(
        set.split.val.len(),
        2 * 10,
        "two of six trajectories held out"
    );
    let want = channel_fit(&model.dynamics, &set.data, &set.split.val).unwrap();
    assert_eq!(recorded, want);
    // ... and FQI's first rollouts and first validation used the start it gives.
    let start = ThetaInit::InverseAction
        .theta(model.dynamics.n_cl(), &want)
        .unwrap();
    assert_ne!(start, Theta::ones(model.dynamics.n_cl()));
    let history = res.results[0].fqi_history.as_ref().unwrap();
    assert_eq!(history[0].theta, start);
    // The selection validated both candidates on the run's 3 episodes, and counts them.
    assert!(history
        .iter()
        .all(|h| h.validation.as_ref().unwrap().costs.len() == 3));
    assert_eq!(res.results[0].selection_trajectories, 2 * 3);
    assert_eq!(res.results[0].training_trajectories, 2);
    // Learning on the validation rollouts flies no training trajectories of its own.
    let mut lov = cfg.clone();
    lov.fqi.selection.learn_on_validation = true;
    lov.fqi.noise_std = 0.0;
    lov.fqi.rollouts_per_iter = 3;
    let r = vs_experiment::pipeline::run(&lov, &dir.join("lov"), &cache, Progress::Hidden).unwrap();
    let (m, h) = (&r.results[0], r.results[0].fqi_history.as_ref().unwrap());
    assert_eq!(
        (m.training_trajectories, m.selection_trajectories),
        (0, 2 * 3)
    );
    assert_eq!(
        h[0].train_mean_cost,
        Some(h[0].validation.as_ref().unwrap().mean)
    );
    // A model-derived start with aggregation is a config error, not a silent mismatch.
    let mut agg = cfg.clone();
    agg.aggregate.trajectories = 4;
    let e = agg.validate().unwrap_err();
    assert_eq!(e.key, "fqi.init");
    // So is a fixed support from theta = 1, which weights every term (a no-op otherwise).
    let mut ones = cfg.clone();
    ones.fqi.start.init = ThetaInit::Ones;
    ones.fqi.start.fixed_support = true;
    assert_eq!(ones.validate().unwrap_err().key, "fqi.fixed_support");
    ones.fqi.start.init = ThetaInit::LowAction;
    ones.validate().unwrap();
    // No validation episodes would leave nothing to select on.
    ones.fqi.selection.validation_episodes = 0;
    assert_eq!(ones.validate().unwrap_err().key, "fqi.validation_episodes");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_windowed_run_flies_its_servos_under_the_window_and_bundles_it() {
    use vs_experiment::config::RunConfig;
    let base: RunConfig = vs_experiment::config::overlay(
        &RunConfig::paper(),
        serde_json::json!({
            "parallel": 4, "strips": 0, "n_test": 3, "methods": ["unweighted"],
            "task": { "horizon": 20 },
            "data": { "trajectories": 6, "steps": 10, "parallel": 4 },
            "train": { "iterations": 150 },
        }),
    )
    .unwrap();
    let windowed: RunConfig =
        vs_experiment::config::overlay(&base, serde_json::json!({ "servo": { "window": 0.125 } }))
            .unwrap();
    let dir = std::env::temp_dir().join(format!("vservo-window-{}", std::process::id()));
    let cache = dir.join("cache");
    let (plain_out, win_out) = (dir.join("plain"), dir.join("window"));
    let plain = vs_experiment::pipeline::run(&base, &plain_out, &cache, Progress::Hidden).unwrap();
    let win = vs_experiment::pipeline::run(&windowed, &win_out, &cache, Progress::Hidden).unwrap();
    // The window is the servo's, not the model's: the second run reuses the first's model.
    let names: Vec<&str> = win.stages.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"dynamics model (cached)"), "{names:?}");
    assert_ne!(
        plain.results[0].train_cars, win.results[0].train_cars,
        "the window changed no test trajectory"
    );
    let servo_window = |out: &std::path::Path| {
        vs_dynamics::bundle::ServoBundle::load(out).unwrap().servos["unweighted"]
            .servo
            .window
    };
    assert_eq!(servo_window(&plain_out), None);
    let want = vs_dynamics::Window::centered(0.125).unwrap();
    assert_eq!(servo_window(&win_out), Some(want));
    let loaded = vs_dynamics::ServoPolicy::load(&win_out, None).unwrap();
    assert_eq!(loaded.spec().window, Some(want));
    // The feedforward likewise: the servo's, in the bundle, the model reused.
    let fed: RunConfig = vs_experiment::config::overlay(
        &windowed,
        serde_json::json!({ "servo": { "feedforward": 0.2 } }),
    )
    .unwrap();
    let ff_out = dir.join("feedforward");
    let ff = vs_experiment::pipeline::run(&fed, &ff_out, &cache, Progress::Hidden).unwrap();
    let names: Vec<&str> = ff.stages.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"dynamics model (cached)"), "{names:?}");
    assert_ne!(
        win.results[0].train_cars, ff.results[0].train_cars,
        "the feedforward changed no test trajectory"
    );
    let bundled = &vs_dynamics::bundle::ServoBundle::load(&ff_out)
        .unwrap()
        .servos["unweighted"];
    let want_ff = vs_dynamics::Feedforward::from_rate(0.2).unwrap();
    assert_eq!(
        (bundled.servo.window, bundled.servo.feedforward),
        (Some(want), want_ff)
    );
    assert_eq!(
        vs_dynamics::bundle::ServoBundle::load(&win_out)
            .unwrap()
            .servos["unweighted"]
            .servo
            .feedforward,
        None
    );
    assert_eq!(
        vs_dynamics::ServoPolicy::load(&ff_out, None)
            .unwrap()
            .spec()
            .feedforward,
        want_ff
    );
    // An out-of-range window is a config error naming the key, before any work.
    let bad: RunConfig =
        vs_experiment::config::overlay(&base, serde_json::json!({ "servo": { "window": -0.5 } }))
            .unwrap();
    let e = format!(
        "{:#}",
        vs_experiment::pipeline::run(&bad, &dir.join("bad"), &cache, Progress::Hidden).unwrap_err()
    );
    assert!(e.contains("servo.window"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A start from the model's per-term fit on its held-out trajectories (the main job's until
/// the feedforward): a run without FQI needs none (a data set too small to hold any out still
/// runs), and a run with FQI on such a data set is told why it cannot start.
#[test]
fn a_run_fits_the_fqi_start_only_when_fqi_runs() {
    use vs_experiment::config::RunConfig;
    let cfg: RunConfig = vs_experiment::config::overlay(
        &RunConfig::default(),
        serde_json::json!({
            "features": "pixels", "parallel": 4, "strips": 0, "n_test": 2,
            "methods": ["zero", "unweighted"], "task": { "horizon": 12 },
            "data": { "trajectories": 4, "steps": 8, "parallel": 4 },
            "train": { "iterations": 30 },
            "fqi": { "init": "LowAction", "fixed_support": true },
        }),
    )
    .unwrap();
    let dir = std::env::temp_dir().join(format!("vservo-mainfit-{}", std::process::id()));
    let cache = dir.join("cache");
    let res = vs_experiment::pipeline::run(&cfg, &dir.join("a"), &cache, Progress::Hidden).unwrap();
    let names: Vec<&str> = res.stages.iter().map(|s| s.name.as_str()).collect();
    assert!(!names.contains(&"per-term model fit"), "{names:?}");
    let with_fqi: RunConfig = vs_experiment::config::overlay(
        &cfg,
        serde_json::json!({ "methods": ["fqi"], "train": { "val_fraction": 0.0 } }),
    )
    .unwrap();
    let e = format!(
        "{:#}",
        vs_experiment::pipeline::run(&with_fqi, &dir.join("b"), &cache, Progress::Hidden)
            .unwrap_err()
    );
    assert!(
        e.contains("fqi.init") && e.contains("holds out none"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The action-weight search as a method of a run: it flies at most its budget (counted as
/// selection), its theta is theta = 1's w with the lambda it kept, its test evaluation is that
/// theta's, and the run's servo bundle serves it.
#[test]
fn a_run_learns_lambda_by_search_within_its_budget_and_serves_it() {
    use vs_experiment::config::{Method, RunConfig};
    let cfg: RunConfig = vs_experiment::config::overlay(
        &RunConfig::paper(),
        serde_json::json!({
            "features": "pixels", "parallel": 4, "strips": 0, "n_test": 2,
            "methods": ["unweighted", "lambda-search"], "task": { "horizon": 15 },
            "data": { "trajectories": 6, "steps": 10, "parallel": 4 },
            "train": { "iterations": 150 },
            "lambda_search": { "episodes": 2, "budget": 10, "score": "mean" },
        }),
    )
    .unwrap();
    let dir = std::env::temp_dir().join(format!("vservo-search-{}", std::process::id()));
    let res =
        vs_experiment::pipeline::run(&cfg, &dir.join("run"), &dir.join("cache"), Progress::Hidden)
            .unwrap();
    let m = &res.results[1];
    assert_eq!(m.method, Method::LambdaSearch);
    assert_eq!(
        m.training_trajectories, 0,
        "the search flies no training trajectories"
    );
    // 5 candidates of 2 episodes fit the budget, fewer than one sweep needs: all are flown.
    assert_eq!(m.selection_trajectories, 10);
    let theta = m.theta.clone().unwrap();
    assert!(theta.w.iter().all(|&w| w == 1.0));
    let bundle = vs_dynamics::bundle::ServoBundle::load(dir.join("run")).unwrap();
    assert_eq!(bundle.serve, "lambda-search");
    let saved = Theta::load(dir.join("run").join("theta-lambda-search.json")).unwrap();
    assert_eq!(saved, theta);
    // Its curve holds the moves it kept, the first being the start (theta = 1).
    assert_eq!(m.curve[0].trajectories, 2);
    if theta.lambda == [1.0; 4] {
        assert_eq!(m.train_cars, res.results[0].train_cars);
    }
    std::fs::remove_dir_all(&dir).ok();
}
