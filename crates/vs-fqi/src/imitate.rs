//! Imitation of a privileged teacher by inverse optimal control, under DAgger (issue 35,
//! deliverable 3).
//!
//! During training only, a teacher that sees the ground truth (the composing layer supplies
//! it: IBVS on the ground-truth box in the simulator) labels the states the servo visits with
//! its action u*. The servo's action minimizes a quadratic in u,
//! `sum_k w_k e_k(u) + sum_j lambda_j u_j^2` (SPEC section 4), so u* is the servo's action for
//! theta exactly when the gradient vanishes there:
//!
//! ```text
//! r(theta) = H(theta) u* - g(theta) = sum_k w_k (jj_k u* - jz_k) + lambda (.) u* = A theta = 0
//! ```
//!
//! linear in theta = (w, lambda): column k of the 4 x |theta| matrix A is `jj_k u* - jz_k`,
//! column n_cl + j is `u*_j e_j`. The residual r lives in gradient space; the servo's action
//! error is `u(theta) - u* = -H(theta)^{-1} r(theta)`, so each state's rows are preconditioned
//! by `H(theta_prev)^{-1}` (exact at theta_prev, iterated a few times as reweighted least
//! squares). The fit ([`fit_theta`]):
//!
//! ```text
//! min_theta  mean_i |S_i H_i(theta_prev)^{-1} A_i theta|^2 / m0  +  rho |theta - theta0|^2 / |theta|
//! s.t.       theta >= 0,  mean(w) = 1
//! ```
//!
//! `m0` is theta0's own value of the first term (the regularization weight rho is relative to
//! how badly theta0 imitates), the normalization `mean(w) = 1` removes the servo's scale
//! invariance (theta and alpha theta act alike, and theta = 0 would fit trivially) and holds
//! theta0 = 1, and S_i drops, in clip mode, the rows of the teacher's saturated components
//! where the student's unclipped action already lies beyond the same bound (clipping then
//! reproduces u*_j whatever the excess). A QP for clarabel. Then, because the linear residual
//! is exact only at theta_prev, Levenberg-Marquardt passes fit the action error itself
//! through the servo's normal equations (the issue's other route; [`fit_theta`]); [`run`] is
//! the DAgger loop.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SupportedConeT};
use nalgebra::{Matrix4, Vector4};
use serde::{Deserialize, Serialize};
use vs_dynamics::servo::{servo_action, sym4_index, BoxMode, ChannelTerms, Theta, ACTION_DIM};
use vs_protocol::{Episode, EvalStats, FromInput, Progress, Seeds};

use crate::qp::QpStatus;
use crate::rollout::{evaluate, PolicySpec, Rollout, RolloutRequest, RolloutSource};
use crate::FqiError;

/// One state the teacher labelled: the servo's terms there (window and feedforward as the
/// servo uses them) and the teacher's action, normalized and inside the box.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelledState {
    pub terms: Vec<ChannelTerms>,
    pub teacher: [f64; 4],
}

/// One episode flown for imitation: its cost and the states the teacher labelled (a teacher
/// that sees nothing at a step, e.g. no car pixel, labels nothing there).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LabelledRollout {
    pub total_cost: f64,
    pub steps: usize,
    pub states: Vec<LabelledState>,
}

/// Who flies a DAgger round's episodes.
#[derive(Clone, Debug, PartialEq)]
pub enum Actor {
    /// The teacher (its labels are its own actions).
    Teacher,
    /// The student servo; the teacher labels the states it visits.
    Student(PolicySpec),
}

/// A rollout source with a teacher: it flies episodes under the teacher or the student and
/// returns the teacher's label of every state visited (noise-free).
pub trait TeacherSource: RolloutSource {
    fn labelled_rollouts(
        &mut self,
        actor: &Actor,
        episodes: &[Episode],
    ) -> Result<Vec<LabelledRollout>, FqiError>;
}

/// Who flies round 0.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FirstActor {
    /// The teacher's own trajectories (behaviour cloning's states).
    #[default]
    Teacher,
    /// theta = 1's (the student's start).
    Student,
}

/// The parameters of imitation (the run config's `[imitate]` table, with the teacher's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ImitateParams {
    /// DAgger rounds; each flies `rollouts_per_round` episodes and refits theta.
    pub rounds: usize,
    /// Episodes flown per round (round r flies FQI's training episodes of iteration r).
    pub rollouts_per_round: usize,
    /// rho: the weight of `|theta - 1|^2 / |theta|` against the action error relative to
    /// theta = 1's (see the module docs).
    pub reg: f64,
    /// Who flies round 0.
    pub first: FirstActor,
    /// Passes of the fit: 1 is the inverse-optimal-control QP alone, each further one a
    /// Levenberg-Marquardt step on the action error ([`fit_theta`]).
    pub passes: usize,
    /// Learn from every round's states so far (DAgger's aggregation) or the last round's.
    pub aggregate: bool,
    /// Validation episodes that select among theta = 1 and each round's fit.
    pub validation_episodes: usize,
    /// Round r flies FQI's training episodes of iteration `offset + r` (a seed of the
    /// method: other offsets, other training states).
    pub offset: usize,
    /// The servo's box mode (set by the pipeline from `[servo]`).
    #[serde(skip)]
    pub mode: BoxMode,
}

impl Default for ImitateParams {
    fn default() -> Self {
        Self {
            rounds: 3,
            rollouts_per_round: 20,
            reg: 0.1,
            first: FirstActor::Teacher,
            passes: 10,
            aggregate: true,
            validation_episodes: Seeds::N_VALIDATION,
            offset: 0,
            mode: BoxMode::Clip,
        }
    }
}

impl ImitateParams {
    /// Every field in its range, named as the config names it.
    pub fn validate(&self) -> Result<(), FqiError> {
        if self.rounds == 0 || self.rounds > Seeds::MAX_FQI_ITERS {
            return Err(FqiError::invalid("rounds", self.rounds, "must be 1..=99"));
        }
        if self.rollouts_per_round == 0 || self.rollouts_per_round > Seeds::PER_ITER as usize {
            return Err(FqiError::invalid(
                "rollouts_per_round",
                self.rollouts_per_round,
                "must be 1..=1000",
            ));
        }
        FqiError::check_nonnegative("reg", self.reg, "must be finite and >= 0")?;
        if self.offset + self.rounds > 90 {
            return Err(FqiError::invalid(
                "offset",
                self.offset,
                "offset + rounds must be at most 90 (the held-out residual's seeds follow)",
            ));
        }
        if self.passes == 0 || self.passes > 100 {
            return Err(FqiError::invalid("passes", self.passes, "must be 1..=100"));
        }
        if self.validation_episodes == 0 || self.validation_episodes > Seeds::MAX_VALIDATION {
            return Err(FqiError::invalid(
                "validation_episodes",
                self.validation_episodes,
                "must be 1..=99000",
            ));
        }
        Ok(())
    }
}

/// What [`fit_theta`] found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImitationFit {
    pub theta: Theta,
    /// Relative action error of `theta` on the fit's states ([`relative_action_error`]).
    pub residual: f64,
    /// The same for theta0.
    pub residual_theta0: f64,
    /// The same for the inverse-optimal-control solution alone (the first pass).
    pub residual_ioc: f64,
    /// States fitted.
    pub states: usize,
    /// Share of the teacher's action components on a bound.
    pub saturated_share: f64,
    /// RMS |u*| of the teacher, RMS |u| of the servo with `theta` and of theta0, and the
    /// cosine between the stacked actions of theta0 and the teacher.
    pub teacher_rms: f64,
    pub servo_rms: f64,
    pub servo_rms_theta0: f64,
    pub cosine_theta0: f64,
    /// Per action component (vx, vy, vz, wz): RMS of the teacher's, RMS of theta0's, and
    /// their correlation coefficient (uncentred).
    pub components_theta0: [[f64; 3]; 4],
    /// The surrogate objective after each accepted refinement pass.
    pub passes: Vec<f64>,
}

/// `sqrt(sum_i |u_servo(s_i) - u*_i|^2 / sum_i |u*_i|^2)`: how much of the teacher's action
/// the servo with `theta` misses (0: all of it reproduced; 1: as far off as u = 0).
pub fn relative_action_error(
    states: &[LabelledState],
    theta: &Theta,
    mode: BoxMode,
) -> Result<f64, FqiError> {
    Ok(action_stats(states, theta, mode)?.0)
}

/// (relative action error, RMS |u|, cosine with the teacher) of the servo with `theta`.
fn action_stats(
    states: &[LabelledState],
    theta: &Theta,
    mode: BoxMode,
) -> Result<(f64, f64, f64), FqiError> {
    if states.is_empty() {
        return Err(FqiError::empty("imitation: no labelled states"));
    }
    let (mut num, mut den, mut uu, mut ut) = (0.0, 0.0, 0.0, 0.0);
    for s in states {
        let u = servo_action(&s.terms, &theta.w, &theta.lambda, mode)?;
        for (&uj, &tj) in u.iter().zip(&s.teacher) {
            num += (uj - tj).powi(2);
            den += tj * tj;
            uu += uj * uj;
            ut += uj * tj;
        }
    }
    let rel = if den > 0.0 {
        (num / den).sqrt()
    } else {
        num.sqrt()
    };
    let cos = if uu > 0.0 && den > 0.0 {
        ut / (uu * den).sqrt()
    } else {
        0.0
    };
    Ok((rel, (uu / states.len() as f64).sqrt(), cos))
}

fn check_states(states: &[LabelledState], n_cl: usize) -> Result<(), FqiError> {
    if states.is_empty() {
        return Err(FqiError::empty("imitation: no labelled states"));
    }
    for (i, s) in states.iter().enumerate() {
        if s.terms.len() != n_cl {
            return Err(FqiError::shape(
                "imitation: servo terms of a labelled state",
                n_cl,
                s.terms.len(),
            ));
        }
        if let Some(j) = s.teacher.iter().position(|x| !x.is_finite()) {
            return Err(FqiError::non_finite(
                "imitation: teacher action",
                4 * i + j,
                s.teacher[j],
            ));
        }
        for t in &s.terms {
            crate::check_finite("imitation: servo terms", &t.jj)?;
            crate::check_finite("imitation: servo terms", &t.jz)?;
        }
    }
    Ok(())
}

const SATURATED: f64 = 1.0 - 1e-9;

/// The fit of the module docs, from `theta0` (the regularizer's centre; its w must have
/// mean 1, as theta = 1 has):
///
/// 1. inverse optimal control: the linear residual `H(theta0)^{-1} A_i theta` (the teacher's
///    action makes the servo's gradient vanish), one QP;
/// 2. then up to `passes - 1` Levenberg-Marquardt passes on the action error itself through
///    the servo's normal equations, `e_i = u_i(theta) - u*_i` with `u = H^{-1} g` unclipped
///    (rows of saturated teacher components the student already exceeds dropped) and
///    `du/dtheta = -H^{-1} [jj_k u - jz_k | u_j e_j]`: each pass one QP in theta_new with
///    the damping `mu |theta_new - theta|^2 / |theta|`, accepted when the surrogate
///    objective falls.
///
/// The result is the candidate (theta0, the IOC solution, the refined one) with the lowest
/// relative action error of the clipped servo on the states.
pub fn fit_theta(
    states: &[LabelledState],
    theta0: &Theta,
    reg: f64,
    mode: BoxMode,
    passes: usize,
) -> Result<ImitationFit, FqiError> {
    let n_cl = theta0.w.len();
    theta0.validate(n_cl)?;
    check_states(states, n_cl)?;
    FqiError::check_nonnegative("reg", reg, "must be finite and >= 0")?;
    if passes == 0 {
        return Err(FqiError::invalid("passes", passes, "must be >= 1"));
    }
    let mean_w0 = theta0.w.iter().sum::<f64>() / n_cl.max(1) as f64;
    if n_cl == 0 || (mean_w0 - 1.0).abs() > 1e-9 {
        return Err(FqiError::invalid(
            "theta0",
            format!("mean(w) = {mean_w0}"),
            "the fit normalizes mean(w) = 1: its start must satisfy it",
        ));
    }
    let d = n_cl + ACTION_DIM;
    let saturated = states
        .iter()
        .flat_map(|s| s.teacher.iter())
        .filter(|x| x.abs() >= SATURATED)
        .count();
    let (residual_theta0, servo_rms_theta0, cosine_theta0) = action_stats(states, theta0, mode)?;
    let t0 = theta0.to_vec();
    let r = reg / d as f64;

    // 1. Inverse optimal control.
    let gram = preconditioned_gram(states, theta0, mode)?;
    let m0 = quad(&gram, &t0).max(1e-300);
    let mut q: Vec<f64> = gram.iter().map(|g| g / m0).collect();
    for i in 0..d {
        q[i * d + i] += r;
    }
    let lin: Vec<f64> = t0.iter().map(|&t| -2.0 * r * t).collect();
    let ioc = Theta::from_slice(&solve_normalized(&q, &lin, n_cl)?)?;
    let residual_ioc = relative_action_error(states, &ioc, mode)?;
    let mut best = (residual_theta0, theta0.clone());
    if residual_ioc < best.0 {
        best = (residual_ioc, ioc.clone());
    }

    // 2. Levenberg-Marquardt on the action error, from the better start.
    let mut theta = best.1.clone();
    let (mut sq, mut lin_g, mut obj) = linearized(states, &theta, mode)?;
    let e0 = linearized(states, theta0, mode)?.2.max(1e-300);
    let total = |err: f64, th: &Theta| -> f64 {
        let dev: f64 = th
            .to_vec()
            .iter()
            .zip(&t0)
            .map(|(a, b)| (a - b).powi(2))
            .sum();
        err / e0 + r * dev
    };
    let mut current = total(obj, &theta);
    let mut mu = 1e-2;
    let mut history = Vec::new();
    for _ in 1..passes {
        // min |e + G (x - theta)|^2 / e0 + r |x - t0|^2 + mu/d |x - theta|^2
        let tv = theta.to_vec();
        let m = mu / d as f64;
        let mut qm: Vec<f64> = sq.iter().map(|g| g / e0).collect();
        for i in 0..d {
            qm[i * d + i] += r + m;
        }
        let mut l = vec![0.0; d];
        for i in 0..d {
            let gt: f64 = (0..d).map(|j| sq[i * d + j] * tv[j]).sum();
            l[i] = 2.0 * (lin_g[i] - gt) / e0 - 2.0 * r * t0[i] - 2.0 * m * tv[i];
        }
        let cand = Theta::from_slice(&solve_normalized(&qm, &l, n_cl)?)?;
        let (csq, clin, cobj) = linearized(states, &cand, mode)?;
        let ctotal = total(cobj, &cand);
        if ctotal < current {
            theta = cand;
            (sq, lin_g, obj) = (csq, clin, cobj);
            current = ctotal;
            history.push(current);
            mu = (mu / 3.0).max(1e-8);
            let rel = relative_action_error(states, &theta, mode)?;
            if rel < best.0 {
                best = (rel, theta.clone());
            }
        } else {
            mu *= 10.0;
        }
    }
    let _ = obj;
    let (residual, servo_rms, _) = action_stats(states, &best.1, mode)?;
    let mut comp = [[0.0f64; 3]; 4]; // sum t^2, sum u^2, sum t u
    for st in states {
        let u = servo_action(&st.terms, &theta0.w, &theta0.lambda, mode)?;
        for j in 0..4 {
            comp[j][0] += st.teacher[j] * st.teacher[j];
            comp[j][1] += u[j] * u[j];
            comp[j][2] += st.teacher[j] * u[j];
        }
    }
    let n = states.len() as f64;
    let components_theta0 = comp.map(|[tt, uu, tu]| {
        let c = if tt > 0.0 && uu > 0.0 {
            tu / (tt * uu).sqrt()
        } else {
            0.0
        };
        [(tt / n).sqrt(), (uu / n).sqrt(), c]
    });
    let teacher_rms = (states
        .iter()
        .map(|s| s.teacher.iter().map(|x| x * x).sum::<f64>())
        .sum::<f64>()
        / states.len() as f64)
        .sqrt();
    Ok(ImitationFit {
        theta: best.1,
        residual,
        residual_theta0,
        residual_ioc,
        states: states.len(),
        saturated_share: saturated as f64 / (4 * states.len()) as f64,
        teacher_rms,
        servo_rms,
        servo_rms_theta0,
        cosine_theta0,
        components_theta0,
        passes: history,
    })
}

/// The action error's Gauss-Newton model at `theta`: (mean G^T G, mean G^T e, mean |e|^2),
/// G and e over the kept rows (see [`fit_theta`]).
fn linearized(
    states: &[LabelledState],
    theta: &Theta,
    mode: BoxMode,
) -> Result<(Vec<f64>, Vec<f64>, f64), FqiError> {
    let n_cl = theta.w.len();
    let d = n_cl + ACTION_DIM;
    let mut gram = vec![0.0; d * d];
    let mut lin = vec![0.0; d];
    let mut err = 0.0;
    let mut cols = vec![[0.0f64; 4]; d];
    for s in states {
        let (h, g) = normal_equations(&s.terms, theta);
        let Some(p) = h.try_inverse().filter(|p| p.iter().all(|x| x.is_finite())) else {
            continue; // a singular servo (u = 0): no gradient to follow here
        };
        let u = p * g;
        let mut e = [0.0; 4];
        for j in 0..4 {
            let t = s.teacher[j];
            let dropped = mode == BoxMode::Clip
                && ((t >= SATURATED && u[j] >= 1.0) || (t <= -SATURATED && u[j] <= -1.0));
            e[j] = if dropped { f64::NAN } else { u[j] - t };
        }
        for (k, t) in s.terms.iter().enumerate() {
            let mut a = Vector4::zeros();
            for i in 0..4 {
                let mut v = -t.jz[i];
                for j in 0..4 {
                    v += t.jj[sym4_index(i.min(j), i.max(j))] * u[j];
                }
                a[i] = v;
            }
            let c = -(p * a);
            cols[k] = [c[0], c[1], c[2], c[3]];
        }
        for j in 0..ACTION_DIM {
            let mut a = Vector4::zeros();
            a[j] = u[j];
            let c = -(p * a);
            cols[n_cl + j] = [c[0], c[1], c[2], c[3]];
        }
        for row in 0..4 {
            if e[row].is_nan() {
                continue;
            }
            err += e[row] * e[row];
            for i in 0..d {
                let ci = cols[i][row];
                if ci == 0.0 {
                    continue;
                }
                lin[i] += ci * e[row];
                for j in i..d {
                    gram[i * d + j] += ci * cols[j][row];
                }
            }
        }
    }
    let n = states.len() as f64;
    for i in 0..d {
        lin[i] /= n;
        for j in i..d {
            let v = gram[i * d + j] / n;
            gram[i * d + j] = v;
            gram[j * d + i] = v;
        }
    }
    crate::check_finite("imitation: Gauss-Newton matrix", &gram)?;
    Ok((gram, lin, err / n))
}

fn quad(g: &[f64], x: &[f64]) -> f64 {
    let d = x.len();
    let mut s = 0.0;
    for i in 0..d {
        for j in 0..d {
            s += x[i] * g[i * d + j] * x[j];
        }
    }
    s
}

/// The 4 x 4 normal equations of the servo at `theta`.
fn normal_equations(terms: &[ChannelTerms], theta: &Theta) -> (Matrix4<f64>, Vector4<f64>) {
    let mut h = Matrix4::zeros();
    let mut g = Vector4::zeros();
    for (t, &w) in terms.iter().zip(&theta.w) {
        if w == 0.0 {
            continue;
        }
        for i in 0..4 {
            g[i] += w * t.jz[i];
            for j in 0..4 {
                h[(i, j)] += w * t.jj[sym4_index(i.min(j), i.max(j))];
            }
        }
    }
    for j in 0..4 {
        h[(j, j)] += theta.lambda[j];
    }
    (h, g)
}

/// `mean_i (S_i P_i A_i)^T (S_i P_i A_i)`, row-major d x d.
fn preconditioned_gram(
    states: &[LabelledState],
    prev: &Theta,
    mode: BoxMode,
) -> Result<Vec<f64>, FqiError> {
    let n_cl = prev.w.len();
    let d = n_cl + ACTION_DIM;
    let mut gram = vec![0.0; d * d];
    let mut a = vec![[0.0f64; 4]; d]; // columns of A_i, then of P_i A_i
    for s in states {
        let u = Vector4::from(s.teacher);
        for (k, t) in s.terms.iter().enumerate() {
            for (i, ai) in a[k].iter_mut().enumerate() {
                let mut v = -t.jz[i];
                for j in 0..4 {
                    v += t.jj[sym4_index(i.min(j), i.max(j))] * u[j];
                }
                *ai = v;
            }
        }
        for j in 0..ACTION_DIM {
            a[n_cl + j] = [0.0; 4];
            a[n_cl + j][j] = s.teacher[j];
        }
        let (h, g) = normal_equations(&s.terms, prev);
        let p = match h.try_inverse() {
            Some(p) if p.iter().all(|x| x.is_finite()) => p,
            _ => Matrix4::identity(),
        };
        // Rows kept: in clip mode a saturated teacher component is reproduced by any student
        // action beyond the same bound.
        let mut keep = [true; 4];
        if mode == BoxMode::Clip {
            let unclipped = p * g;
            for j in 0..4 {
                let t = s.teacher[j];
                if (t >= SATURATED && unclipped[j] >= 1.0)
                    || (t <= -SATURATED && unclipped[j] <= -1.0)
                {
                    keep[j] = false;
                }
            }
        }
        for col in a.iter_mut() {
            let pc = p * Vector4::from(*col);
            *col = std::array::from_fn(|i| if keep[i] { pc[i] } else { 0.0 });
        }
        for i in 0..d {
            for j in i..d {
                let v: f64 = (0..4).map(|r| a[i][r] * a[j][r]).sum();
                gram[i * d + j] += v;
            }
        }
    }
    let n = states.len() as f64;
    for i in 0..d {
        for j in i..d {
            let v = gram[i * d + j] / n;
            gram[i * d + j] = v;
            gram[j * d + i] = v;
        }
    }
    crate::check_finite("imitation: Gram matrix", &gram)?;
    Ok(gram)
}

/// `min theta^T Q theta + lin^T theta  s.t. theta >= 0, sum_{k<n_cl} w_k = n_cl` (Q symmetric,
/// row-major).
fn solve_normalized(q_mat: &[f64], lin: &[f64], n_cl: usize) -> Result<Vec<f64>, FqiError> {
    let d = lin.len();
    // clarabel: 1/2 x^T P x + q^T x, P upper triangular.
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for j in 0..d {
        for i in 0..=j {
            let v = 2.0 * q_mat[i * d + j];
            if v != 0.0 {
                rowval.push(i);
                nzval.push(v);
            }
        }
        colptr.push(rowval.len());
    }
    let p = CscMatrix::new(d, d, colptr, rowval, nzval);
    let q = lin.to_vec();
    // Rows: sum w = n_cl (zero cone), then -theta + s = 0, s >= 0.
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for j in 0..d {
        if j < n_cl {
            rowval.push(0);
            nzval.push(1.0);
        }
        rowval.push(1 + j);
        nzval.push(-1.0);
        colptr.push(rowval.len());
    }
    let a = CscMatrix::new(1 + d, d, colptr, rowval, nzval);
    let mut b = vec![0.0; 1 + d];
    b[0] = n_cl as f64;
    let cones = [
        SupportedConeT::ZeroConeT(1),
        SupportedConeT::NonnegativeConeT(d),
    ];
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        // The objective is O(1) by construction (theta0's action error is 1): tight
        // tolerances cost a few iterations of a 50-variable QP and make the synthetic
        // recovery exact to 1e-6.
        .tol_gap_abs(1e-12)
        .tol_gap_rel(1e-12)
        .tol_feas(1e-12)
        .tol_ktratio(1e-10)
        .max_iter(500)
        .build()
        .map_err(|e| FqiError::QpSetup {
            context: "imitation fit: settings",
            message: e.to_string(),
        })?;
    let mut solver =
        DefaultSolver::new(&p, &q, &a, &b, &cones, settings).map_err(|e| FqiError::QpSetup {
            context: "imitation fit",
            message: e.to_string(),
        })?;
    solver.solve();
    let sol = &solver.solution;
    QpStatus::from(sol.status).usable("imitation fit", sol.iterations)?;
    let mut x: Vec<f64> = sol.x.iter().map(|v| v.max(0.0)).collect();
    // Restore the normalization exactly after clamping the solver's tiny negatives.
    let s: f64 = x[..n_cl].iter().sum();
    if s > 0.0 {
        let f = n_cl as f64 / s;
        x.iter_mut().for_each(|v| *v *= f);
    }
    crate::check_finite("imitation fit: theta", &x)?;
    Ok(x)
}

/// One DAgger round's record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImitationRound {
    pub round: usize,
    /// Who flew it: "teacher" or "student".
    pub actor: String,
    /// Mean cost of the round's own (noise-free) trajectories.
    pub rollout_cost: f64,
    /// States labelled this round, and fitted after it (aggregated or not).
    pub new_states: usize,
    pub fit: ImitationFit,
    /// Validation of the round's fit.
    pub validation: EvalStats,
}

/// What [`run`] returns.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImitationResult {
    /// The validated theta with the lowest validation cost (theta = 1 among them).
    pub best_theta: Theta,
    /// Which: 0 theta = 1, r + 1 round r's fit.
    pub best_index: usize,
    /// theta = 1's validation.
    pub validation_theta0: EvalStats,
    pub rounds: Vec<ImitationRound>,
    /// Trajectories flown to label states (rounds x rollouts_per_round).
    pub training_trajectories: usize,
    /// Validation trajectories (rounds + 1 validations).
    pub selection_trajectories: usize,
}

/// DAgger with the inverse-optimal-control fit:
///
/// ```text
/// theta_0 = 1; v_0 = validation cost of theta_0;  D = {}
/// for r = 0 .. rounds-1:
///     fly round r's episodes (r = 0: `first`; then the student theta_r), the teacher labels them
///     D = D + those states   (or only those, without `aggregate`)
///     theta_{r+1} = fit_theta(D, from theta = 1);  v_{r+1} = its validation cost
/// return the theta_j with the lowest v_j (the first of equals)
/// ```
pub fn run(
    src: &mut dyn TeacherSource,
    p: &ImitateParams,
    progress: Progress,
) -> Result<ImitationResult, FqiError> {
    p.validate()?;
    let n_cl = src.n_cl();
    let ones = Theta::ones(n_cl);
    let servo = |theta: &Theta| PolicySpec::Servo {
        theta: theta.clone(),
        mode: p.mode,
    };
    let validation = Seeds::validation_from(0, p.validation_episodes)?;
    let validation_theta0 = evaluate(src, &servo(&ones), &validation)?;
    let mut best = (validation_theta0.mean, 0usize, ones.clone());
    let mut student = ones.clone();
    let mut data: Vec<LabelledState> = Vec::new();
    let mut rounds = Vec::with_capacity(p.rounds);
    for r in 0..p.rounds {
        let episodes = Seeds::training(p.offset + r, p.rollouts_per_round)?;
        let teacher_flies = r == 0 && p.first == FirstActor::Teacher;
        let actor = if teacher_flies {
            Actor::Teacher
        } else {
            Actor::Student(servo(&student))
        };
        let flown = src.labelled_rollouts(&actor, &episodes)?;
        if flown.len() != episodes.len() {
            return Err(FqiError::shape(
                "imitation: labelled rollouts returned by the source",
                episodes.len(),
                flown.len(),
            ));
        }
        let rollout_cost = flown.iter().map(|f| f.total_cost).sum::<f64>() / flown.len() as f64;
        if !p.aggregate {
            data.clear();
        }
        let before = data.len();
        data.extend(flown.into_iter().flat_map(|f| f.states));
        let new_states = data.len() - before;
        let fit = fit_theta(&data, &ones, p.reg, p.mode, p.passes)?;
        let validation = evaluate(src, &servo(&fit.theta), &validation)?;
        if progress == Progress::Bar {
            eprintln!(
                "imitate round {r}: {} flew {} episodes (cost {rollout_cost:.2}), {} states, \
                 residual {:.3} (theta = 1: {:.3}), validation {:.3}",
                if teacher_flies { "teacher" } else { "student" },
                episodes.len(),
                data.len(),
                fit.residual,
                fit.residual_theta0,
                validation.mean
            );
        }
        if validation.mean < best.0 {
            best = (validation.mean, r + 1, fit.theta.clone());
        }
        student = fit.theta.clone();
        rounds.push(ImitationRound {
            round: r,
            actor: if teacher_flies { "teacher" } else { "student" }.into(),
            rollout_cost,
            new_states,
            fit,
            validation,
        });
    }
    Ok(ImitationResult {
        best_theta: best.2,
        best_index: best.1,
        validation_theta0,
        training_trajectories: p.rounds * p.rollouts_per_round,
        selection_trajectories: (p.rounds + 1) * p.validation_episodes,
        rounds,
    })
}

/// How much of the teacher's action the servo family reproduces on `states` (held out):
/// the relative action error of `theta`, of theta = 1, and of the family's best fit to these
/// very states (`reg` and `passes` as the method's; its floor on them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Residuals {
    pub states: usize,
    pub theta: f64,
    pub theta0: f64,
    pub in_sample_fit: f64,
}

pub fn residuals(
    states: &[LabelledState],
    theta: &Theta,
    reg: f64,
    mode: BoxMode,
    passes: usize,
) -> Result<Residuals, FqiError> {
    let ones = Theta::ones(theta.w.len());
    let fit = fit_theta(states, &ones, reg, mode, passes)?;
    Ok(Residuals {
        states: states.len(),
        theta: relative_action_error(states, theta, mode)?,
        theta0: fit.residual_theta0,
        in_sample_fit: fit.residual,
    })
}

/// A servo as the teacher, over any rollout source (tests and the toy world): its labels are
/// its own actions on the servo terms the source records.
pub struct ServoTeacher<'a> {
    pub source: &'a mut dyn RolloutSource,
    pub teacher: PolicySpec,
}

impl RolloutSource for ServoTeacher<'_> {
    fn n_cl(&self) -> usize {
        self.source.n_cl()
    }

    fn run_rollouts(&mut self, req: RolloutRequest<'_>) -> Result<Vec<Rollout>, FqiError> {
        self.source.run_rollouts(req)
    }
}

impl TeacherSource for ServoTeacher<'_> {
    fn labelled_rollouts(
        &mut self,
        actor: &Actor,
        episodes: &[Episode],
    ) -> Result<Vec<LabelledRollout>, FqiError> {
        let policy = match actor {
            Actor::Teacher => &self.teacher,
            Actor::Student(p) => p,
        };
        let rollouts = self.source.rollouts(policy, 0.0, 0, episodes, true)?;
        rollouts
            .into_iter()
            .map(|r| {
                let states = r
                    .transitions
                    .into_iter()
                    .map(|t| {
                        let u = crate::rollout::policy_action(&self.teacher, &t.state)?;
                        Ok(LabelledState {
                            teacher: u.map(|x| x.clamp(-1.0, 1.0)),
                            terms: t.state,
                        })
                    })
                    .collect::<Result<Vec<_>, FqiError>>()?;
                Ok(LabelledRollout {
                    total_cost: r.total_cost,
                    steps: r.costs.len(),
                    states,
                })
            })
            .collect()
    }
}
