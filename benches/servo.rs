//! Latency of one servo step (SPEC section 4): `servo_terms` + normal equations + 4x4 solve.
//!
//! (a) the pixel locally connected model (3 channels, 32/16/8, n_f = 5) — goal <= 100 us;
//! (b) a 512-channel locally connected model with random weights (512 x (32^2+16^2+8^2)
//!     positions, n_f = 5) — goal: within 1.5x of the memory-bandwidth bound
//!     weight_bytes / bandwidth, every W and B being read once per step.
//!
//! Before the criterion groups, the bench measures this machine's read bandwidth (a rayon sum
//! over an f32 array, best of several passes; once with 1 GiB, once with an array the size of
//! the deep model's weights) and prints each step's best and median latency and the deep
//! step's ratio to both bounds.
//!
//! Run: `cargo bench --bench servo`.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, Criterion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use vs_dynamics::{
    BilinearDynamics, BoxMode, ChannelTerms, FeatureMaps, FeaturePyramid, NormalEquations,
    Parallelism, Theta, Variant,
};

const SIZES: [(usize, usize); 3] = [(32, 32), (16, 16), (8, 8)];

struct Case {
    model: BilinearDynamics,
    y: FeaturePyramid,
    y_star: FeaturePyramid,
    theta: Theta,
    terms: Vec<ChannelTerms>,
}

fn pyramid(rng: &mut ChaCha8Rng, c: usize) -> FeaturePyramid {
    let base = FeatureMaps::new(
        c,
        32,
        32,
        (0..c * 1024)
            .map(|_| rng.random_range(-2.0f32..2.0))
            .collect(),
    )
    .unwrap();
    FeaturePyramid::from_standardized(base, 3).unwrap()
}

fn case(channels: usize, seed: u64) -> Case {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut model =
        BilinearDynamics::glorot(channels, &SIZES, Variant::LocallyConnected, 5, &mut rng).unwrap();
    for l in &mut model.levels {
        for b in &mut l.b {
            *b = rng.random_range(-0.1..0.1);
        }
    }
    let (y, y_star) = (pyramid(&mut rng, channels), pyramid(&mut rng, channels));
    let n = model.n_cl();
    Case {
        model,
        y,
        y_star,
        theta: Theta::ones(n),
        terms: vec![ChannelTerms::default(); n],
    }
}

fn step(c: &mut Case, p: Parallelism) -> [f64; 4] {
    c.model
        .servo_terms_with(&c.y, &c.y_star, &mut c.terms, p)
        .unwrap();
    NormalEquations::accumulate(&c.terms, &c.theta.w, &c.theta.lambda)
        .and_then(|ne| ne.solve(BoxMode::Clip))
        .expect("servo solve")
}

/// (best, median) seconds of `f` over `n` runs after one warm-up.
fn time(n: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut t: Vec<f64> = (0..n)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[0], t[n / 2])
}

/// Sum with 32 independent lanes, so that the loop is limited by memory, not by add latency.
fn lane_sum(c: &[f32]) -> f32 {
    let mut acc = [0.0f32; 32];
    let it = c.chunks_exact(32);
    let rest: f32 = it.remainder().iter().sum();
    for x in it {
        for i in 0..32 {
            acc[i] += x[i];
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// Best-of-`passes` read bandwidth (bytes/s) summing `bytes` of f32 on rayon's pool.
fn bandwidth(bytes: usize, passes: usize) -> f64 {
    let v: Vec<f32> = (0..bytes / 4)
        .into_par_iter()
        .map(|i| (i % 7) as f32)
        .collect();
    let (best, _) = time(passes, || {
        let s: f32 = v.par_chunks(1 << 16).map(lane_sum).sum();
        black_box(s);
    });
    bytes as f64 / best
}

fn report() {
    println!(
        "servo bench: {} rayon threads",
        rayon::current_num_threads()
    );
    let mut pix = case(3, 1);
    for (name, p) in [
        ("auto", Parallelism::Auto),
        ("sequential", Parallelism::Sequential),
        ("parallel", Parallelism::Parallel),
    ] {
        let (best, med) = time(2000, || {
            black_box(step(&mut pix, p));
        });
        println!(
            "pixel LC step ({name}): best {:.1} us, median {:.1} us (goal <= 100 us)",
            best * 1e6,
            med * 1e6
        );
    }
    let mut deep = case(512, 2);
    let wbytes = deep.model.param_bytes();
    let (best, med) = time(30, || {
        black_box(step(&mut deep, Parallelism::Auto));
    });
    let bw_big = bandwidth(1 << 30, 5);
    let bw_same = bandwidth(wbytes, 5);
    println!(
        "deep LC step (512 ch): best {:.2} ms, median {:.2} ms; weights+biases {:.1} MB",
        best * 1e3,
        med * 1e3,
        wbytes as f64 / 1e6
    );
    for (name, bw) in [("1 GiB array", bw_big), ("weight-sized array", bw_same)] {
        let bound = wbytes as f64 / bw;
        println!(
            "  bandwidth ({name}): {:.2} GB/s -> bound {:.2} ms; best/bound {:.2}, median/bound {:.2} (goal <= 1.5)",
            bw / 1e9,
            bound * 1e3,
            best / bound,
            med / bound
        );
    }
}

fn benches(c: &mut Criterion) {
    let mut pix = case(3, 1);
    let mut g = c.benchmark_group("servo_step");
    g.bench_function("pixel_lc_3ch", |b| {
        b.iter(|| black_box(step(&mut pix, Parallelism::Auto)))
    });
    let mut deep = case(512, 2);
    g.sample_size(10).measurement_time(Duration::from_secs(5));
    g.bench_function("deep_lc_512ch", |b| {
        b.iter(|| black_box(step(&mut deep, Parallelism::Auto)))
    });
    g.finish();
}

criterion_group!(servo_benches, benches);

fn main() {
    report();
    servo_benches();
    Criterion::default().configure_from_args().final_summary();
}
