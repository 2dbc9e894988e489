//! Distractor cars (issue 36, `task.stress.traffic`): they are drawn, seen and seeded, but
//! the target stays the task: its costs, and its instance mask wherever no distractor stands
//! in front of it, are those of the task without traffic.

use vs_sim::cars::CarSet;
use vs_sim::frame::{Frame, INSTANCE_CAR};
use vs_sim::stress::StressParams;
use vs_sim::task::{build_world, CarFollowing, TaskError, TaskParams};
use vs_sim::vec_env::VecCarFollowing;

fn with_traffic(n: usize) -> TaskParams {
    TaskParams {
        stress: StressParams {
            traffic: n,
            ..StressParams::default()
        },
        ..TaskParams::default()
    }
}

const EPISODES: [(CarSet, u64); 3] = [(CarSet::Train, 5), (CarSet::Novel, 6), (CarSet::Train, 21)];
const STEPS: usize = 10;

fn actions(k: usize) -> [[f32; 4]; 3] {
    let a = 0.1 * (k as f32 * 0.7).sin();
    [
        [a, 0.05, -0.02, 0.1 * a],
        [0.02, -a, 0.03, -0.05],
        [0.05, 0.0, 0.0, 0.02 * a],
    ]
}

/// Per episode: goal, then the frames of every step; and the step costs.
fn rollout(params: TaskParams) -> (Vec<Vec<Frame>>, Vec<f32>) {
    let mut env = VecCarFollowing::new(params, EPISODES.len()).unwrap();
    env.reset(&EPISODES).unwrap();
    let mut frames: Vec<Vec<Frame>> = (0..EPISODES.len())
        .map(|i| vec![env.goal(i).clone()])
        .collect();
    let mut costs = Vec::new();
    for k in 0..STEPS {
        let res = env.step(&actions(k)).unwrap().to_vec();
        for (i, r) in res.iter().enumerate() {
            assert!(r.active, "episode {i} ended at step {k}");
            costs.push(r.info.cost);
            frames[i].push(env.observation(i).clone());
        }
    }
    (frames, costs)
}

/// Pixels where something nearer than the scene without traffic was drawn (a distractor).
fn distractor_pixels(busy: &Frame, clean: &Frame) -> usize {
    busy.depth
        .iter()
        .zip(&clean.depth)
        .filter(|(b, c)| **b < **c - 0.05)
        .count()
}

#[test]
fn traffic_is_drawn_seen_and_never_the_target() {
    let (clean, clean_costs) = rollout(TaskParams::default());
    let (busy, busy_costs) = rollout(with_traffic(8));
    // The task itself is unchanged: same costs, bitwise.
    let bits = |c: &[f32]| c.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&busy_costs), bits(&clean_costs));
    let (mut differ, mut seen, mut occluded) = (0, 0, 0);
    for (i, (b_ep, c_ep)) in busy.iter().zip(&clean).enumerate() {
        for (t, (b, c)) in b_ep.iter().zip(c_ep).enumerate() {
            differ += usize::from(b.rgb != c.rgb);
            let n = distractor_pixels(b, c);
            seen += usize::from(n >= 30);
            for p in 0..b.instance.len() {
                let (bt, ct) = (b.instance[p] == INSTANCE_CAR, c.instance[p] == INSTANCE_CAR);
                // No distractor pixel is the target's; a target pixel is lost only where a
                // distractor stands in front of it.
                assert!(
                    !bt || ct,
                    "episode {i} frame {t}: pixel {p} marked as the target"
                );
                if ct && !bt {
                    assert!(
                        b.depth[p] < c.depth[p],
                        "episode {i} frame {t}: target pixel {p} lost without an occluder"
                    );
                    occluded += 1;
                }
            }
        }
    }
    let total = EPISODES.len() * (STEPS + 1);
    assert!(
        differ >= total / 2,
        "only {differ} of {total} frames differ"
    );
    assert!(
        seen >= total / 3,
        "distractors visible (>= 30 px) in only {seen} of {total} frames"
    );
    println!(
        "{differ} of {total} frames differ, {seen} show distractors, {occluded} target px occluded"
    );
}

#[test]
fn traffic_is_seeded_and_the_same_in_single_and_vector_envs() {
    let params = with_traffic(8);
    let (a, ca) = rollout(params.clone());
    let (b, cb) = rollout(params.clone());
    assert_eq!(a, b, "the same episodes give the same frames");
    assert_eq!(ca, cb);
    // Another seed puts the traffic elsewhere.
    let (city, renderer) = build_world(&params).unwrap();
    let mut single = CarFollowing::with_renderer(params, city, renderer).unwrap();
    for (i, &(set, seed)) in EPISODES.iter().enumerate() {
        let obs = single.reset(set, seed).unwrap();
        assert_eq!(obs.goal, &a[i][0], "episode {i}: goal");
        assert_eq!(obs.frame, &a[i][0], "episode {i}: first frame");
        let state = single.state().unwrap().clone();
        assert_eq!(state.traffic.cars.len(), 8);
        for k in 0..STEPS {
            let r = single.step(&actions(k)[i]).unwrap();
            assert_eq!(r.observation.frame, &a[i][k + 1], "episode {i} step {k}");
        }
        // Replaying the stored initial state replays the traffic too.
        let obs = single.reset_to(state).unwrap();
        assert_eq!(obs.frame, &a[i][0], "episode {i}: replayed start");
        let r = single.step(&actions(0)[i]).unwrap();
        assert_eq!(r.observation.frame, &a[i][1], "episode {i}: replayed step");
    }
    let other = single.initial_state(CarSet::Train, 5).unwrap();
    let moved = single.initial_state(CarSet::Train, 7).unwrap();
    assert_ne!(other.traffic, moved.traffic);
    // Distractors come from the target's car set, not its own model.
    for seed in 0..20 {
        for set in CarSet::ALL {
            let s = single.initial_state(set, seed).unwrap();
            let same_set = |m: usize| (m < 5) == (s.car_model < 5);
            assert!(s
                .traffic
                .cars
                .iter()
                .all(|c| same_set(c.car_model) && c.car_model != s.car_model));
        }
    }
}

#[test]
fn too_much_traffic_is_an_error_naming_the_key() {
    let e = with_traffic(13).validate().unwrap_err();
    match &e {
        TaskError::InvalidParam { name, value, why } => {
            assert_eq!((*name, value.as_str()), ("stress.traffic", "13"));
            assert!(why.contains("0..=12"), "{why}");
        }
        e => panic!("{e}"),
    }
    assert!(e.to_string().contains("stress.traffic"), "{e}");
    assert!(matches!(
        CarFollowing::new(with_traffic(13)),
        Err(TaskError::InvalidParam {
            name: "stress.traffic",
            ..
        })
    ));
    with_traffic(StressParams::MAX_TRAFFIC).validate().unwrap();
}

/// Writes /tmp/traffic-example.png (and a debug strip: RGB, target mask, depth) of a seeded
/// episode with 8 distractors, for a human to look at.
#[test]
#[ignore = "writes sample images for a human to look at, checks nothing"]
fn write_traffic_example_png() {
    let (busy, _) = rollout(with_traffic(8));
    for (i, ep) in busy.iter().enumerate() {
        let f = &ep[STEPS / 2];
        vs_sim::render::save_png(f, format!("/tmp/traffic-example-{i}.png")).unwrap();
        vs_sim::render::save_debug_png(f, format!("/tmp/traffic-example-{i}-debug.png")).unwrap();
    }
    vs_sim::render::save_png(&busy[0][STEPS / 2], "/tmp/traffic-example.png").unwrap();
    // The same frames at 512 x 512 (same field of view), to judge the lanes by eye.
    let mut big = with_traffic(8);
    big.intrinsics = vs_sim::camera::CameraIntrinsics::from_hfov(512, 26.0);
    big.intrinsics.fx = 4.0 * TaskParams::default().intrinsics.fx;
    big.intrinsics.fy = 4.0 * TaskParams::default().intrinsics.fy;
    let (busy, _) = rollout(big);
    for (i, ep) in busy.iter().enumerate() {
        vs_sim::render::save_png(&ep[STEPS / 2], format!("/tmp/traffic-example-{i}-512.png"))
            .unwrap();
    }
}

/// Wall time of stepping and rendering 16 episodes (one batch) with 0 and 8 distractors,
/// alternated; prints milliseconds per batched step.
#[test]
#[ignore = "timing, checks nothing"]
fn render_cost_with_traffic() {
    let eps: Vec<(CarSet, u64)> = (0..16).map(|s| (CarSet::Train, 100 + s)).collect();
    let (city, renderer) = build_world(&TaskParams::default()).unwrap();
    let mut envs: Vec<VecCarFollowing> = [0, 8]
        .iter()
        .map(|&n| {
            VecCarFollowing::with_renderer(with_traffic(n), 16, city.clone(), renderer.clone())
                .unwrap()
        })
        .collect();
    let acts = vec![[0.02, 0.0, 0.0, 0.0]; 16];
    let mut ms = [Vec::new(), Vec::new()];
    for _round in 0..4 {
        for (k, env) in envs.iter_mut().enumerate() {
            env.reset(&eps).unwrap();
            let t = std::time::Instant::now();
            for _ in 0..20 {
                env.step(&acts).unwrap();
            }
            ms[k].push(t.elapsed().as_secs_f64() * 1e3 / 20.0);
        }
    }
    let tris = |n: usize| {
        let env = &envs[usize::from(n > 0)];
        let r = renderer.lock().unwrap();
        (0..16)
            .map(|i| r.visible_triangles(&env.core(i).view().unwrap()))
            .sum::<usize>()
            / 16
    };
    println!(
        "ms per step of 16 views: traffic 0 {:?}, traffic 8 {:?}; triangles per view {} vs {}",
        ms[0],
        ms[1],
        tris(0),
        tris(8)
    );
}
