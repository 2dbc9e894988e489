//! The unit tests of `validate` (src/validate.rs), through its public interface.

use std::ops::RangeInclusive;
use vs_dynamics::bilinear::Variant;
use vs_experiment::config::Method;
use vs_experiment::config::RunConfig;
use vs_experiment::validate::*;
use vs_fqi::fqi::ThetaInit;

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
    let off = RunConfig::from_toml_over("[servo]\nwindow = 0\nfeedforward = 0.0\n", &main).unwrap();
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
