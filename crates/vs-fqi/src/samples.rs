//! The samples FQI learns from ([`SampleSet`]), the Q-function fitted to them ([`QFit`]) and
//! what both compute: phi . theta, min_u Q(s', u) through the servo, psi(s) of the state-only
//! baseline, episode boundaries, Bellman residuals.

use rayon::prelude::*;
use vs_dynamics::servo::{servo_action, BoxMode, ACTION_DIM};
use vs_protocol::FromInput;

use crate::params::FqiParams;
use crate::qp::dot;
use crate::rollout::{phi_dot_theta, Rollout, Transition};
use crate::{check_finite, FqiError};

/// The samples of one sampling iteration, validated once.
#[derive(Clone, Debug)]
pub struct SampleSet {
    n_cl: usize,
    transitions: Vec<Transition>,
}

impl SampleSet {
    /// Check every transition's sizes and values against `n_cl`.
    pub fn new(n_cl: usize, transitions: Vec<Transition>) -> Result<Self, FqiError> {
        if transitions.is_empty() {
            return Err(FqiError::empty("FQI samples"));
        }
        for tr in &transitions {
            if tr.phi.len() != n_cl + ACTION_DIM {
                return Err(FqiError::shape(
                    "transition phi (n_cl + 4)",
                    n_cl + ACTION_DIM,
                    tr.phi.len(),
                ));
            }
            if tr.next.len() != n_cl {
                return Err(FqiError::shape(
                    "transition next-state terms (n_cl)",
                    n_cl,
                    tr.next.len(),
                ));
            }
            if tr.state.len() != n_cl {
                return Err(FqiError::shape(
                    "transition state terms (n_cl)",
                    n_cl,
                    tr.state.len(),
                ));
            }
            check_finite("transition phi", &tr.phi)?;
            check_finite("transition cost", &[tr.cost])?;
            for t in &tr.next {
                check_finite("transition next-state terms", &[t.zz])?;
                check_finite("transition next-state terms", &t.jz)?;
                check_finite("transition next-state terms", &t.jj)?;
            }
            for t in &tr.state {
                check_finite("transition state terms", &[t.zz])?;
                check_finite("transition state terms", &t.jz)?;
                check_finite("transition state terms", &t.jj)?;
            }
        }
        Ok(Self { n_cl, transitions })
    }

    /// All recorded transitions of `rollouts`, in order.
    pub fn from_rollouts(n_cl: usize, rollouts: Vec<Rollout>) -> Result<Self, FqiError> {
        let transitions: Vec<Transition> =
            rollouts.into_iter().flat_map(|r| r.transitions).collect();
        Self::new(n_cl, transitions)
    }

    /// `earlier`'s transitions (if any) followed by these, without checking either again.
    pub fn after(self, earlier: Option<SampleSet>) -> Result<Self, FqiError> {
        let Some(mut pool) = earlier else {
            return Ok(self);
        };
        if pool.n_cl != self.n_cl {
            return Err(FqiError::shape(
                "FQI samples: n_cl of the samples appended",
                pool.n_cl,
                self.n_cl,
            ));
        }
        pool.transitions.extend(self.transitions);
        Ok(pool)
    }

    pub fn len(&self) -> usize {
        self.transitions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }

    pub fn n_cl(&self) -> usize {
        self.n_cl
    }

    pub fn transitions(&self) -> &[Transition] {
        &self.transitions
    }

    /// Phi, row-major N x |theta|.
    pub fn phi_matrix(&self) -> Vec<f64> {
        let mut phi = Vec::with_capacity(self.len() * (self.n_cl + ACTION_DIM));
        for tr in &self.transitions {
            phi.extend_from_slice(&tr.phi);
        }
        phi
    }

    /// psi(s) of the state-only baseline, row-major N x n_cl: the feature errors before
    /// acting, `|z_k|^2 / |y_k|` (`next`: of s' instead of s).
    pub fn psi_matrix(&self, next: bool) -> Vec<f64> {
        let mut psi = Vec::with_capacity(self.len() * self.n_cl);
        for tr in &self.transitions {
            let terms = if next { &tr.next } else { &tr.state };
            psi.extend(terms.iter().map(|t| t.zz));
        }
        psi
    }

    /// For each transition, the index of the last transition of its episode (episodes are
    /// consecutive runs of transitions, each ended by `done` or by the end of the set).
    pub fn episode_ends(&self) -> Vec<usize> {
        let n = self.len();
        let mut ends = vec![n - 1; n];
        let mut end = n - 1;
        for i in (0..n).rev() {
            if self.transitions[i].done {
                end = i;
            }
            ends[i] = end;
        }
        ends
    }

    /// Error unless `theta` has |theta| = n_cl + 4 entries and `out` one slot per sample.
    fn check_lengths(&self, theta: &[f64], out: usize) -> Result<(), FqiError> {
        if theta.len() != self.n_cl + ACTION_DIM {
            return Err(FqiError::shape(
                "FQI samples: theta (n_cl + 4)",
                self.n_cl + ACTION_DIM,
                theta.len(),
            ));
        }
        if out != self.len() {
            return Err(FqiError::shape(
                "FQI samples: output buffer (one value per sample)",
                self.len(),
                out,
            ));
        }
        Ok(())
    }

    /// V'_i = min_u phi(s'_i, u) . theta (the servo's argmin, `mode` as the policy) into `out`.
    pub fn next_values(
        &self,
        theta: &[f64],
        mode: BoxMode,
        out: &mut [f64],
    ) -> Result<(), FqiError> {
        self.check_lengths(theta, out.len())?;
        let (w, lam) = theta.split_at(self.n_cl);
        let lambda: [f64; 4] = std::array::from_fn(|j| lam[j]);
        out.par_iter_mut()
            .zip(self.transitions.par_iter())
            .try_for_each(|(v, tr)| {
                let u = servo_action(&tr.next, w, &lambda, mode)?;
                *v = phi_dot_theta(&tr.next, w, &lambda, &u);
                Ok(())
            })
    }

    /// P_i = phi(s_i, u_i) . theta into `out`.
    pub fn predictions(&self, theta: &[f64], out: &mut [f64]) -> Result<(), FqiError> {
        self.check_lengths(theta, out.len())?;
        out.par_iter_mut()
            .zip(self.transitions.par_iter())
            .for_each(|(p, tr)| *p = dot(&tr.phi, theta));
        Ok(())
    }

    /// sqrt(1/N sum (Q(s,u) - c - g min_u Q(s', u))^2) of Q = phi . theta + b.
    pub fn bellman_rmse(&self, theta: &[f64], b: f64, params: &FqiParams) -> Result<f64, FqiError> {
        self.bellman_rmse_of(&QFit { theta, w: &[], b }, params)
    }

    /// The one-step Bellman residuals `Q(s,u) - c - g min_u Q(s', u)` of `q`, per sample.
    pub fn bellman_residuals(
        &self,
        q: &QFit<'_>,
        params: &FqiParams,
    ) -> Result<Vec<f64>, FqiError> {
        let n = self.len();
        let (mut p, mut v) = (vec![0.0; n], vec![0.0; n]);
        self.predictions(q.theta, &mut p)?;
        self.next_values(q.theta, params.mode, &mut v)?;
        if !q.w.is_empty() {
            if q.w.len() != self.n_cl {
                return Err(FqiError::shape(
                    "FQI samples: baseline weights w (n_cl)",
                    self.n_cl,
                    q.w.len(),
                ));
            }
            let (mut base, mut base_next) = (vec![0.0; n], vec![0.0; n]);
            rows_dot(&self.psi_matrix(false), q.w, &mut base);
            rows_dot(&self.psi_matrix(true), q.w, &mut base_next);
            for i in 0..n {
                p[i] += base[i];
                v[i] += base_next[i];
            }
        }
        Ok(self
            .transitions
            .iter()
            .enumerate()
            .map(|(i, tr)| {
                let g = discount(tr, params);
                p[i] + q.b - tr.cost - g * (v[i] + q.b)
            })
            .collect())
    }

    /// [`SampleSet::bellman_rmse`] of a Q-function with a state-only baseline.
    pub fn bellman_rmse_of(&self, q: &QFit<'_>, params: &FqiParams) -> Result<f64, FqiError> {
        let r = self.bellman_residuals(q, params)?;
        let sq: f64 = r.iter().map(|x| x * x).sum();
        Ok((sq / self.len() as f64).sqrt())
    }
}

/// A fitted Q-function `Q(s, u) = phi(s, u) . theta + psi(s) . w + b` (`w` empty: no
/// state-only baseline).
#[derive(Clone, Copy, Debug)]
pub struct QFit<'a> {
    pub theta: &'a [f64],
    pub w: &'a [f64],
    pub b: f64,
}

pub(crate) fn discount(tr: &Transition, params: &FqiParams) -> f64 {
    if params.targets.mask_terminal && tr.failure {
        0.0
    } else {
        params.gamma
    }
}

/// `sum_j row_j w_j` for each row of row-major `m` (empty `w`: zeros).
pub(crate) fn rows_dot(m: &[f64], w: &[f64], out: &mut [f64]) {
    if w.is_empty() {
        out.fill(0.0);
        return;
    }
    for (o, row) in out.iter_mut().zip(m.chunks_exact(w.len())) {
        *o = dot(row, w);
    }
}
