//! The stress knobs (issue 36): the defaults leave the paper's task bitwise as it was (a
//! seeded batch of rendered episodes under `TaskParams::default()` has the costs and frames
//! recorded before the knobs existed), the action delay shifts the applied actions, and
//! image noise and exposure change every frame, deterministically per episode.

use std::sync::Arc;

use vs_sim::cars::CarSet;
use vs_sim::city::City;
use vs_sim::stress::StressParams;
use vs_sim::task::{build_driver, TaskCore, TaskParams};
use vs_sim::vec_env::VecCarFollowing;

/// FNV-1a, 64 bits.
fn fnv(h: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *h ^= b as u64;
        *h = h.wrapping_mul(0x100_0000_01b3);
    }
}

/// (hash of every frame, goal and step cost, the step costs) of two seeded episodes under
/// `params`, 12 steps of a fixed action sequence.
pub fn episode_digest(params: TaskParams) -> (u64, Vec<f32>) {
    let mut env = VecCarFollowing::new(params, 2).unwrap();
    env.reset(&[(CarSet::Train, 5), (CarSet::Novel, 6)])
        .unwrap();
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut costs = Vec::new();
    for i in 0..2 {
        fnv(&mut h, &env.goal(i).rgb);
        fnv(&mut h, &env.observation(i).rgb);
    }
    for k in 0..12 {
        let a = 0.1 * (k as f32 * 0.7).sin();
        let acts = [[a, 0.05, -0.02, 0.1 * a], [0.02, -a, 0.03, -0.05]];
        let res = env.step(&acts).unwrap().to_vec();
        for (i, r) in res.iter().enumerate() {
            fnv(&mut h, &r.info.cost.to_bits().to_le_bytes());
            costs.push(r.info.cost);
            fnv(&mut h, &env.observation(i).rgb);
        }
    }
    (h, costs)
}

/// The renderer these frames were recorded with (frames are compared only on it; the
/// costs, which need no rendering, everywhere).
const RECORDED_ADAPTER: &str = "llvmpipe";

#[test]
fn default_task_is_bitwise_the_paper_task() {
    let (h, costs) = episode_digest(TaskParams::default());
    let bits: Vec<u32> = costs.iter().map(|c| c.to_bits()).collect();
    let expected: Vec<u32> = EXPECTED_COSTS.iter().map(|c| c.to_bits()).collect();
    assert_eq!(bits, expected, "default task's costs changed: {costs:?}");
    let adapter = {
        let (_, r) = vs_sim::task::build_world(&TaskParams::default()).unwrap();
        let info = r.lock().unwrap().adapter_info();
        info
    };
    println!("adapter {adapter}, digest {h:#x}");
    if adapter.contains(RECORDED_ADAPTER) {
        assert_eq!(h, EXPECTED_DIGEST, "default task's frames changed");
    }
    // The task writes its knobs (so that they are known config keys), as its last field
    // (the data's cache key leaves them out while they are off: vs-experiment's stress_keys
    // test).
    let full = serde_json::to_string(&TaskParams::default()).unwrap();
    assert!(
        full.ends_with(&format!(
            ",\"stress\":{}}}",
            serde_json::to_string(&StressParams::default()).unwrap()
        )),
        "{full}"
    );
    let back: TaskParams = serde_json::from_str(&full).unwrap();
    assert_eq!(back, TaskParams::default());
}

/// Recorded on the code before the stress knobs (2026-12-24, llvmpipe).
const EXPECTED_DIGEST: u64 = 0xcbe35b5ca8736433;
const EXPECTED_COSTS: [f32; 24] = [
    0.0027894601,
    0.006842054,
    0.005408738,
    0.015822224,
    0.008251692,
    0.02592714,
    0.01115236,
    0.03562156,
    0.013791867,
    0.0435765,
    0.016223913,
    0.049288124,
    0.018809436,
    0.053313296,
    0.021694304,
    0.057000685,
    0.024612144,
    0.061857596,
    0.027270803,
    0.068839595,
    0.029686658,
    0.0779098,
    0.032088112,
    0.08805644,
];

fn core_with(params: TaskParams) -> TaskCore {
    let city = City::generate(&params.city);
    let driver = build_driver(&params, &city).unwrap();
    TaskCore::new(Arc::new(params), driver, &city).unwrap()
}

fn stressed(stress: StressParams) -> TaskParams {
    TaskParams {
        stress,
        ..TaskParams::default()
    }
}

#[test]
fn an_action_delay_of_k_applies_each_action_k_steps_later() {
    let acts: Vec<[f32; 4]> = (0..12)
        .map(|k| {
            let a = 0.1 * (k as f32 * 0.9).sin();
            [a, -0.5 * a, 0.02, 0.3 * a]
        })
        .collect();
    let run = |delay: usize, acts: &[[f32; 4]]| {
        let mut core = core_with(stressed(StressParams {
            action_delay: delay,
            ..StressParams::default()
        }));
        core.reset(vs_sim::cars::CarSet::Train, 9).unwrap();
        acts.iter()
            .map(|u| core.step(u).unwrap())
            .collect::<Vec<_>>()
    };
    let now = run(0, &acts);
    for k in [1usize, 2] {
        let late = run(k, &acts);
        for (t, info) in late.iter().enumerate() {
            let want = if t < k { [0.0; 4] } else { now[t - k].action };
            assert_eq!(info.action, want, "delay {k}, step {}", t + 1);
        }
        // The same as the undelayed task fed k zero actions first.
        let mut shifted = vec![[0.0; 4]; k];
        shifted.extend_from_slice(&acts[..acts.len() - k]);
        let by_hand = run(0, &shifted);
        let c =
            |v: &[vs_sim::task::StepInfo]| v.iter().map(|i| i.cost.to_bits()).collect::<Vec<_>>();
        assert_eq!(c(&late), c(&by_hand), "delay {k}");
    }
    // A reset empties the queue: the first step after it applies zero again.
    let mut core = core_with(stressed(StressParams {
        action_delay: 1,
        ..StressParams::default()
    }));
    core.reset(vs_sim::cars::CarSet::Train, 9).unwrap();
    core.step(&[0.5, 0.0, 0.0, 0.0]).unwrap();
    core.reset(vs_sim::cars::CarSet::Train, 9).unwrap();
    assert_eq!(core.step(&[0.1; 4]).unwrap().action, [0.0; 4]);
}

#[test]
fn noise_and_exposure_change_every_frame_and_are_seeded() {
    let eps = [(CarSet::Train, 5), (CarSet::Novel, 6)];
    let frames = |params: TaskParams| {
        let mut env = VecCarFollowing::new(params, 2).unwrap();
        env.reset(&eps).unwrap();
        let mut out = vec![env.goal(0).rgb.clone(), env.goal(1).rgb.clone()];
        let mut costs = Vec::new();
        for _ in 0..3 {
            let res = env.step(&[[0.05, 0.0, 0.0, 0.02]; 2]).unwrap().to_vec();
            costs.extend(res.iter().map(|r| r.info.cost.to_bits()));
            out.push(env.observation(0).rgb.clone());
            out.push(env.observation(1).rgb.clone());
        }
        (out, costs)
    };
    let (clean, costs) = frames(TaskParams::default());
    let mean = |f: &[u8]| f.iter().map(|&v| f64::from(v)).sum::<f64>() / f.len() as f64;
    for (name, s) in [
        (
            "noise",
            StressParams {
                image_noise: 10.0,
                ..StressParams::default()
            },
        ),
        (
            "dark",
            StressParams {
                exposure: 0.5,
                ..StressParams::default()
            },
        ),
        (
            "bright",
            StressParams {
                exposure: 1.6,
                ..StressParams::default()
            },
        ),
    ] {
        let (a, ca) = frames(stressed(s.clone()));
        let (b, _) = frames(stressed(s.clone()));
        assert_eq!(a, b, "{name}: the same episode gives the same frames");
        // The task itself is unchanged: same costs (ground truth does not see the image).
        assert_eq!(ca, costs, "{name}");
        for (i, (x, y)) in a.iter().zip(&clean).enumerate() {
            assert_ne!(x, y, "{name}: frame {i} untouched");
            let mut want = y.clone();
            s.apply_image(&mut want, [5, 6][i % 2], i / 2, 0);
            assert_eq!(
                x, &want,
                "{name}: frame {i} is the rendered one with the knob applied"
            );
        }
        match name {
            "dark" => assert!(mean(&a[0]) < 0.6 * mean(&clean[0])),
            "bright" => assert!(mean(&a[0]) > 1.2 * mean(&clean[0])),
            _ => assert!((mean(&a[0]) - mean(&clean[0])).abs() < 3.0),
        }
    }
}
