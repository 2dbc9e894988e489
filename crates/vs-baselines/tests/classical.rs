//! The classical baselines against the real simulator: the interaction matrix against
//! finite differences through vs-sim's own pose update and camera mount, IBVS and PBVS on
//! static targets, the next-frame prediction against the next rendered frame, a short
//! episode of every variant, and the gain search.

use std::sync::{Arc, OnceLock};

use nalgebra::{Point3, Vector3};
use vs_baselines::runner::ClassicalRunner;
use vs_baselines::sources::{box_points, SourceInput};
use vs_baselines::{
    ibvs_action, pbvs_action, pbvs_error, search_gains, step_jacobian, Controller, IbvsLaw,
    InteractionAt, PbvsLaw, PoseRotation, QuadKinematics, Variant,
};
use vs_protocol::{CarSet, Episode, EvalStats, InputError};
use vs_sim::camera::CameraMount;
use vs_sim::cars::CarSet as SimCars;
use vs_sim::city::City;
use vs_sim::quad::{ActionBounds, QuadState};
use vs_sim::task::{build_world, MountParams, SharedRenderer, TaskParams};
use vs_sim::vec_env::VecCarFollowing;

fn world() -> (Arc<City>, SharedRenderer) {
    static W: OnceLock<(Arc<City>, SharedRenderer)> = OnceLock::new();
    W.get_or_init(|| build_world(&TaskParams::default()).expect("renderer"))
        .clone()
}

fn short_task(horizon: usize) -> TaskParams {
    TaskParams {
        horizon,
        ..TaskParams::default()
    }
}

/// A runner of `parallel` simulators on the shared world, episodes of `horizon` steps.
fn short_runner(horizon: usize, parallel: usize) -> ClassicalRunner {
    let (city, renderer) = world();
    ClassicalRunner::with_world(short_task(horizon), parallel, city, renderer).unwrap()
}

/// Task parameters with a given mount (the rest default).
fn with_mount(mount: CameraMount) -> TaskParams {
    TaskParams {
        mount: MountParams {
            offset: [mount.offset.x, mount.offset.y, mount.offset.z],
            pitch: mount.pitch,
        },
        ..TaskParams::default()
    }
}

/// Normalized image points and depths of world points seen from `quad`.
fn project(
    quad: &QuadState,
    mount: &CameraMount,
    pts: &[Point3<f32>],
) -> (Vec<[f64; 2]>, Vec<f64>) {
    let cam = quad.world_from_camera(mount);
    pts.iter()
        .map(|p| {
            let c = cam.inverse_transform_point(p);
            let (x, y, z) = (f64::from(c.x), f64::from(c.y), f64::from(c.z));
            ([x / z, y / z], z)
        })
        .unzip()
}

/// Points spread around the optical axis at 20-40 m (or `near` times closer).
fn points_ahead(quad: &QuadState, mount: &CameraMount, near: f32) -> Vec<Point3<f32>> {
    let cam = quad.world_from_camera(mount);
    [
        (-3.0, -2.0, 30.0),
        (4.0, -1.0, 25.0),
        (2.0, 3.0, 35.0),
        (-1.0, 2.5, 20.0),
        (0.5, 0.0, 40.0),
    ]
    .iter()
    .map(|&(x, y, z)| cam * Point3::new(x * near, y * near, z * near))
    .collect()
}

#[test]
fn interaction_matrix_matches_finite_differences_through_the_real_mount() {
    // The default mount, and an exaggerated one whose lever arm (2 m forward, 1 m left,
    // 0.5 m down) and pitch make every term of M visible at short range.
    let mounts = [
        (CameraMount::default(), 1.0f32),
        (
            CameraMount {
                offset: Vector3::new(2.0, 1.0, -0.5),
                pitch: 0.9,
            },
            0.2,
        ),
    ];
    for (mount, near) in mounts {
        let params = with_mount(mount);
        let kin = QuadKinematics::from_task(&params).unwrap();
        let quad = QuadState {
            position: [3.0, -2.0, 15.0],
            yaw: 0.6,
        };
        let pts = points_ahead(&quad, &mount, near);
        let (s0, z0) = project(&quad, &mount, &pts);
        let j = step_jacobian(&kin, &s0, &z0).unwrap();
        // Each action axis alone, and all together.
        let h = 0.01f32;
        let dirs: [[f32; 4]; 5] = [
            [h, 0.0, 0.0, 0.0],
            [0.0, h, 0.0, 0.0],
            [0.0, 0.0, h, 0.0],
            [0.0, 0.0, 0.0, h],
            [h, -h, 0.5 * h, -h],
        ];
        for u in dirs {
            let mut q = quad;
            q.step(&u, &ActionBounds::default(), params.dt);
            let (s1, _) = project(&q, &mount, &pts);
            let fd: Vec<f64> = s1
                .iter()
                .zip(&s0)
                .flat_map(|(a, b)| [a[0] - b[0], a[1] - b[1]])
                .collect();
            let pred = &j * nalgebra::DVector::from_iterator(4, u.iter().map(|&x| f64::from(x)));
            let err: f64 = fd
                .iter()
                .zip(pred.iter())
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt();
            let norm = pred.norm();
            assert!(norm > 1e-5, "{u:?}: no image motion predicted");
            assert!(
                err < 0.02 * norm,
                "mount {mount:?}, u {u:?}: |fd - J u| = {err:.3e} vs |J u| = {norm:.3e}"
            );
        }
        // The lever arm matters for the exaggerated mount: dropping it breaks the yaw column.
        if near < 1.0 {
            let no_arm = QuadKinematics {
                body_from_camera: nalgebra::Isometry3::from_parts(
                    nalgebra::Translation3::identity(),
                    kin.body_from_camera.rotation,
                ),
                ..kin
            };
            let j0 = step_jacobian(&no_arm, &s0, &z0).unwrap();
            let diff = (j.column(3) - j0.column(3)).norm();
            assert!(
                diff > 0.1 * j.column(3).norm(),
                "lever arm term too small: {diff}"
            );
        }
    }
}

/// A static scene of the default task: its camera mount and kinematics, the goal pose at
/// `position` / `yaw`, and the point 30 m down the goal camera's optical axis (the car's place).
struct StaticScene {
    params: TaskParams,
    mount: CameraMount,
    kin: QuadKinematics,
    goal: QuadState,
    ahead: Point3<f32>,
}

impl StaticScene {
    fn new(position: [f32; 3], yaw: f32) -> Self {
        let params = TaskParams::default();
        let mount = params.mount.mount();
        let kin = QuadKinematics::from_task(&params).unwrap();
        let goal = QuadState { position, yaw };
        let ahead = goal.world_from_camera(&mount) * Point3::new(0.0, 0.0, 30.0);
        Self {
            params,
            mount,
            kin,
            goal,
            ahead,
        }
    }

    /// The goal pose moved by `d` and turned by `dyaw`: where the servo starts.
    fn start(&self, d: [f32; 3], dyaw: f32) -> QuadState {
        let mut q = self.goal;
        for (p, d) in q.position.iter_mut().zip(d) {
            *p += d;
        }
        q.yaw += dyaw;
        q
    }
}

#[test]
fn ibvs_with_ground_truth_points_drives_a_static_target_to_the_goal() {
    let scene = StaticScene::new([10.0, 5.0, 15.05], -2.0);
    let (params, mount, kin, goal_quad) = (&scene.params, &scene.mount, &scene.kin, scene.goal);
    // Four corners of a car-sized box, 30 m down the goal camera's optical axis.
    let c = scene.ahead;
    let pts: Vec<Point3<f32>> = [
        (-2.2, -1.0, 0.0),
        (2.2, -1.0, 0.0),
        (2.2, 1.0, 1.4),
        (-2.2, 1.0, 1.4),
    ]
    .iter()
    .map(|&(x, y, z)| Point3::new(c.x + x, c.y + y, c.z + z))
    .collect();
    let (goal_s, goal_z) = project(&goal_quad, mount, &pts);
    let mut quad = scene.start([1.2, -0.9, 0.8], 0.04);
    let law = IbvsLaw {
        gain: 0.4,
        interaction: InteractionAt::Current,
    };
    let mut errors = Vec::new();
    for _ in 0..40 {
        let (s, z) = project(&quad, mount, &pts);
        let out = ibvs_action(kin, &law, &s, &goal_s, &z, &goal_z).unwrap();
        errors.push(out.error);
        let u = out.u.map(|x| x as f32);
        quad.step(&u, &params.bounds, params.dt);
    }
    assert!(
        errors.windows(2).all(|w| w[1] < w[0] || w[1] < 1e-6),
        "error does not fall monotonically: {errors:?}"
    );
    assert!(errors[39] < 1e-3 * errors[0], "{errors:?}");
    for i in 0..3 {
        assert!(
            (quad.position[i] - goal_quad.position[i]).abs() < 0.02,
            "{quad:?}"
        );
    }
}

#[test]
fn pbvs_reduces_the_pose_error_of_a_static_car() {
    let scene = StaticScene::new([-20.0, 8.0, 15.05], 1.2);
    let (params, mount, kin, goal_quad) = (&scene.params, &scene.mount, &scene.kin, scene.goal);
    let c = scene.ahead;
    let world_car = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(c.x, c.y, 0.0),
        nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.5),
    );
    let pose = |q: &QuadState| (q.world_from_camera(mount).inverse() * world_car).cast::<f64>();
    let goal = pose(&goal_quad);
    for rotation in [PoseRotation::Use, PoseRotation::Ignore] {
        let mut quad = scene.start([-1.5, 1.0, -0.6], -0.1);
        let law = PbvsLaw {
            gain: 0.5,
            rotation,
        };
        let mut errs = Vec::new();
        for _ in 0..25 {
            let (t, yaw) = pbvs_error(kin, rotation, &pose(&quad), &goal).unwrap();
            errs.push(Vector3::from(t).norm() + yaw.abs());
            let out = pbvs_action(kin, &law, &pose(&quad), &goal).unwrap();
            quad.step(&out.u.map(|x| x as f32), &params.bounds, params.dt);
        }
        assert!(
            errs.windows(2).all(|w| w[1] < w[0] || w[1] < 1e-4),
            "{rotation:?}: {errs:?}"
        );
        assert!(errs[24] < 1e-4 * errs[0].max(1.0), "{rotation:?}: {errs:?}");
        // The cost only sees the car origin: it is back at its goal position either way.
        let p = pose(&quad).translation.vector - goal.translation.vector;
        assert!(p.norm() < 1e-3, "{rotation:?}: {p:?}");
    }
}

#[test]
fn the_predicted_next_frame_box_matches_the_next_rendered_box() {
    let (city, renderer) = world();
    let params = TaskParams {
        car_speed: 8.0, // 0.8 m per step, so the car's motion dominates pixel rounding
        ..short_task(10)
    };
    let mut env = VecCarFollowing::with_renderer(params.clone(), 2, city, renderer).unwrap();
    env.reset(&[(SimCars::Train, 1_000_000), (SimCars::Novel, 1_000_001)])
        .unwrap();
    let k = params.intrinsics;
    for _ in 0..5 {
        let mut predicted = Vec::new();
        let mut current = Vec::new();
        for i in 0..2 {
            let core = env.core(i);
            let truth = env.results()[i].truth.unwrap();
            let input = SourceInput {
                truth: &truth,
                car: &core.state().unwrap().car,
                driver: core.driver(),
                dt: params.dt,
            };
            predicted.push(box_points(&input, &k, true).unwrap().0);
            current.push(box_points(&input, &k, false).unwrap().0);
        }
        env.step(&[[0.0; 4]; 2]).unwrap();
        for i in 0..2 {
            let Some(b) = env.results()[i].truth.unwrap().bbox else {
                continue;
            };
            let next = vs_baselines::sources::bbox_corners(&b, &k);
            let dist = |a: &[[f64; 2]; 4]| {
                a.iter()
                    .zip(&next)
                    .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
                    .fold(0.0, f64::max)
            };
            let px = 1.0 / f64::from(k.fx);
            // The prediction is within 2 px (box edges are whole pixels); the current box (no prediction) is not.
            assert!(
                dist(&predicted[i]) < 2.0 * px,
                "task {i}: {} px",
                dist(&predicted[i]) / px
            );
            assert!(dist(&predicted[i]) < dist(&current[i]), "task {i}");
        }
    }
}

#[test]
fn every_variant_runs_a_short_episode_and_pbvs_next_tracks_exactly() {
    let mut runner = short_runner(20, 3);
    let eps = [
        Episode::new(CarSet::Train, 1_000_000),
        Episode::new(CarSet::Novel, 1_000_003),
    ];
    let mut zero_cost = 0.0;
    for variant in Variant::ALL {
        let controller = Controller {
            variant,
            gain: 1.0,
            interaction: InteractionAt::Mean,
        };
        let (stats, rollouts, timing) = runner.evaluate(&controller, &eps, "test").unwrap();
        assert_eq!(rollouts.len(), 2);
        assert!(
            stats.mean.is_finite() && stats.mean >= 0.0,
            "{variant}: {stats:?}"
        );
        for r in &rollouts {
            assert!(
                r.steps >= 1 && r.steps <= 20 && r.termination.is_some(),
                "{variant}: {r:?}"
            );
        }
        assert!(timing.steps >= 2 && timing.wall_seconds > 0.0);
        match variant {
            Variant::Zero => zero_cost = stats.mean,
            // The car's next pose is known and the quad's step is composed exactly, so
            // PBVS with gain 1 keeps the car at its goal pose up to float rounding.
            Variant::PbvsNextPose | Variant::PbvsNextPoseNoRotation => {
                assert!(stats.mean < 1e-3, "{variant}: {stats:?}");
                assert!(rollouts.iter().all(|r| r.steps == 20));
            }
            _ => {}
        }
    }
    assert!(
        zero_cost > 0.05,
        "the car drives away under the zero action: {zero_cost}"
    );
    // Bad input: a negative gain is an error, not a panic (an unknown car set cannot be
    // written: the protocol's `CarSet` parses names, see vs-protocol).
    let bad = Controller {
        variant: Variant::IbvsBbox,
        gain: -1.0,
        interaction: InteractionAt::Current,
    };
    assert!(matches!(
        runner.evaluate(&bad, &eps, "test"),
        Err(vs_baselines::BaselineError::Input(
            InputError::InvalidParam { name: "gain", .. }
        ))
    ));
}

#[test]
fn gain_search_returns_the_argmin_of_separate_evaluations() {
    let mut runner = short_runner(15, 4);
    let eps = [
        Episode::new(CarSet::Train, 1_000),
        Episode::new(CarSet::Train, 1_001),
    ];
    let gains = [0.0, 0.3, 1.0, 1.9];
    let (search, _) = search_gains(
        &mut runner,
        Variant::PbvsPose,
        InteractionAt::Current,
        &gains,
        &eps,
    )
    .unwrap();
    let mut means = Vec::new();
    for &g in &gains {
        let c = Controller {
            variant: Variant::PbvsPose,
            gain: g,
            interaction: InteractionAt::Current,
        };
        let (stats, _, _): (EvalStats, _, _) = runner.evaluate(&c, &eps, "test").unwrap();
        means.push(stats.mean);
    }
    // Batched (all gains at once, slots refilled) and separate runs agree exactly.
    for (p, m) in search.points.iter().zip(&means) {
        assert_eq!(p.validation.mean, *m, "gain {}", p.gain);
    }
    let argmin = (0..gains.len())
        .min_by(|&a, &b| means[a].total_cmp(&means[b]))
        .unwrap();
    assert_eq!(search.best, argmin, "{means:?}");
    // Servoing beats doing nothing (gain 0) on a moving car.
    assert!(search.best != 0 && means[argmin] < means[0], "{means:?}");
}
