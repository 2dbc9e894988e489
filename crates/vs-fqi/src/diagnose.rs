//! Why FQI learned what it did (issue 22's diagnostics): per sampling iteration, measured on
//! that iteration's samples and the Q-function FQI fitted to them.
//!
//! * The one-step Bellman residual, split into failure transitions and the others: a few
//!   failures (the car too close or out of view, cost multiplied by the steps left) can carry
//!   most of the squared error.
//! * The action-dependent share of Q's variance: with
//!   `A(s, u) = phi(s, u) . theta - min_u' phi(s, u') . theta` (>= 0, what Q says an action
//!   costs beyond the servo's), `Var(A) / Var(Q)` over the samples. Only A moves the servo.
//! * The Monte-Carlo correlation: the Pearson correlation of A(s_t, u_t) with the observed
//!   discounted return from t minus its ridge fit on a state-only baseline (1, psi(s)): do
//!   the rollouts' returns agree with Q about which actions were worse?

use serde::{Deserialize, Serialize};
use vs_dynamics::servo::servo_action;

use crate::baseline::FreeCoefficients;
use crate::params::FqiParams;
use crate::qp::dot;
use crate::rollout::phi_dot_theta;
use crate::samples::{QFit, SampleSet};
use crate::FqiError;

/// What [`diagnose`] measured on one sampling iteration's samples.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FqiDiagnostics {
    pub n_samples: usize,
    /// Transitions that ended their episode by failure.
    pub n_failures: usize,
    /// RMS one-step Bellman residual of the fitted Q over the failure transitions (0 if none)
    /// and over the others.
    pub bellman_rmse_failure: f64,
    pub bellman_rmse_other: f64,
    /// The failure transitions' share of the summed squared Bellman residual.
    pub bellman_failure_share: f64,
    /// Var(A) / Var(Q) over the samples (A: Q's action-dependent part).
    pub action_share: f64,
    /// Correlation of A(s_t, u_t) with the observed discounted return minus its state-only fit
    /// (0 when either is constant).
    pub mc_correlation: f64,
    /// alpha of the last FQI iteration, and the final bias b.
    pub alpha: f64,
    pub b: f64,
}

fn variance(x: &[f64]) -> f64 {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n
}

/// Pearson correlation; 0 when either side has no variance.
pub fn correlation(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx).powi(2);
        syy += (b - my).powi(2);
    }
    if sxx <= 0.0 || syy <= 0.0 {
        0.0
    } else {
        sxy / (sxx * syy).sqrt()
    }
}

/// The observed discounted return `sum_{j >= t} gamma^(j-t) c_j` to each transition's
/// episode end.
pub fn discounted_returns(samples: &SampleSet, gamma: f64) -> Vec<f64> {
    let trs = samples.transitions();
    let ends = samples.episode_ends();
    let mut g = vec![0.0; trs.len()];
    for t in (0..trs.len()).rev() {
        g[t] = trs[t].cost + if ends[t] == t { 0.0 } else { gamma * g[t + 1] };
    }
    g
}

/// The diagnostics of `fit`, the Q-function FQI fitted to `samples` under `params` (`alpha`:
/// its last FQI iteration's).
pub fn diagnose(
    samples: &SampleSet,
    fit: &QFit<'_>,
    alpha: f64,
    params: &FqiParams,
) -> Result<FqiDiagnostics, FqiError> {
    let n = samples.len();
    let n_cl = samples.n_cl();
    let theta = fit.theta;
    let residuals = samples.bellman_residuals(fit, params)?;
    let (mut sq_fail, mut sq_other, mut n_fail) = (0.0, 0.0, 0usize);
    for (tr, r) in samples.transitions().iter().zip(&residuals) {
        if tr.failure {
            sq_fail += r * r;
            n_fail += 1;
        } else {
            sq_other += r * r;
        }
    }
    let (w, lambda) = theta.split_at(n_cl);
    let lambda: [f64; 4] = std::array::from_fn(|j| lambda[j]);
    let psi = samples.psi_matrix(false);
    let mut adv = Vec::with_capacity(n);
    let mut q = Vec::with_capacity(n);
    for (i, tr) in samples.transitions().iter().enumerate() {
        let taken = dot(&tr.phi, theta);
        let u = servo_action(&tr.state, w, &lambda, params.mode)?;
        adv.push(taken - phi_dot_theta(&tr.state, w, &lambda, &u));
        let base = if fit.w.is_empty() {
            0.0
        } else {
            dot(&psi[i * n_cl..(i + 1) * n_cl], fit.w)
        };
        q.push(taken + base + fit.b);
    }
    let var_q = variance(&q);
    let action_share = if var_q > 0.0 {
        variance(&adv) / var_q
    } else {
        0.0
    };
    let returns = discounted_returns(samples, params.gamma);
    let state_fit = FreeCoefficients::new(&psi, n, params.nu.max(1e-6))?;
    let (b0, w0) = state_fit.coefficients(&returns);
    let excess: Vec<f64> = (0..n)
        .map(|i| returns[i] - b0 - dot(&psi[i * n_cl..(i + 1) * n_cl], &w0))
        .collect();
    Ok(FqiDiagnostics {
        n_samples: n,
        n_failures: n_fail,
        bellman_rmse_failure: if n_fail > 0 {
            (sq_fail / n_fail as f64).sqrt()
        } else {
            0.0
        },
        bellman_rmse_other: if n > n_fail {
            (sq_other / (n - n_fail) as f64).sqrt()
        } else {
            0.0
        },
        bellman_failure_share: if sq_fail + sq_other > 0.0 {
            sq_fail / (sq_fail + sq_other)
        } else {
            0.0
        },
        action_share,
        mc_correlation: correlation(&adv, &excess),
        alpha,
        b: fit.b,
    })
}
