//! FQI benchmark (SPEC section 5): K = 10 FQI iterations on 1,000 precomputed samples with a
//! conv4_3-sized theta (512 channels x 3 levels + 4 = 1,540 parameters). The paper reports
//! about 650 s for this workload; the goal here is <= 10 s.
//!
//! The samples come from `SyntheticSource` (exact linear features, 16 target channels and
//! 1,520 distractor channels, 10 noisy rollouts of 100 steps), so the bench measures the
//! algorithm alone: min_u Q(s', u) through the closed-form servo, the alpha/b step and the
//! clarabel theta/b QP.
//!
//! Run: `cargo bench --bench fqi`. Set `FQI_BENCH_COMPARE=1` to also time the K = 10 run with
//! the previous QP defaults (full `Dense` formulation, tolerances 1e-7, clarabel's
//! equilibration on; about 20 s on the 2-core dev machine) and to check both, a K = 10 run
//! and one theta/b solve, against full `Dense` solves at tolerance 1e-10. Set `FQI_BENCH_RESIDUAL=1` to also time one solve of
//! the residual QP formulation (slow: about 14 s per solve).

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use vs_dynamics::servo::{BoxMode, Theta};
use vs_fqi::fqi::{fqi_iterations, FqiIterations, FqiParams, SampleSet};
use vs_fqi::qp::{fit_alpha_bias, QpFormulation, QpSettings, ThetaQp};
use vs_fqi::rollout::{PolicySpec, RolloutSource, SyntheticParams, SyntheticSource};
use vs_protocol::{CarSet, Episode};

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
    let episodes: Vec<Episode> = (0..10).map(|i| Episode::new(CarSet::Train, i)).collect();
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

/// The QP settings before the working-set formulation became the default.
fn previous_qp_settings() -> QpSettings {
    QpSettings {
        formulation: QpFormulation::Dense,
        tol_gap_abs: 1e-7,
        tol_gap_rel: 1e-7,
        tol_feas: 1e-7,
        equilibrate: true,
        ..QpSettings::default()
    }
}

/// One timed K-iteration run.
fn timed_run(samples: &SampleSet, theta0: &Theta, params: &FqiParams) -> (FqiIterations, f64) {
    let start = Instant::now();
    let res = fqi_iterations(samples, theta0, params).expect("FQI iterations");
    (res, start.elapsed().as_secs_f64())
}

/// The first FQI iteration's targets q from theta0 (as `fqi_iterations` builds them).
fn first_targets(samples: &SampleSet, theta0: &Theta, params: &FqiParams) -> Vec<f64> {
    let (n, theta) = (samples.len(), theta0.to_vec());
    let (mut pred, mut v) = (vec![0.0; n], vec![0.0; n]);
    samples.predictions(&theta, &mut pred).expect("predictions");
    samples
        .next_values(&theta, params.mode, &mut v)
        .expect("next values");
    let cost: Vec<f64> = samples.transitions().iter().map(|t| t.cost).collect();
    let g = vec![params.gamma; n];
    let reg = params.nu * theta.iter().map(|t| t * t).sum::<f64>();
    let ab = fit_alpha_bias(&pred, &v, &cost, &g, reg).expect("alpha/b step");
    (0..n)
        .map(|i| cost[i] + g[i] * (ab.alpha * v[i] + ab.b))
        .collect()
}

fn bench_fqi(c: &mut Criterion) {
    let samples = conv4_3_sized_samples();
    let params = FqiParams::default();
    let theta0 = Theta::ones(N_CL);

    // one run with its breakdown, printed beside the paper's figure
    let (res, total) = timed_run(&samples, &theta0, &params);
    let qp_total: f64 = res.steps.iter().map(|s| s.qp.solve_time).sum();
    let ipm: Vec<u32> = res.steps.iter().map(|s| s.qp.iterations).collect();
    let sets: Vec<(u32, usize)> = res
        .steps
        .iter()
        .map(|s| (s.qp.rounds, s.qp.working_set))
        .collect();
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
        "QP settings: {:?} (clarabel rounds, final working set per solve: {sets:?}), \
         tol_gap_abs = tol_gap_rel = tol_feas = {:e}",
        params.qp.formulation, params.qp.tol_gap_rel
    );

    if std::env::var_os("FQI_BENCH_COMPARE").is_some() {
        let previous = FqiParams {
            qp: previous_qp_settings(),
            ..params.clone()
        };
        let (prev, prev_total) = timed_run(&samples, &theta0, &previous);
        println!(
            "same samples, previous QP defaults (full Dense, tol 1e-7, equilibration): {:.2} s \
             vs {:.2} s now",
            prev_total, total
        );
        let tight = QpSettings {
            formulation: QpFormulation::Dense,
            tol_gap_abs: 1e-10,
            tol_gap_rel: 1e-10,
            tol_feas: 1e-10,
            ..QpSettings::default()
        };
        let reference_params = FqiParams {
            qp: tight.clone(),
            ..params.clone()
        };
        let (reference_run, _) = timed_run(&samples, &theta0, &reference_params);
        let theta_err = |r: &FqiIterations| {
            let (a, b) = (r.theta.to_vec(), reference_run.theta.to_vec());
            let d: f64 = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum();
            (d / b.iter().map(|y| y * y).sum::<f64>()).sqrt()
        };
        println!(
            "final Bellman RMSE: now {:.6e}, previous {:.6e}, full Dense at 1e-10 {:.6e}; \
             |theta - theta_ref| / |theta_ref|: now {:.1e}, previous {:.1e}",
            res.bellman_rmse,
            prev.bellman_rmse,
            reference_run.bellman_rmse,
            theta_err(&res),
            theta_err(&prev)
        );
        // one theta/b solve of each against a tight full solve of the same QP
        let phi = samples.phi_matrix();
        let q = first_targets(&samples, &theta0, &params);
        let solve = |s: &QpSettings| {
            ThetaQp::new(&phi, N_CL + 4, None, params.nu, s)
                .expect("QP")
                .solve(&q)
                .expect("QP solve")
        };
        let reference = solve(&tight).report.objective;
        for (name, s) in [
            ("now", params.qp.clone()),
            ("previous", previous_qp_settings()),
        ] {
            let st = solve(&s);
            println!(
                "first theta/b solve, {name}: objective {:.10e}, relative to the 1e-10 reference \
                 {:+.1e} ({} interior-point iterations, {:.3} s)",
                st.report.objective,
                (st.report.objective - reference) / reference,
                st.report.iterations,
                st.report.solve_time
            );
        }
    }

    if std::env::var_os("FQI_BENCH_RESIDUAL").is_some() {
        let phi = samples.phi_matrix();
        let q: Vec<f64> = samples
            .transitions()
            .iter()
            .map(|t| t.cost * 10.0)
            .collect();
        for formulation in [
            QpFormulation::WorkingSet,
            QpFormulation::Dense,
            QpFormulation::Residual,
        ] {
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
