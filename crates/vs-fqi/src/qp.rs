//! The two solves of one FQI iteration (SPEC section 5, paper eqs. 5 and 6).
//!
//! * [`fit_alpha_bias`]: with theta fixed, fit a scale alpha >= 0 and a bias b shared by the
//!   current and the target Q. With `P_i = phi(s_i, u_i) . theta`, `V_i = min_u phi(s'_i, u) .
//!   theta` and per-sample discount `g_i` (gamma, or 0 for a masked terminal transition), the
//!   Bellman residual of `Q_{alpha theta, b}` is
//!   `r_i = alpha (P_i - g_i V_i) + (1 - g_i) b - c_i`, so the problem
//!   `min_{alpha >= 0, b} 1/N sum r_i^2 + nu alpha^2 |theta|^2` is a 2-variable least squares.
//! * [`ThetaQp`]: `min_{theta >= 0, b} 1/N |Phi theta + beta b - q|^2 + nu |theta|^2`, a QP
//!   solved with clarabel. Phi is the same for all K FQI iterations of a sampling iteration,
//!   so the solver is built once and only the targets q change between solves.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use serde::{Deserialize, Serialize};

use crate::{check_finite, FqiError};

/// Result of the alpha/b step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlphaBias {
    /// Scale applied to theta, >= 0.
    pub alpha: f64,
    /// Bias of both the current and the target Q.
    pub b: f64,
    /// True when the unconstrained optimum had alpha < 0 and alpha was fixed at 0.
    pub alpha_clamped: bool,
    /// Root mean square Bellman residual at (alpha, b): sqrt(1/N sum r_i^2).
    pub bellman_rmse: f64,
}

/// The alpha/b step (paper eq. 5), in closed form.
///
/// * `pred[i]` = phi(s_i, u_i) . theta, `next_value[i]` = min_u phi(s'_i, u) . theta,
/// * `cost[i]` = c_i, `discount[i]` = g_i in [0, 1) (gamma, or 0 for a masked terminal),
/// * `reg` = nu |theta|^2 (the penalty on the scaled theta is `reg * alpha^2`).
///
/// With `a_i = P_i - g_i V_i` and `d_i = 1 - g_i` the normal equations are
/// `[a.a + N reg, a.d; a.d, d.d] [alpha; b] = [a.c; d.c]`. The problem is convex, so when their
/// solution has alpha < 0 the constrained optimum lies on alpha = 0, where b = d.c / d.d
/// (= mean(c) / (1 - gamma) without masking). If the 2x2 system is singular (reg = 0 and `a`
/// proportional to `d`), every point of a line is optimal; alpha = 1 (theta unchanged) is taken.
pub fn fit_alpha_bias(
    pred: &[f64],
    next_value: &[f64],
    cost: &[f64],
    discount: &[f64],
    reg: f64,
) -> Result<AlphaBias, FqiError> {
    let n = pred.len();
    if n == 0 {
        return Err(FqiError::Empty("alpha/b step: no samples"));
    }
    for (what, len) in [
        ("alpha/b step: next_value", next_value.len()),
        ("alpha/b step: cost", cost.len()),
        ("alpha/b step: discount", discount.len()),
    ] {
        if len != n {
            return Err(FqiError::Shape {
                what,
                expected: n,
                found: len,
            });
        }
    }
    check_finite("alpha/b step: pred", pred)?;
    check_finite("alpha/b step: next_value", next_value)?;
    check_finite("alpha/b step: cost", cost)?;
    if let Some(i) = discount.iter().position(|g| !(0.0..1.0).contains(g)) {
        return Err(FqiError::InvalidParam {
            name: "discount",
            value: format!("{} (sample {i})", discount[i]),
            reason: "each discount must lie in [0, 1)",
        });
    }
    if !reg.is_finite() || reg < 0.0 {
        return Err(FqiError::InvalidParam {
            name: "reg",
            value: reg.to_string(),
            reason: "nu |theta|^2 must be finite and >= 0",
        });
    }
    let (mut aa, mut ad, mut dd, mut ac, mut dc) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..n {
        let a = pred[i] - discount[i] * next_value[i];
        let d = 1.0 - discount[i];
        aa += a * a;
        ad += a * d;
        dd += d * d;
        ac += a * cost[i];
        dc += d * cost[i];
    }
    let nf = n as f64;
    let h00 = aa + nf * reg;
    let det = h00 * dd - ad * ad;
    let (alpha, b) = if det <= 1e-12 * h00.max(f64::MIN_POSITIVE) * dd {
        (1.0, (dc - ad) / dd)
    } else {
        ((dd * ac - ad * dc) / det, (h00 * dc - ad * ac) / det)
    };
    let clamped = alpha < 0.0;
    let (alpha, b) = if clamped { (0.0, dc / dd) } else { (alpha, b) };
    if !(alpha.is_finite() && b.is_finite()) {
        return Err(FqiError::NonFinite {
            what: "alpha/b step: solution",
            index: 0,
            value: if alpha.is_finite() { b } else { alpha },
        });
    }
    let mut sq = 0.0;
    for i in 0..n {
        let r = alpha * (pred[i] - discount[i] * next_value[i]) + (1.0 - discount[i]) * b - cost[i];
        sq += r * r;
    }
    Ok(AlphaBias {
        alpha,
        b,
        alpha_clamped: clamped,
        bellman_rmse: (sq / nf).sqrt(),
    })
}

/// How the theta/b QP is handed to clarabel.
///
/// Measured on the FQI benchmark problem (N = 1000 samples, |theta| = 1540, 2 shared cores,
/// see benches/fqi.rs): `Dense` about 1.1-2 s per solve, `Residual` about 14 s per solve.
/// The residual form has the smaller Schur complement (N x N) on paper, but in the KKT matrix
/// every theta_j is its own elimination-tree leaf, so the sparse LDL applies it as n rank-1
/// updates instead of one dense factorization; `Dense` hands it one dense supernode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum QpFormulation {
    /// Variables (theta, b) with the dense Hessian `Phi^T Phi / N + nu I` in P: one dense
    /// (n + 1) x (n + 1) factorization per interior-point iteration. Between FQI iterations only
    /// the linear term changes.
    #[default]
    Dense,
    /// Variables (theta, b, r) with the residual `r = Phi theta + beta b - q` as an equality
    /// constraint: P is diagonal and Phi sits only in the constraint matrix. Between FQI
    /// iterations only the constraint right-hand side changes.
    Residual,
}

/// Settings of the theta/b QP. The tolerances are clarabel's (on its scaled problem).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QpSettings {
    /// Which problem clarabel sees.
    pub formulation: QpFormulation,
    /// Scale each column of Phi to unit root mean square before solving (theta is unscaled
    /// on return). Clarabel equilibrates too; this removes the large spread between feature
    /// error columns and the u_j^2 columns up front.
    pub scale_columns: bool,
    /// Absolute duality gap tolerance.
    pub tol_gap_abs: f64,
    /// Relative duality gap tolerance.
    pub tol_gap_rel: f64,
    /// Primal/dual feasibility tolerance.
    pub tol_feas: f64,
    /// Interior-point iteration limit.
    pub max_iter: u32,
    /// Iterative refinement of each KKT solve: step limit and relative / absolute tolerance.
    /// Each step costs a multiply with the KKT matrix and a triangular solve.
    pub refine_max_iter: u32,
    pub refine_reltol: f64,
    pub refine_abstol: f64,
    /// Clarabel's direct KKT solver: "faer" (supernodal, multithreaded) or "qdldl".
    pub direct_solve_method: String,
    /// Threads for the faer KKT solver; 0 lets it choose.
    pub max_threads: u32,
}

impl Default for QpSettings {
    /// Dense formulation, column scaling, faer, and tolerances of 1e-7 (clarabel's own
    /// default is 1e-8): the fitted theta is a regression estimate from noisy samples.
    fn default() -> Self {
        Self {
            formulation: QpFormulation::Dense,
            scale_columns: true,
            tol_gap_abs: 1e-7,
            tol_gap_rel: 1e-7,
            tol_feas: 1e-7,
            max_iter: 100,
            refine_max_iter: 10,
            refine_reltol: 1e-13,
            refine_abstol: 1e-12,
            direct_solve_method: "faer".to_string(),
            max_threads: 0,
        }
    }
}

/// Why clarabel stopped (mirrors `clarabel::solver::SolverStatus`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum QpStatus {
    Unsolved,
    Solved,
    AlmostSolved,
    PrimalInfeasible,
    DualInfeasible,
    AlmostPrimalInfeasible,
    AlmostDualInfeasible,
    MaxIterations,
    MaxTime,
    NumericalError,
    InsufficientProgress,
    CallbackTerminated,
}

impl From<SolverStatus> for QpStatus {
    fn from(s: SolverStatus) -> Self {
        match s {
            SolverStatus::Unsolved => Self::Unsolved,
            SolverStatus::Solved => Self::Solved,
            SolverStatus::AlmostSolved => Self::AlmostSolved,
            SolverStatus::PrimalInfeasible => Self::PrimalInfeasible,
            SolverStatus::DualInfeasible => Self::DualInfeasible,
            SolverStatus::AlmostPrimalInfeasible => Self::AlmostPrimalInfeasible,
            SolverStatus::AlmostDualInfeasible => Self::AlmostDualInfeasible,
            SolverStatus::MaxIterations => Self::MaxIterations,
            SolverStatus::MaxTime => Self::MaxTime,
            SolverStatus::NumericalError => Self::NumericalError,
            SolverStatus::InsufficientProgress => Self::InsufficientProgress,
            SolverStatus::CallbackTerminated => Self::CallbackTerminated,
        }
    }
}

impl QpStatus {
    /// Whether the solution can be used (full or reduced accuracy).
    pub fn is_solved(self) -> bool {
        matches!(self, Self::Solved | Self::AlmostSolved)
    }
}

/// What one theta/b solve reported.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QpReport {
    pub status: QpStatus,
    /// Interior-point iterations.
    pub iterations: u32,
    /// Wall-clock seconds of the clarabel solve (setup excluded; see [`ThetaQp::setup_time`]).
    pub solve_time: f64,
    /// 1/N |Phi theta + beta b - q|^2 + nu |theta|^2 at the returned (theta, b), original units.
    pub objective: f64,
}

/// Solution of the theta/b step.
#[derive(Clone, Debug, PartialEq)]
pub struct ThetaStep {
    /// theta >= 0 (interior-point round-off below zero is clipped).
    pub theta: Vec<f64>,
    pub b: f64,
    pub report: QpReport,
}

/// The theta/b QP of paper eq. 6 for one fixed feature matrix Phi, re-solvable for new targets.
pub struct ThetaQp {
    n_samples: usize,
    n_params: usize,
    nu: f64,
    /// Phi, row-major N x n, unscaled (for the objective in original units).
    phi: Vec<f64>,
    beta: Vec<f64>,
    /// theta_j = col_scale[j] * t_j, t the solver's variable.
    col_scale: Vec<f64>,
    formulation: QpFormulation,
    solver: DefaultSolver<f64>,
    /// Scratch for the right-hand side / linear term handed to clarabel.
    rhs: Vec<f64>,
    setup_time: f64,
}

impl ThetaQp {
    /// Build the QP for `phi` (row-major, `n_samples x n_params`), bias coefficients `beta`
    /// (`None` = all ones, i.e. Q = phi . theta + b) and ridge weight `nu >= 0`.
    pub fn new(
        phi: &[f64],
        n_params: usize,
        beta: Option<&[f64]>,
        nu: f64,
        settings: &QpSettings,
    ) -> Result<Self, FqiError> {
        let start = std::time::Instant::now();
        if n_params == 0 {
            return Err(FqiError::Empty("theta/b QP: no parameters"));
        }
        if phi.is_empty() {
            return Err(FqiError::Empty("theta/b QP: no samples"));
        }
        if !phi.len().is_multiple_of(n_params) {
            return Err(FqiError::Shape {
                what: "theta/b QP: phi length (multiple of n_params)",
                expected: (phi.len() / n_params + 1) * n_params,
                found: phi.len(),
            });
        }
        let n_samples = phi.len() / n_params;
        check_finite("theta/b QP: phi", phi)?;
        let beta = match beta {
            Some(b) if b.len() != n_samples => {
                return Err(FqiError::Shape {
                    what: "theta/b QP: beta",
                    expected: n_samples,
                    found: b.len(),
                })
            }
            Some(b) => {
                check_finite("theta/b QP: beta", b)?;
                b.to_vec()
            }
            None => vec![1.0; n_samples],
        };
        if !nu.is_finite() || nu < 0.0 {
            return Err(FqiError::InvalidParam {
                name: "nu",
                value: nu.to_string(),
                reason: "the ridge weight must be finite and >= 0",
            });
        }
        let col_scale: Vec<f64> = (0..n_params)
            .map(|j| {
                if !settings.scale_columns {
                    return 1.0;
                }
                let ms = (0..n_samples)
                    .map(|i| phi[i * n_params + j].powi(2))
                    .sum::<f64>()
                    / n_samples as f64;
                if ms > 1e-300 {
                    1.0 / ms.sqrt()
                } else {
                    1.0
                }
            })
            .collect();
        let clarabel_settings = clarabel_settings(settings)?;
        let (n, m) = (n_params, n_samples);
        let nnf = m as f64 * nu;
        let zeros_q;
        let solver = match settings.formulation {
            QpFormulation::Residual => {
                // x = (t [n], b, r [m]); minimise N/2 * objective = 1/2 |r|^2 + N nu/2 |S t|^2
                // s.t. Phi S t + beta b - r = q (zero cone), -t <= 0 (nonnegative cone).
                let nx = n + 1 + m;
                let p_diag: Vec<f64> = (0..n)
                    .map(|j| nnf * col_scale[j] * col_scale[j])
                    .chain(std::iter::once(0.0))
                    .chain(std::iter::repeat_n(1.0, m))
                    .collect();
                let p = diagonal_csc(&p_diag);
                let mut colptr = Vec::with_capacity(nx + 1);
                let mut rowval = Vec::with_capacity(n * (m + 1) + 2 * m);
                let mut nzval = Vec::with_capacity(n * (m + 1) + 2 * m);
                colptr.push(0);
                for j in 0..n {
                    for i in 0..m {
                        rowval.push(i);
                        nzval.push(phi[i * n + j] * col_scale[j]);
                    }
                    rowval.push(m + j);
                    nzval.push(-1.0);
                    colptr.push(rowval.len());
                }
                for (i, &bi) in beta.iter().enumerate() {
                    rowval.push(i);
                    nzval.push(bi);
                }
                colptr.push(rowval.len());
                for i in 0..m {
                    rowval.push(i);
                    nzval.push(-1.0);
                    colptr.push(rowval.len());
                }
                let a = CscMatrix::new(m + n, nx, colptr, rowval, nzval);
                zeros_q = vec![0.0; nx];
                let rhs = vec![0.0; m + n];
                let cones = [
                    SupportedConeT::ZeroConeT(m),
                    SupportedConeT::NonnegativeConeT(n),
                ];
                DefaultSolver::new(&p, &zeros_q, &a, &rhs, &cones, clarabel_settings)
            }
            QpFormulation::Dense => {
                // x = (t [n], b); M = [Phi S, beta]; minimise 1/2 |M x - q|^2 + N nu/2 |S t|^2
                // = 1/2 x^T (M^T M + diag) x - (M^T q)^T x, s.t. -t <= 0.
                let nx = n + 1;
                let mm = faer::Mat::<f64>::from_fn(m, nx, |i, j| {
                    if j < n {
                        phi[i * n + j] * col_scale[j]
                    } else {
                        beta[i]
                    }
                });
                let mut g = faer::Mat::<f64>::zeros(nx, nx);
                faer::linalg::matmul::matmul(
                    &mut g,
                    faer::Accum::Replace,
                    mm.transpose(),
                    &mm,
                    1.0,
                    faer::Par::rayon(0),
                );
                for j in 0..n {
                    g[(j, j)] += nnf * col_scale[j] * col_scale[j];
                }
                let mut colptr = Vec::with_capacity(nx + 1);
                let mut rowval = Vec::with_capacity(nx * (nx + 1) / 2);
                let mut nzval = Vec::with_capacity(nx * (nx + 1) / 2);
                colptr.push(0);
                for j in 0..nx {
                    for i in 0..=j {
                        rowval.push(i);
                        nzval.push(g[(i, j)]);
                    }
                    colptr.push(rowval.len());
                }
                let p = CscMatrix::new(nx, nx, colptr, rowval, nzval);
                let a = CscMatrix::new(
                    n,
                    nx,
                    (0..=nx).map(|j| j.min(n)).collect(),
                    (0..n).collect(),
                    vec![-1.0; n],
                );
                zeros_q = vec![0.0; nx];
                let rhs = vec![0.0; n];
                let cones = [SupportedConeT::NonnegativeConeT(n)];
                DefaultSolver::new(&p, &zeros_q, &a, &rhs, &cones, clarabel_settings)
            }
        }
        .map_err(|e| FqiError::QpSetup {
            context: "theta/b QP",
            message: e.to_string(),
        })?;
        let rhs = match settings.formulation {
            QpFormulation::Residual => vec![0.0; m + n],
            QpFormulation::Dense => vec![0.0; n + 1],
        };
        Ok(Self {
            n_samples,
            n_params,
            nu,
            phi: phi.to_vec(),
            beta,
            col_scale,
            formulation: settings.formulation,
            solver,
            rhs,
            setup_time: start.elapsed().as_secs_f64(),
        })
    }

    /// Number of samples N (rows of Phi).
    pub fn n_samples(&self) -> usize {
        self.n_samples
    }

    /// Number of parameters n = |theta| (columns of Phi).
    pub fn n_params(&self) -> usize {
        self.n_params
    }

    /// Seconds spent building the solver (scaling, KKT structure, symbolic factorization).
    pub fn setup_time(&self) -> f64 {
        self.setup_time
    }

    /// 1/N |Phi theta + beta b - q|^2 + nu |theta|^2.
    pub fn objective(&self, theta: &[f64], b: f64, q: &[f64]) -> f64 {
        let n = self.n_params;
        let data: f64 = (0..self.n_samples)
            .map(|i| {
                let row = &self.phi[i * n..(i + 1) * n];
                let r = dot(row, theta) + self.beta[i] * b - q[i];
                r * r
            })
            .sum();
        data / self.n_samples as f64 + self.nu * dot(theta, theta)
    }

    /// Solve for targets `q` (length N). Fails with the clarabel status unless it is
    /// `Solved` or `AlmostSolved`.
    pub fn solve(&mut self, q: &[f64]) -> Result<ThetaStep, FqiError> {
        if q.len() != self.n_samples {
            return Err(FqiError::Shape {
                what: "theta/b QP: targets q",
                expected: self.n_samples,
                found: q.len(),
            });
        }
        check_finite("theta/b QP: targets q", q)?;
        let (n, m) = (self.n_params, self.n_samples);
        // Solve for b - shift against q - shift beta, shift = beta.q / beta.beta: the same
        // problem, but the targets' common level (large: Q ~ c / (1 - gamma)) no longer sits in
        // the solver's objective, where it would swamp the relative duality-gap tolerance.
        let shift = dot(&self.beta, q) / dot(&self.beta, &self.beta);
        let update = match self.formulation {
            QpFormulation::Residual => {
                for ((r, &qi), &bi) in self.rhs[..m].iter_mut().zip(q).zip(&self.beta) {
                    *r = qi - shift * bi;
                }
                self.rhs[m..].fill(0.0);
                self.solver.update_b(&self.rhs)
            }
            QpFormulation::Dense => {
                // linear term -(M^T q)
                self.rhs.fill(0.0);
                for (i, &qi) in q.iter().enumerate() {
                    let qc = qi - shift * self.beta[i];
                    let row = &self.phi[i * n..(i + 1) * n];
                    for ((r, &x), &sc) in self.rhs[..n].iter_mut().zip(row).zip(&self.col_scale) {
                        *r -= x * sc * qc;
                    }
                    self.rhs[n] -= self.beta[i] * qc;
                }
                self.solver.update_q(&self.rhs)
            }
        };
        update.map_err(|e| FqiError::QpSetup {
            context: "theta/b QP: updating targets",
            message: e.to_string(),
        })?;
        let started = std::time::Instant::now();
        self.solver.solve();
        let solve_time = started.elapsed().as_secs_f64();
        let sol = &self.solver.solution;
        let status = QpStatus::from(sol.status);
        if !status.is_solved() {
            return Err(FqiError::QpFailed {
                context: "theta/b QP",
                status,
                iterations: sol.iterations,
            });
        }
        let theta: Vec<f64> = (0..n)
            .map(|j| (sol.x[j] * self.col_scale[j]).max(0.0))
            .collect();
        let b = sol.x[n] + shift;
        check_finite("theta/b QP: solution theta", &theta)?;
        check_finite("theta/b QP: solution b", &[b])?;
        let iterations = sol.iterations;
        let objective = self.objective(&theta, b, q);
        Ok(ThetaStep {
            theta,
            b,
            report: QpReport {
                status,
                iterations,
                solve_time,
                objective,
            },
        })
    }
}

fn clarabel_settings(s: &QpSettings) -> Result<DefaultSettings<f64>, FqiError> {
    for (name, v) in [
        ("tol_gap_abs", s.tol_gap_abs),
        ("tol_gap_rel", s.tol_gap_rel),
        ("tol_feas", s.tol_feas),
        ("refine_reltol", s.refine_reltol),
        ("refine_abstol", s.refine_abstol),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(FqiError::InvalidParam {
                name,
                value: v.to_string(),
                reason: "tolerances must be finite and > 0",
            });
        }
    }
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false) // data updates are refused after presolve
        .tol_gap_abs(s.tol_gap_abs)
        .tol_gap_rel(s.tol_gap_rel)
        .tol_feas(s.tol_feas)
        .max_iter(s.max_iter)
        .iterative_refinement_max_iter(s.refine_max_iter)
        .iterative_refinement_reltol(s.refine_reltol)
        .iterative_refinement_abstol(s.refine_abstol)
        .direct_solve_method(s.direct_solve_method.clone())
        .max_threads(s.max_threads)
        .build()
        .map_err(|e| FqiError::QpSetup {
            context: "clarabel settings",
            message: e.to_string(),
        })
}

fn diagonal_csc(d: &[f64]) -> CscMatrix<f64> {
    // keep explicit zeros out: P only needs its nonzeros
    let mut colptr = Vec::with_capacity(d.len() + 1);
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    colptr.push(0);
    for (j, &v) in d.iter().enumerate() {
        if v != 0.0 {
            rowval.push(j);
            nzval.push(v);
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(d.len(), d.len(), colptr, rowval, nzval)
}

pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn alpha_objective(
        p: &[f64],
        v: &[f64],
        c: &[f64],
        g: &[f64],
        reg: f64,
        a: f64,
        b: f64,
    ) -> f64 {
        let n = p.len() as f64;
        let s: f64 = (0..p.len())
            .map(|i| (a * (p[i] - g[i] * v[i]) + (1.0 - g[i]) * b - c[i]).powi(2))
            .sum();
        s / n + reg * a * a
    }

    /// Brute force: a coarse grid then successive refinement around the best point.
    fn alpha_brute(p: &[f64], v: &[f64], c: &[f64], g: &[f64], reg: f64) -> (f64, f64, f64) {
        let (mut ca, mut cb, mut half) = (5.0, 0.0, 50.0);
        let mut best = (0.0, 0.0, f64::INFINITY);
        for _ in 0..40 {
            for ia in -20..=20 {
                for ib in -20..=20 {
                    let a = (ca + half * ia as f64 / 20.0).max(0.0);
                    let b = cb + half * ib as f64 / 20.0;
                    let f = alpha_objective(p, v, c, g, reg, a, b);
                    if f < best.2 {
                        best = (a, b, f);
                    }
                }
            }
            (ca, cb) = (best.0, best.1);
            half *= 0.5;
        }
        best
    }

    fn random_alpha_problem(seed: u64, n: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let p: Vec<f64> = (0..n).map(|_| rng.random_range(0.0..3.0)).collect();
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(0.0..2.0)).collect();
        let c: Vec<f64> = (0..n)
            .map(|i| 0.5 * p[i] + rng.random_range(0.0..0.3))
            .collect();
        (p, v, c)
    }

    #[test]
    fn alpha_bias_matches_brute_force() {
        for seed in 0..4 {
            let (p, v, c) = random_alpha_problem(seed, 40);
            let mut g = vec![0.9; 40];
            if seed % 2 == 1 {
                g[3] = 0.0; // a masked terminal
                g[17] = 0.0;
            }
            let reg = 0.01 * seed as f64;
            let fit = fit_alpha_bias(&p, &v, &c, &g, reg).unwrap();
            let (ba, bb, bf) = alpha_brute(&p, &v, &c, &g, reg);
            let f = alpha_objective(&p, &v, &c, &g, reg, fit.alpha, fit.b);
            assert!(!fit.alpha_clamped);
            assert!(
                f <= bf + 1e-10,
                "closed form {f} worse than brute force {bf}"
            );
            assert!((fit.alpha - ba).abs() < 1e-4 && (fit.b - bb).abs() < 1e-4);
            let rmse = (f - reg * fit.alpha * fit.alpha).sqrt();
            assert!((fit.bellman_rmse - rmse).abs() < 1e-9);
        }
    }

    #[test]
    fn alpha_is_clamped_at_zero_when_the_fit_wants_it_negative() {
        // costs fall where P - gamma V rises: the unconstrained alpha is negative
        let (p, v, _) = random_alpha_problem(9, 30);
        let g = vec![0.9; 30];
        let c: Vec<f64> = (0..30).map(|i| 5.0 - (p[i] - 0.9 * v[i])).collect();
        let fit = fit_alpha_bias(&p, &v, &c, &g, 0.0).unwrap();
        assert!(fit.alpha_clamped);
        assert_eq!(fit.alpha, 0.0);
        let mean_c = c.iter().sum::<f64>() / 30.0;
        assert!((fit.b - mean_c / (1.0 - 0.9)).abs() < 1e-9);
        let (ba, bb, bf) = alpha_brute(&p, &v, &c, &g, 0.0);
        assert_eq!(ba, 0.0);
        assert!((fit.b - bb).abs() < 1e-4);
        assert!(alpha_objective(&p, &v, &c, &g, 0.0, fit.alpha, fit.b) <= bf + 1e-10);
    }

    #[test]
    fn alpha_bias_rejects_bad_input() {
        let x = [1.0, 2.0];
        assert!(fit_alpha_bias(&[], &[], &[], &[], 0.0).is_err());
        assert!(fit_alpha_bias(&x, &x, &x[..1], &[0.9, 0.9], 0.0).is_err());
        assert!(fit_alpha_bias(&x, &x, &x, &[1.0, 0.9], 0.0).is_err());
        assert!(fit_alpha_bias(&x, &[1.0, f64::NAN], &x, &[0.9, 0.9], 0.0).is_err());
        assert!(fit_alpha_bias(&x, &x, &x, &[0.9, 0.9], -1.0).is_err());
    }

    /// Exact solution by enumerating the support of theta (2^n subsets): for nu > 0 the
    /// optimum is the unconstrained minimiser on its own support, and it is feasible, so the
    /// best feasible support-restricted minimiser is the optimum.
    fn qp_enumerate(
        phi: &[f64],
        n: usize,
        beta: &[f64],
        nu: f64,
        q: &[f64],
    ) -> (Vec<f64>, f64, f64) {
        let m = q.len();
        let mut best = (vec![0.0; n], 0.0, f64::INFINITY);
        for mask in 0u32..(1 << n) {
            let free: Vec<usize> = (0..n).filter(|j| mask & (1 << j) != 0).collect();
            let k = free.len() + 1;
            let x = DMatrix::from_fn(m, k, |i, c| {
                if c < free.len() {
                    phi[i * n + free[c]]
                } else {
                    beta[i]
                }
            });
            let mut h = x.transpose() * &x / m as f64;
            for c in 0..free.len() {
                h[(c, c)] += nu;
            }
            let rhs = x.transpose() * DVector::from_column_slice(q) / m as f64;
            let Some(sol) = h.cholesky().map(|ch| ch.solve(&rhs)) else {
                continue;
            };
            if sol.iter().take(free.len()).any(|&t| t < 0.0) {
                continue;
            }
            let mut theta = vec![0.0; n];
            for (c, &j) in free.iter().enumerate() {
                theta[j] = sol[c];
            }
            let b = sol[free.len()];
            let obj: f64 = (0..m)
                .map(|i| (dot(&phi[i * n..(i + 1) * n], &theta) + beta[i] * b - q[i]).powi(2))
                .sum::<f64>()
                / m as f64
                + nu * dot(&theta, &theta);
            if obj < best.2 {
                best = (theta, b, obj);
            }
        }
        best
    }

    /// A small problem whose unconstrained fit has negative coefficients, with columns of
    /// very different scales (like feature errors vs u_j^2).
    fn small_problem(seed: u64) -> (Vec<f64>, usize, Vec<f64>) {
        let (m, n) = (30, 6);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let scales = [1.0, 50.0, 0.02, 3.0, 1.0, 0.5];
        let phi: Vec<f64> = (0..m * n)
            .map(|i| scales[i % n] * rng.random_range(0.0..1.0))
            .collect();
        let truth = [1.0, -0.02, 30.0, 0.0, -2.0, 0.7];
        let q: Vec<f64> = (0..m)
            .map(|i| dot(&phi[i * n..(i + 1) * n], &truth) + 2.0 + rng.random_range(-0.1..0.1))
            .collect();
        (phi, n, q)
    }

    #[test]
    fn theta_qp_matches_exact_enumeration_in_every_formulation() {
        for seed in 0..3 {
            let (phi, n, q) = small_problem(seed);
            let m = q.len();
            let mut beta = vec![1.0; m];
            if seed == 2 {
                beta[4] = 0.1; // the fit-bias variant's (1 - gamma) for a few samples
                beta[9] = 0.1;
            }
            for nu in [0.1, 1e-3] {
                let (et, eb, eobj) = qp_enumerate(&phi, n, &beta, nu, &q);
                assert!(et.contains(&0.0), "constraint should be active");
                for formulation in [QpFormulation::Residual, QpFormulation::Dense] {
                    for scale_columns in [true, false] {
                        let settings = QpSettings {
                            formulation,
                            scale_columns,
                            ..QpSettings::default()
                        };
                        let mut qp = ThetaQp::new(&phi, n, Some(&beta), nu, &settings).unwrap();
                        let s = qp.solve(&q).unwrap();
                        assert_eq!(s.report.status, QpStatus::Solved);
                        assert!(s.theta.iter().all(|&t| t >= 0.0));
                        let rel = (s.report.objective - eobj) / eobj;
                        assert!(
                            rel < 1e-5 && rel > -1e-9,
                            "{formulation:?} scale={scale_columns} nu={nu}: obj {} vs exact {eobj}",
                            s.report.objective
                        );
                        for j in 0..n {
                            assert!(
                                (s.theta[j] - et[j]).abs() < 1e-3 * (1.0 + et[j].abs()),
                                "theta {:?} vs {:?}",
                                s.theta,
                                et
                            );
                        }
                        assert!((s.b - eb).abs() < 1e-3 * (1.0 + eb.abs()));
                    }
                }
            }
        }
    }

    #[test]
    fn theta_qp_resolves_for_new_targets_like_a_fresh_solver() {
        let (phi, n, q) = small_problem(5);
        let q2: Vec<f64> = q
            .iter()
            .enumerate()
            .map(|(i, x)| x * 0.5 + (i % 3) as f64)
            .collect();
        for formulation in [QpFormulation::Residual, QpFormulation::Dense] {
            let settings = QpSettings {
                formulation,
                ..QpSettings::default()
            };
            let mut reused = ThetaQp::new(&phi, n, None, 0.1, &settings).unwrap();
            reused.solve(&q).unwrap();
            let a = reused.solve(&q2).unwrap();
            let b = ThetaQp::new(&phi, n, None, 0.1, &settings)
                .unwrap()
                .solve(&q2)
                .unwrap();
            for j in 0..n {
                assert!((a.theta[j] - b.theta[j]).abs() < 1e-9);
            }
            let (_, _, eobj) = qp_enumerate(&phi, n, &vec![1.0; q.len()], 0.1, &q2);
            assert!((a.report.objective - eobj).abs() < 1e-5 * eobj);
        }
    }

    #[test]
    fn theta_qp_rejects_bad_input() {
        let (phi, n, q) = small_problem(1);
        let s = QpSettings::default();
        assert!(ThetaQp::new(&phi[..phi.len() - 1], n, None, 0.1, &s).is_err());
        assert!(ThetaQp::new(&phi, n, None, -0.1, &s).is_err());
        assert!(ThetaQp::new(&phi, n, Some(&[1.0; 3]), 0.1, &s).is_err());
        let mut bad = phi.clone();
        bad[7] = f64::INFINITY;
        assert!(ThetaQp::new(&bad, n, None, 0.1, &s).is_err());
        let mut qp = ThetaQp::new(&phi, n, None, 0.1, &s).unwrap();
        assert!(qp.solve(&q[1..]).is_err());
        let mut qn = q.clone();
        qn[0] = f64::NAN;
        assert!(matches!(qp.solve(&qn), Err(FqiError::NonFinite { .. })));
        let tight = QpSettings {
            max_iter: 1,
            ..QpSettings::default()
        };
        let mut qp1 = ThetaQp::new(&phi, n, None, 0.1, &tight).unwrap();
        assert!(matches!(
            qp1.solve(&q),
            Err(FqiError::QpFailed {
                status: QpStatus::MaxIterations,
                ..
            })
        ));
    }
}
