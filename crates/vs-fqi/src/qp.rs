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
//!   so everything that depends on Phi alone (scaling, Gram matrix, or a whole solver) is
//!   built once and only the targets q change between solves.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use serde::{Deserialize, Serialize};
use vs_protocol::FromInput;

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
        return Err(FqiError::empty("alpha/b step: no samples"));
    }
    for (what, len) in [
        ("alpha/b step: next_value", next_value.len()),
        ("alpha/b step: cost", cost.len()),
        ("alpha/b step: discount", discount.len()),
    ] {
        if len != n {
            return Err(FqiError::shape(what, n, len));
        }
    }
    check_finite("alpha/b step: pred", pred)?;
    check_finite("alpha/b step: next_value", next_value)?;
    check_finite("alpha/b step: cost", cost)?;
    if let Some(i) = discount.iter().position(|g| !(0.0..1.0).contains(g)) {
        return Err(FqiError::invalid(
            "discount",
            format!("{} (sample {i})", discount[i]),
            "each discount must lie in [0, 1)",
        ));
    }
    if !reg.is_finite() || reg < 0.0 {
        return Err(FqiError::invalid(
            "reg",
            reg,
            "nu |theta|^2 must be finite and >= 0",
        ));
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
        return Err(FqiError::non_finite(
            "alpha/b step: solution",
            0,
            if alpha.is_finite() { b } else { alpha },
        ));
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
/// see benches/fqi.rs): `WorkingSet` about 0.1-0.3 s per solve, `Dense` about 1.1-2 s,
/// `Residual` about 14 s. Only a few hundred of the 1540 theta_j are positive at the
/// optimum, and a dense interior-point iteration costs |theta|^3, hence `WorkingSet`.
/// The residual form has the smaller Schur complement (N x N) on paper, but in the KKT matrix
/// every theta_j is its own elimination-tree leaf, so the sparse LDL applies it as n rank-1
/// updates instead of one dense factorization; `Dense` hands it one dense supernode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum QpFormulation {
    /// Dense Hessian over a working set of theta's coordinates, the others fixed at 0, with b
    /// eliminated in closed form (b = beta.(q - Phi theta) / beta.beta, so Phi's columns and q
    /// are projected off beta). It starts from the steepest descending coordinates at
    /// theta = 0, and after each clarabel solve adds the outside coordinates with the most
    /// negative slopes, until those slopes certify (by nu-strong convexity) that fixing the
    /// rest at 0 costs at most `working_set_tol` of the objective: the result is the optimum of
    /// the full QP. Each round is a fresh (small) clarabel solve; needs nu > 0 to skip any
    /// coordinate (with nu = 0 the first working set is all of theta).
    #[default]
    WorkingSet,
    /// Variables (theta, b) with the dense Hessian `Phi^T Phi / N + nu I` in P: one dense
    /// (n + 1) x (n + 1) factorization per interior-point iteration. Between FQI iterations only
    /// the linear term changes.
    Dense,
    /// Variables (theta, b, r) with the residual `r = Phi theta + beta b - q` as an equality
    /// constraint: P is diagonal and Phi sits only in the constraint matrix. Between FQI
    /// iterations only the constraint right-hand side changes.
    Residual,
}

/// Settings of the theta/b QP. The tolerances are clarabel's (on its scaled problem).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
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
    /// Iterative refinement of each KKT solve (clarabel's default; ~10-20% of the
    /// `WorkingSet` solve time on the benchmark, kept for robustness on ill-conditioned data).
    pub refine_enable: bool,
    /// Iterative refinement: step limit and relative / absolute tolerance.
    /// Each step costs a multiply with the KKT matrix and a triangular solve.
    pub refine_max_iter: u32,
    pub refine_reltol: f64,
    pub refine_abstol: f64,
    /// Clarabel's direct KKT solver: "faer" (supernodal, multithreaded) or "qdldl".
    pub direct_solve_method: String,
    /// Threads for the faer KKT solver; 0 lets it choose.
    pub max_threads: u32,
    /// Clarabel's own Ruiz equilibration. Off by default: `scale_columns` already balances
    /// the data, and equilibrating on top took ~2.5x the interior-point iterations on the
    /// benchmark (`WorkingSet`; 13 instead of 10 for `Dense`) for the same objective.
    pub equilibrate: bool,
    /// `WorkingSet` only: stop adding coordinates once the bound on the objective lost by
    /// fixing the outside ones at 0 is below this fraction of the objective.
    pub working_set_tol: f64,
}

impl QpSettings {
    /// Check the tolerances, limits and solver name before clarabel sees them.
    pub fn validate(&self) -> Result<(), FqiError> {
        let positive = [
            ("qp.tol_gap_abs", self.tol_gap_abs),
            ("qp.tol_gap_rel", self.tol_gap_rel),
            ("qp.tol_feas", self.tol_feas),
            ("qp.refine_reltol", self.refine_reltol),
            ("qp.refine_abstol", self.refine_abstol),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(FqiError::invalid(
                    name,
                    v,
                    "a tolerance must be finite and > 0",
                ));
            }
        }
        FqiError::check_nonnegative(
            "qp.working_set_tol",
            self.working_set_tol,
            "must be finite and >= 0",
        )?;
        if self.max_iter == 0 {
            return Err(FqiError::invalid("qp.max_iter", "0", "must be >= 1"));
        }
        if !["faer", "qdldl"].contains(&self.direct_solve_method.as_str()) {
            return Err(FqiError::invalid(
                "qp.direct_solve_method",
                format!("{:?}", self.direct_solve_method),
                "must be \"faer\" or \"qdldl\"",
            ));
        }
        Ok(())
    }
}

impl Default for QpSettings {
    /// Working-set formulation, column scaling, faer, and clarabel's default tolerances of
    /// 1e-8: on the benchmark 1e-7 left the K = 10 theta 2% off a 1e-10 solve, 1e-8 0.3%, for
    /// ~10% more time (1e-9: 0.01%, ~15% more).
    fn default() -> Self {
        Self {
            formulation: QpFormulation::WorkingSet,
            scale_columns: true,
            tol_gap_abs: 1e-8,
            tol_gap_rel: 1e-8,
            tol_feas: 1e-8,
            max_iter: 100,
            refine_enable: true,
            refine_max_iter: 10,
            refine_reltol: 1e-13,
            refine_abstol: 1e-12,
            direct_solve_method: "faer".to_string(),
            max_threads: 0,
            equilibrate: false,
            working_set_tol: 1e-9,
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

    /// This status when the solution can be used, else [`FqiError::QpFailed`] of the solve
    /// `context` after `iterations`.
    pub(crate) fn usable(self, context: &'static str, iterations: u32) -> Result<Self, FqiError> {
        if self.is_solved() {
            Ok(self)
        } else {
            Err(FqiError::QpFailed {
                context,
                status: self,
                iterations,
            })
        }
    }
}

/// What one theta/b solve reported.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QpReport {
    pub status: QpStatus,
    /// Interior-point iterations (summed over the working-set rounds).
    pub iterations: u32,
    /// Wall-clock seconds of the clarabel solve(s), including each working-set round's
    /// solver setup (the once-per-Phi setup is [`ThetaQp::setup_time`]).
    pub solve_time: f64,
    /// Clarabel solves behind this result (1 except for `WorkingSet`).
    #[serde(default)]
    pub rounds: u32,
    /// Coordinates of theta the last clarabel solve had free (|theta| except for `WorkingSet`).
    #[serde(default)]
    pub working_set: usize,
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
    backend: Backend,
    setup_time: f64,
}

/// What [`ThetaQp::new`] prepares from Phi alone.
enum Backend {
    /// One clarabel solver over all of (theta, b), re-solved with new targets.
    Full {
        formulation: QpFormulation,
        solver: Box<DefaultSolver<f64>>,
        /// Scratch for the right-hand side / linear term handed to clarabel.
        rhs: Vec<f64>,
    },
    /// `QpFormulation::WorkingSet`: with M = (I - beta beta^T / beta.beta) Phi S, the solver
    /// objective is 1/2 t^T G t - (M^T q)^T t with G = M^T M + N nu S^2.
    WorkingSet {
        m: faer::Mat<f64>,
        gram: faer::Mat<f64>,
        settings: Box<DefaultSettings<f64>>,
        tol: f64,
    },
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
            return Err(FqiError::empty("theta/b QP: no parameters"));
        }
        if phi.is_empty() {
            return Err(FqiError::empty("theta/b QP: no samples"));
        }
        if !phi.len().is_multiple_of(n_params) {
            return Err(FqiError::shape(
                "theta/b QP: phi length (multiple of n_params)",
                (phi.len() / n_params + 1) * n_params,
                phi.len(),
            ));
        }
        let n_samples = phi.len() / n_params;
        check_finite("theta/b QP: phi", phi)?;
        let beta = match beta {
            Some(b) if b.len() != n_samples => {
                return Err(FqiError::shape("theta/b QP: beta", n_samples, b.len()))
            }
            Some(b) => {
                check_finite("theta/b QP: beta", b)?;
                b.to_vec()
            }
            None => vec![1.0; n_samples],
        };
        if !nu.is_finite() || nu < 0.0 {
            return Err(FqiError::invalid(
                "nu",
                nu,
                "the ridge weight must be finite and >= 0",
            ));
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
        let backend = match settings.formulation {
            QpFormulation::WorkingSet => {
                if !(settings.working_set_tol.is_finite() && settings.working_set_tol > 0.0) {
                    return Err(FqiError::invalid(
                        "working_set_tol",
                        settings.working_set_tol,
                        "tolerances must be finite and > 0",
                    ));
                }
                let bb = dot(&beta, &beta);
                // beta.Phi_j / beta.beta: projecting it off eliminates b (none if beta = 0)
                let coef: Vec<f64> = (0..n)
                    .map(|j| {
                        let bp: f64 = (0..m).map(|i| beta[i] * phi[i * n + j]).sum();
                        if bb > 0.0 {
                            bp / bb
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let mm = faer::Mat::<f64>::from_fn(m, n, |i, j| {
                    (phi[i * n + j] - beta[i] * coef[j]) * col_scale[j]
                });
                let gram = regularized_gram(&mm, nnf, &col_scale);
                Backend::WorkingSet {
                    m: mm,
                    gram,
                    settings: Box::new(clarabel_settings),
                    tol: settings.working_set_tol,
                }
            }
            formulation => {
                let solver = if formulation == QpFormulation::Residual {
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
                } else {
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
                    let g = regularized_gram(&mm, nnf, &col_scale);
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
                .map_err(|e| FqiError::QpSetup {
                    context: "theta/b QP",
                    message: e.to_string(),
                })?;
                let rhs = match formulation {
                    QpFormulation::Residual => vec![0.0; m + n],
                    _ => vec![0.0; n + 1],
                };
                Backend::Full {
                    formulation,
                    solver: Box::new(solver),
                    rhs,
                }
            }
        };
        Ok(Self {
            n_samples,
            n_params,
            nu,
            phi: phi.to_vec(),
            beta,
            col_scale,
            backend,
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

    /// 1/N |Phi theta + beta b - q|^2 + nu |theta|^2; `theta` needs n_params entries and `q`
    /// n_samples.
    pub fn objective(&self, theta: &[f64], b: f64, q: &[f64]) -> Result<f64, FqiError> {
        for (what, expected, found) in [
            ("theta/b QP objective: theta", self.n_params, theta.len()),
            ("theta/b QP objective: targets q", self.n_samples, q.len()),
        ] {
            if found != expected {
                return Err(FqiError::shape(what, expected, found));
            }
        }
        Ok(objective_at(&self.phi, &self.beta, self.nu, theta, b, q))
    }

    /// Solve for targets `q` (length N). Fails with the clarabel status unless it is
    /// `Solved` or `AlmostSolved`.
    pub fn solve(&mut self, q: &[f64]) -> Result<ThetaStep, FqiError> {
        if q.len() != self.n_samples {
            return Err(FqiError::shape(
                "theta/b QP: targets q",
                self.n_samples,
                q.len(),
            ));
        }
        check_finite("theta/b QP: targets q", q)?;
        let (n, m) = (self.n_params, self.n_samples);
        // Solve for b - shift against q - shift beta, shift = beta.q / beta.beta: the same
        // problem, but the targets' common level (large: Q ~ c / (1 - gamma)) no longer sits in
        // the solver's objective, where it would swamp the relative duality-gap tolerance.
        let bb = dot(&self.beta, &self.beta);
        let shift = if bb > 0.0 {
            dot(&self.beta, q) / bb
        } else {
            0.0
        };
        let (t, b_solver, status, iterations, solve_time, rounds, working_set) = match &mut self
            .backend
        {
            Backend::Full {
                formulation,
                solver,
                rhs,
            } => {
                let update = match formulation {
                    QpFormulation::Residual => {
                        for ((r, &qi), &bi) in rhs[..m].iter_mut().zip(q).zip(&self.beta) {
                            *r = qi - shift * bi;
                        }
                        rhs[m..].fill(0.0);
                        solver.update_b(rhs)
                    }
                    _ => {
                        // linear term -(M^T q)
                        rhs.fill(0.0);
                        for (i, &qi) in q.iter().enumerate() {
                            let qc = qi - shift * self.beta[i];
                            let row = &self.phi[i * n..(i + 1) * n];
                            for ((r, &x), &sc) in rhs[..n].iter_mut().zip(row).zip(&self.col_scale)
                            {
                                *r -= x * sc * qc;
                            }
                            rhs[n] -= self.beta[i] * qc;
                        }
                        solver.update_q(rhs)
                    }
                };
                update.map_err(|e| FqiError::QpSetup {
                    context: "theta/b QP: updating targets",
                    message: e.to_string(),
                })?;
                let started = std::time::Instant::now();
                solver.solve();
                let solve_time = started.elapsed().as_secs_f64();
                let sol = &solver.solution;
                let status = QpStatus::from(sol.status).usable("theta/b QP", sol.iterations)?;
                let t = sol.x[..n].to_vec();
                (
                    t,
                    Some(sol.x[n] + shift),
                    status,
                    sol.iterations,
                    solve_time,
                    1,
                    n,
                )
            }
            Backend::WorkingSet {
                m: mm,
                gram,
                settings,
                tol,
            } => {
                let started = std::time::Instant::now();
                let qc = faer::Col::<f64>::from_fn(m, |i| q[i] - shift * self.beta[i]);
                let mut c = faer::Col::<f64>::zeros(n);
                faer::linalg::matmul::matmul(
                    &mut c,
                    faer::Accum::Replace,
                    mm.transpose(),
                    &qc,
                    1.0,
                    faer::Par::Seq,
                );
                let c: Vec<f64> = c.iter().copied().collect();
                let (phi, beta, nu, scale) = (&self.phi, &self.beta, self.nu, &self.col_scale);
                let objective = |t: &[f64]| {
                    let theta: Vec<f64> = t.iter().zip(scale).map(|(t, s)| t * s).collect();
                    objective_at(phi, beta, nu, &theta, bias_at(phi, beta, &theta, q), q)
                };
                let ws = solve_working_set(gram, &c, scale, nu, m, *tol, settings, objective)?;
                let solve_time = started.elapsed().as_secs_f64();
                (
                    ws.t,
                    None,
                    ws.status,
                    ws.iterations,
                    solve_time,
                    ws.rounds,
                    ws.size,
                )
            }
        };
        let theta: Vec<f64> = t
            .iter()
            .zip(&self.col_scale)
            .map(|(t, s)| (t * s).max(0.0))
            .collect();
        let b = b_solver.unwrap_or_else(|| bias_at(&self.phi, &self.beta, &theta, q));
        check_finite("theta/b QP: solution theta", &theta)?;
        check_finite("theta/b QP: solution b", &[b])?;
        let objective = self.objective(&theta, b, q)?;
        Ok(ThetaStep {
            theta,
            b,
            report: QpReport {
                status,
                iterations,
                solve_time,
                rounds,
                working_set,
                objective,
            },
        })
    }
}

/// 1/N |Phi theta + beta b - q|^2 + nu |theta|^2, Phi row-major with |theta| columns.
fn objective_at(phi: &[f64], beta: &[f64], nu: f64, theta: &[f64], b: f64, q: &[f64]) -> f64 {
    let data: f64 = phi
        .chunks_exact(theta.len())
        .zip(beta.iter().zip(q))
        .map(|(row, (&bi, &qi))| (dot(row, theta) + bi * b - qi).powi(2))
        .sum();
    data / q.len() as f64 + nu * dot(theta, theta)
}

/// The optimal b for a given theta: beta.(q - Phi theta) / beta.beta (0 if beta = 0).
fn bias_at(phi: &[f64], beta: &[f64], theta: &[f64], q: &[f64]) -> f64 {
    let bb = dot(beta, beta);
    if bb == 0.0 {
        return 0.0;
    }
    let num: f64 = phi
        .chunks_exact(theta.len())
        .zip(beta.iter().zip(q))
        .map(|(row, (&bi, &qi))| bi * (qi - dot(row, theta)))
        .sum();
    num / bb
}

/// Coordinates in `WorkingSet`'s first working set, and the least it adds per round. On the
/// benchmark the optimum has ~100-300 positive theta_j of 1540.
const WORKING_SET_STEP: usize = 100;

/// Outcome of [`solve_working_set`], in the solver's variables t.
struct WorkingSetSolution {
    t: Vec<f64>,
    status: QpStatus,
    iterations: u32,
    rounds: u32,
    size: usize,
}

/// min 1/2 t^T G t - c^T t s.t. t >= 0, by clarabel solves over a growing working set (see
/// [`QpFormulation::WorkingSet`]). `objective(t)` is the original objective F at theta = S t.
///
/// F(theta) = 2/N (1/2 t^T G t - c^T t) + const is 2 nu-strongly convex in theta, so with
/// g_j = dF/dtheta_j = 2/N (G t - c)_j / s_j, any feasible theta has
/// F(theta) - F* <= sum_j d_j^2 / (4 nu), d the projected gradient: ~0 on the coordinates the
/// last solve had free (to its tolerance) and min(g_j, 0) on the fixed ones.
#[allow(clippy::too_many_arguments)]
fn solve_working_set(
    gram: &faer::Mat<f64>,
    c: &[f64],
    col_scale: &[f64],
    nu: f64,
    n_samples: usize,
    tol: f64,
    settings: &DefaultSettings<f64>,
    objective: impl Fn(&[f64]) -> f64,
) -> Result<WorkingSetSolution, FqiError> {
    let n = c.len();
    let mut in_set = vec![false; n];
    // start with the coordinates that decrease F from theta = 0; with nu = 0 there is no
    // bound to certify a fixed coordinate, so all are free
    // |dF/dtheta_j| at theta = 0 is 2/N c_j / s_j: start from the steepest coordinates
    let mut set: Vec<usize> = if nu == 0.0 {
        (0..n).collect()
    } else {
        let mut order: Vec<usize> = (0..n).filter(|&j| c[j] > 0.0).collect();
        order.sort_by(|&a, &b| (c[b] / col_scale[b]).total_cmp(&(c[a] / col_scale[a])));
        order.truncate(WORKING_SET_STEP);
        order
    };
    if set.is_empty() {
        set.push(0); // theta = 0 is optimal; let clarabel confirm it
    }
    let (mut iterations, mut rounds) = (0, 0);
    loop {
        set.sort_unstable();
        for &j in &set {
            in_set[j] = true;
        }
        let k = set.len();
        let (mut colptr, mut rowval, mut nzval) = (
            Vec::with_capacity(k + 1),
            Vec::with_capacity(k * (k + 1) / 2),
            Vec::with_capacity(k * (k + 1) / 2),
        );
        colptr.push(0);
        for (cj, &j) in set.iter().enumerate() {
            for (ci, &i) in set[..=cj].iter().enumerate() {
                rowval.push(ci);
                nzval.push(gram[(i, j)]);
            }
            colptr.push(rowval.len());
        }
        let p = CscMatrix::new(k, k, colptr, rowval, nzval);
        let lin: Vec<f64> = set.iter().map(|&j| -c[j]).collect();
        let a = CscMatrix::new(k, k, (0..=k).collect(), (0..k).collect(), vec![-1.0; k]);
        let zeros = vec![0.0; k];
        let cones = [SupportedConeT::NonnegativeConeT(k)];
        let mut solver = DefaultSolver::new(&p, &lin, &a, &zeros, &cones, settings.clone())
            .map_err(|e| FqiError::QpSetup {
                context: "theta/b QP: working-set round",
                message: e.to_string(),
            })?;
        solver.solve();
        rounds += 1;
        let sol = &solver.solution;
        iterations += sol.iterations;
        let status = QpStatus::from(sol.status).usable("theta/b QP (working set)", iterations)?;
        let mut t = vec![0.0; n];
        for (&j, &x) in set.iter().zip(&sol.x) {
            t[j] = x.max(0.0);
        }
        // slopes of the fixed coordinates: (G t - c)_j over the free part of t only
        let mut violators = Vec::new();
        let mut bound = 0.0;
        for j in (0..n).filter(|&j| !in_set[j]) {
            let gt: f64 = set.iter().map(|&i| gram[(i, j)] * t[i]).sum(); // G symmetric
            let slope = gt - c[j];
            if slope < 0.0 {
                let g = 2.0 * slope / (n_samples as f64 * col_scale[j]);
                bound += g * g / (4.0 * nu);
                violators.push((j, g * g));
            }
        }
        if violators.is_empty() || bound <= tol * objective(&t) {
            return Ok(WorkingSetSolution {
                t,
                status,
                iterations,
                rounds,
                size: k,
            });
        }
        // grow by the largest bound terms, geometrically so that rounds stay O(log n)
        violators.sort_by(|a, b| b.1.total_cmp(&a.1));
        let add = WORKING_SET_STEP.max(k / 2);
        set.extend(violators.into_iter().take(add).map(|v| v.0));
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
            return Err(FqiError::invalid(
                name,
                v,
                "tolerances must be finite and > 0",
            ));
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
        .iterative_refinement_enable(s.refine_enable)
        .equilibrate_enable(s.equilibrate)
        .build()
        .map_err(|e| FqiError::QpSetup {
            context: "clarabel settings",
            message: e.to_string(),
        })
}

/// `M^T M` plus the ridge `N nu s_j^2` on the first `col_scale.len()` diagonal entries: the
/// Hessian of `1/2 |M x - q|^2 + N nu/2 |S t|^2` (the theta columns come first in `M`).
fn regularized_gram(mm: &faer::Mat<f64>, nnf: f64, col_scale: &[f64]) -> faer::Mat<f64> {
    let nx = mm.ncols();
    let mut g = faer::Mat::<f64>::zeros(nx, nx);
    faer::linalg::matmul::matmul(
        &mut g,
        faer::Accum::Replace,
        mm.transpose(),
        mm,
        1.0,
        faer::Par::rayon(0),
    );
    for (j, &s) in col_scale.iter().enumerate() {
        g[(j, j)] += nnf * s * s;
    }
    g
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
    use vs_protocol::InputError;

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
                for formulation in [
                    QpFormulation::Residual,
                    QpFormulation::Dense,
                    QpFormulation::WorkingSet,
                ] {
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
        for formulation in [
            QpFormulation::Residual,
            QpFormulation::Dense,
            QpFormulation::WorkingSet,
        ] {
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

    /// More coordinates than the first working set, most of them inactive at the optimum:
    /// the working set has to grow over several rounds and still reach the full optimum.
    #[test]
    fn working_set_grows_to_the_full_optimum() {
        let (m, n) = (150, 400);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let phi: Vec<f64> = (0..m * n)
            .map(|i| (1.0 + (i % n) as f64 / 40.0) * rng.random_range(0.0..1.0))
            .collect();
        // positive weights on a few columns, negative (so clipped) on many
        let truth: Vec<f64> = (0..n)
            .map(|j| match j % 7 {
                0 => 1.0,
                1 | 2 => -0.5,
                _ => 0.05 * rng.random_range(-1.0..1.0),
            })
            .collect();
        let q: Vec<f64> = (0..m)
            .map(|i| dot(&phi[i * n..(i + 1) * n], &truth) + 3.0 + rng.random_range(-0.2..0.2))
            .collect();
        let mut beta = vec![1.0; m];
        beta[7] = 0.1;
        for nu in [0.1, 1e-3] {
            let tight = QpSettings {
                formulation: QpFormulation::Dense,
                tol_gap_abs: 1e-11,
                tol_gap_rel: 1e-11,
                tol_feas: 1e-11,
                ..QpSettings::default()
            };
            let reference = ThetaQp::new(&phi, n, Some(&beta), nu, &tight)
                .unwrap()
                .solve(&q)
                .unwrap();
            let s = ThetaQp::new(&phi, n, Some(&beta), nu, &QpSettings::default())
                .unwrap()
                .solve(&q)
                .unwrap();
            assert_eq!(s.report.status, QpStatus::Solved);
            assert!(
                s.report.rounds > 1 && s.report.working_set < n,
                "{:?}",
                s.report
            );
            let eobj = reference.report.objective;
            let rel = (s.report.objective - eobj) / eobj;
            assert!(
                rel.abs() < 1e-6,
                "nu={nu}: {} vs {eobj}",
                s.report.objective
            );
            assert!((s.b - reference.b).abs() < 1e-3 * (1.0 + reference.b.abs()));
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
        // (the objective once panicked on an empty theta and summed silently over a short q)
        let theta = vec![0.5; n];
        assert!(qp.objective(&theta, 0.0, &q).unwrap().is_finite());
        assert!(matches!(
            qp.objective(&[], 0.0, &q),
            Err(FqiError::Input(InputError::Shape { .. }))
        ));
        assert!(qp.objective(&theta[1..], 0.0, &q).is_err());
        assert!(qp.objective(&theta, 0.0, &q[1..]).is_err());
        let mut qn = q.clone();
        qn[0] = f64::NAN;
        assert!(matches!(
            qp.solve(&qn),
            Err(FqiError::Input(InputError::NonFinite { .. }))
        ));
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
