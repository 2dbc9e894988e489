//! One Adam iteration of the locally connected bilinear model (SPEC 3: batch 32, n_f = 5,
//! levels 32/16/8) at 3, 40, 112 and 512 channels, against the memory-bandwidth bound of the
//! bytes an iteration must touch, measured in the same run.
//!
//! Bound: every parameter's weight, Adam moments m and v are read and written once (24 B)
//! and its gradient written and read once (8 B): 32 bytes per parameter, at the machine's
//! read-modify-write bandwidth (a rayon triad `a = b + s c` over a parameter-sized array,
//! best of several passes). The features (f16 for deep channels, f32 for 3, pooled on the fly
//! as in real training) add a few MB per iteration and are left out of the bound.
//! Goal: within 2x of the bound.
//!
//! Run: `cargo bench --bench train` (VSERVO_TRAIN_BENCH_CHANNELS=3,40 for a subset).

use std::hint::black_box;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use vs_dynamics::train::{train, RawFrames, Split, TrainParams, Transition, TransitionSet};
use vs_dynamics::{BilinearDynamics, FeatureData, FeatureDtype, Standardizer, Variant};

const SIZES: [(usize, usize); 3] = [(32, 32), (16, 16), (8, 8)];
const FRAMES: usize = 64;

fn data(channels: usize, rng: &mut ChaCha8Rng) -> TransitionSet {
    let dtype = if channels > 3 {
        FeatureDtype::F16
    } else {
        FeatureDtype::F32
    };
    let values = (0..FRAMES * channels * 1024)
        .map(|_| rng.random_range(0.0f32..6.0))
        .collect();
    let raw = RawFrames {
        data: FeatureData::from_f32(values, dtype),
        channels,
        height: 32,
        width: 32,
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
    let channels: Vec<usize> = std::env::var("VSERVO_TRAIN_BENCH_CHANNELS")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![3, 40, 112, 512]);
    println!(
        "train bench: one Adam iteration, LC n_f = 5, batch 32, {} rayon threads",
        rayon::current_num_threads()
    );
    println!("| channels | parameters | ms / iteration (best, median) | bound ms | best / bound |");
    println!("| ---: | ---: | ---: | ---: | ---: |");
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for c in channels {
        let set = data(c, &mut rng);
        let model =
            BilinearDynamics::glorot(c, &SIZES, Variant::LocallyConnected, 5, &mut rng).unwrap();
        let params = model.param_bytes() / 4;
        // Iterations per sample: enough to dwarf the per-call overhead, few for big models.
        let k = (2000 / c).clamp(3, 200);
        let reps = if c >= 256 { 3 } else { 5 };
        let base = run(&model, &set, 1);
        let mut per: Vec<f64> = (0..reps)
            .map(|_| (run(&model, &set, k + 1) - base).max(0.0) / k as f64)
            .collect();
        per.sort_by(f64::total_cmp);
        let bw = triad_bandwidth(params.max(1 << 22), 5);
        let bound = 32.0 * params as f64 / bw;
        println!(
            "| {c} | {params} | {:.2}, {:.2} | {:.2} | {:.2} |",
            per[0] * 1e3,
            per[per.len() / 2] * 1e3,
            bound * 1e3,
            per[0] / bound
        );
        eprintln!(
            "  ({c} channels: triad bandwidth {:.1} GB/s; goal best/bound <= 2)",
            bw / 1e9
        );
    }
}
