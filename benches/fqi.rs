//! FQI benchmark (SPEC section 5): K = 10 FQI iterations on 1,000 precomputed samples with a
//! conv4_3-sized theta (512 channels x 3 levels + 4 = 1,540 parameters). The paper reports
//! about 650 s for this workload; the goal here is <= 10 s.
//!
//! The samples come from `SyntheticSource` (exact linear features, 16 target channels and
//! 1,520 distractor channels, 10 noisy rollouts of 100 steps), so the bench measures the
//! algorithm alone: min_u Q(s', u) through the closed-form servo, the alpha/b step and the
//! clarabel theta/b QP.
//!
//! Run: `cargo bench --bench fqi`. Set `FQI_BENCH_RESIDUAL=1` to also time one solve of the
//! residual QP formulation (slow: about 14 s per solve on the 2-core dev machine).

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use vs_dynamics::servo::{BoxMode, Theta};
use vs_fqi::fqi::{fqi_iterations, FqiParams, SampleSet};
use vs_fqi::qp::{QpFormulation, QpSettings, ThetaQp};
use vs_fqi::rollout::{Episode, PolicySpec, RolloutSource, SyntheticParams, SyntheticSource};

const N_CL: usize = 512 * 3;
const PAPER_SECONDS: f64 = 650.0;

fn conv4_3_sized_samples() -> SampleSet {
    let mut src = SyntheticSource::new(SyntheticParams {
        n_target: 16,
        n_distractor: N_CL - 16,
        feature_dim: 4,
        horizon: 100,
        fail_radius: 1e9, // full-length episodes: exactly 10 x 100 samples
        ..SyntheticParams::default()
    })
    .expect("synthetic source");
    let episodes: Vec<Episode> = (0..10).map(|i| Episode::new("train", i)).collect();
    let policy = PolicySpec::Servo {
        theta: Theta::ones(N_CL),
        mode: BoxMode::Clip,
    };
    let rollouts = src
        .rollouts(&policy, 0.2, 1, &episodes, true)
        .expect("rollouts");
    let samples = SampleSet::from_rollouts(N_CL, rollouts).expect("samples");
    assert_eq!(samples.len(), 1000);
    samples
}

fn bench_fqi(c: &mut Criterion) {
    let samples = conv4_3_sized_samples();
    let params = FqiParams::default();
    let theta0 = Theta::ones(N_CL);

    // one run with its breakdown, printed beside the paper's figure
    let start = Instant::now();
    let res = fqi_iterations(&samples, &theta0, &params).expect("FQI iterations");
    let total = start.elapsed().as_secs_f64();
    let qp_total: f64 = res.steps.iter().map(|s| s.qp.solve_time).sum();
    let ipm: Vec<u32> = res.steps.iter().map(|s| s.qp.iterations).collect();
    println!(
        "FQI K = {} on N = {} samples, |theta| = {}: {:.2} s (QP setup {:.2} s, QP solves {:.2} s, \
         interior-point iterations {:?}); paper: ~{PAPER_SECONDS} s ({:.0}x faster); goal <= 10 s",
        params.fqi_iters,
        samples.len(),
        N_CL + 4,
        total,
        res.qp_setup_time,
        qp_total,
        ipm,
        PAPER_SECONDS / total
    );
    println!(
        "QP settings: {:?}, tol_gap_abs = tol_gap_rel = tol_feas = {:e}",
        params.qp.formulation, params.qp.tol_gap_rel
    );

    if std::env::var_os("FQI_BENCH_RESIDUAL").is_some() {
        let phi = samples.phi_matrix();
        let q: Vec<f64> = samples
            .transitions()
            .iter()
            .map(|t| t.cost * 10.0)
            .collect();
        for formulation in [QpFormulation::Dense, QpFormulation::Residual] {
            let settings = QpSettings {
                formulation,
                ..QpSettings::default()
            };
            let t = Instant::now();
            let mut qp = ThetaQp::new(&phi, N_CL + 4, None, params.nu, &settings).expect("QP");
            let s = qp.solve(&q).expect("QP solve");
            println!(
                "one theta/b solve, {formulation:?}: {:.2} s total ({} iterations, objective {:.6e})",
                t.elapsed().as_secs_f64(),
                s.report.iterations,
                s.report.objective
            );
        }
    }

    let mut group = c.benchmark_group("fqi");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_millis(500));
    group.measurement_time(std::time::Duration::from_secs(20));
    group.bench_function("k10_n1000_theta1540", |b| {
        b.iter(|| fqi_iterations(&samples, &theta0, &params).expect("FQI iterations"))
    });
    group.finish();
}

criterion_group!(benches, bench_fqi);
criterion_main!(benches);
