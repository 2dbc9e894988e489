//! One Adam iteration of the locally connected bilinear model (SPEC 3: batch 32, n_f = 5,
//! three levels from a 32x32 base) at 3, 40, 112 and 512 channels, against the
//! memory-bandwidth bound of the bytes an iteration must touch, measured in the same run; and
//! at the pyramid bases of the extractors' resolution modes (16x16: `@os8`, 8x8 and 4x4:
//! `@native`), where the positions, and so the time, fall by 4x, 16x and 64x.
//!
//! Bound: every parameter's weight, Adam moments m and v are read and written once (24 B)
//! and its gradient written and read once (8 B): 32 bytes per parameter, at the machine's
//! read-modify-write bandwidth (a rayon triad `a = b + s c` over a parameter-sized array,
//! best of several passes). The features (f16 for deep channels, f32 for 3, pooled on the fly
//! as in real training) add a few MB per iteration and are left out of the bound.
//! Goal: within 2x of the bound.
//!
//! Run: `cargo bench --bench train` (VSERVO_TRAIN_BENCH_CHANNELS=3,40 and
//! VSERVO_TRAIN_BENCH_BASES=32,4 for a subset; default bases 32,16,8,4).

use std::hint::black_box;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use vs_dynamics::train::{train, RawFrames, Split, TrainParams, Transition, TransitionSet};
use vs_dynamics::{BilinearDynamics, FeatureData, FeatureDtype, Standardizer, Variant};

const FRAMES: usize = 64;

fn data(channels: usize, base: usize, rng: &mut ChaCha8Rng) -> TransitionSet {
    let dtype = if channels > 3 {
        FeatureDtype::F16
    } else {
        FeatureDtype::F32
    };
    let values = (0..FRAMES * channels * base * base)
        .map(|_| rng.random_range(0.0f32..6.0))
        .collect();
    let raw = RawFrames {
        data: FeatureData::from_f32(values, dtype),
        channels,
        height: base,
        width: base,
        levels: 3,
        standardizer: Standardizer {
            mean: vec![3.0; channels],
            std: vec![1.7; channels],
        },
    };
    let transitions = (0..FRAMES - 1)
        .map(|i| Transition {
            from: i,
            to: i + 1,
            u: std::array::from_fn(|_| rng.random_range(-1.0f32..1.0)),
            trajectory: i / 8,
        })
        .collect();
    TransitionSet::from_raw(raw, transitions).expect("bench data")
}

/// Seconds of `train` with `iterations` Adam steps (plus its loss evaluation on 8 samples).
fn run(model: &BilinearDynamics, set: &TransitionSet, iterations: usize) -> f64 {
    let split = Split {
        train: (0..8).collect(),
        val: Vec::new(),
    };
    let mut m = model.clone();
    let params = TrainParams {
        iterations,
        quiet: true,
        ..TrainParams::default()
    };
    let t = Instant::now();
    black_box(train(&mut m, set, &split, &params).expect("train"));
    t.elapsed().as_secs_f64()
}

/// Best-of-`passes` read-modify-write bandwidth (bytes/s) of a triad over `n` f32.
fn triad_bandwidth(n: usize, passes: usize) -> f64 {
    let b: Vec<f32> = (0..n).into_par_iter().map(|i| (i % 7) as f32).collect();
    let c: Vec<f32> = (0..n).into_par_iter().map(|i| (i % 5) as f32).collect();
    let mut a = vec![0.0f32; n];
    let mut best = f64::INFINITY;
    for _ in 0..passes {
        let t = Instant::now();
        a.par_chunks_mut(1 << 16)
            .zip(b.par_chunks(1 << 16))
            .zip(c.par_chunks(1 << 16))
            .for_each(|((a, b), c)| {
                for ((a, b), c) in a.iter_mut().zip(b).zip(c) {
                    *a = b + 0.5 * c;
                }
            });
        best = best.min(t.elapsed().as_secs_f64());
        black_box(&a);
    }
    // Two arrays read, one written.
    12.0 * n as f64 / best
}

fn main() {
    let list = |var: &str, default: Vec<usize>| -> Vec<usize> {
        std::env::var(var)
            .ok()
            .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
            .unwrap_or(default)
    };
    let channels = list("VSERVO_TRAIN_BENCH_CHANNELS", vec![3, 40, 112, 512]);
    let bases = list("VSERVO_TRAIN_BENCH_BASES", vec![32, 16, 8, 4]);
    println!(
        "train bench: one Adam iteration, LC n_f = 5, batch 32, {} rayon threads",
        rayon::current_num_threads()
    );
    println!(
        "| channels | base | positions | parameters | ms / iteration (best, median) | bound ms | best / bound | time vs base 32 |"
    );
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for c in channels {
        let mut at32 = None;
        for &b in &bases {
            let sizes = [(b, b), (b / 2, b / 2), (b / 4, b / 4)];
            let positions: usize = sizes.iter().map(|(h, w)| h * w).sum();
            let set = data(c, b, &mut rng);
            let model = BilinearDynamics::glorot(c, &sizes, Variant::LocallyConnected, 5, &mut rng)
                .unwrap();
            let params = model.param_bytes() / 4;
            // Iterations per sample: enough to dwarf the per-call overhead, few for big models.
            let k = (2000 * 1344 / (c * positions)).clamp(3, 2000);
            let reps = if c >= 256 { 3 } else { 5 };
            let base = run(&model, &set, 1);
            let mut per: Vec<f64> = (0..reps)
                .map(|_| (run(&model, &set, k + 1) - base).max(0.0) / k as f64)
                .collect();
            per.sort_by(f64::total_cmp);
            let bw = triad_bandwidth(params.max(1 << 22), 5);
            let bound = 32.0 * params as f64 / bw;
            if b == 32 {
                at32 = Some(per[0]);
            }
            let ratio = at32.map_or("".to_string(), |t| format!("1/{:.1}", t / per[0]));
            println!(
                "| {c} | {b} | {positions} | {params} | {:.3}, {:.3} | {:.3} | {:.2} | {ratio} |",
                per[0] * 1e3,
                per[per.len() / 2] * 1e3,
                bound * 1e3,
                per[0] / bound
            );
            eprintln!(
                "  ({c} channels, base {b}: triad bandwidth {:.1} GB/s; goal best/bound <= 2)",
                bw / 1e9
            );
        }
    }
}
