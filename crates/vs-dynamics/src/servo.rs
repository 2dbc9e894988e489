//! The servo of SPEC section 4:
//! u = argmin_u sum_{c,l} w_cl / |y_cl| |y*_cl - f_cl(y_cl, u)|^2 + sum_j lambda_j u_j^2.
//!
//! The model is linear in u (f = f(y,0) + J u), so with z = y* - f(y,0) the objective is
//! sum_cl w_cl (zz_cl - 2 u.jz_cl + u^T jj_cl u) + u^T diag(lambda) u, where the
//! [`ChannelTerms`] zz = z^T z / |y|, jz = J^T z / |y|, jj = J^T J / |y| hold everything
//! one (channel, level) contributes. The same terms give FQI's features phi(s, u).

pub use crate::error::{ServoError, ThetaError};
use nalgebra::{Matrix4, Vector4};

/// Number of action dimensions (vx, vy, vz, wz).
pub const ACTION_DIM: usize = 4;

/// Index of (i, j), i <= j, in the packed upper triangle of a symmetric 4x4 matrix.
pub const fn sym4_index(i: usize, j: usize) -> usize {
    let (i, j) = if i <= j { (i, j) } else { (j, i) };
    // rows: (0,0..3) -> 0..3, (1,1..3) -> 4..6, (2,2..3) -> 7..8, (3,3) -> 9
    match i {
        0 => j,
        1 => 3 + j,
        2 => 5 + j,
        _ => 9,
    }
}

/// What one (channel, level) contributes to the servo objective, already divided by |y_cl|.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ChannelTerms {
    /// z^T z / |y|
    pub zz: f64,
    /// J^T z / |y|
    pub jz: [f64; 4],
    /// J^T J / |y|, packed upper triangle (see [`sym4_index`]).
    pub jj: [f64; 10],
}

impl ChannelTerms {
    /// |z - J u|^2 / |y| for this (channel, level): FQI's feature phi_cl(s, u).
    pub fn error(&self, u: &[f64; 4]) -> f64 {
        let lin: f64 = (0..4).map(|i| u[i] * self.jz[i]).sum();
        self.zz - 2.0 * lin + self.action_sq(u)
    }

    /// |J u|^2 / |y|: how far action `u` moves this term's prediction.
    pub fn action_sq(&self, u: &[f64; 4]) -> f64 {
        let mut quad = 0.0;
        for i in 0..4 {
            for j in 0..4 {
                quad += u[i] * self.jj[sym4_index(i, j)] * u[j];
            }
        }
        quad
    }
}

/// A spatial window on the servo's feature errors (not in the paper; issue 22): position p of
/// every level weighs its squared error and its Jacobian rows by
/// m(p) = exp(-|p - center|^2 / (2 sigma^2)), scaled so that m has mean 1 on each level
/// (theta and lambda keep their meaning and scale). Positions are in fractions of the image
/// width from the top-left corner (`center = [x, y]`; the map's cell centres), so one window
/// fits every level and resolution mode. The task puts the target at the image centre of the
/// goal, `Window::centered`; a static background the goal shows (crosswalks, stop lines,
/// kerbs) then weighs little against the target, which the plain servo would rather let go
/// than move off the background it matches.
///
/// `growth` widens the window level by level (issue 35): level l (0: the finest map) has std
/// sigma x growth^l, so that the coarse levels, whose cells see far, can still weigh a target
/// that has left the fine level's window. 1 (the default) is one sigma on every level.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Window {
    /// Standard deviation, in fractions of the image width (0.125: 16 px of 128), on the
    /// finest level.
    pub sigma: f64,
    /// Centre `[x, y]`, in fractions of the image width and height.
    pub center: [f64; 2],
    /// Each coarser level's std over the finer one's (1: the same sigma on every level;
    /// left out of the written form then, as before growth existed).
    #[serde(default = "Window::one", skip_serializing_if = "Window::is_one")]
    pub growth: f64,
}

impl Window {
    /// Sigmas the window accepts (fractions of the image width).
    pub const SIGMA: std::ops::RangeInclusive<f64> = 0.01..=4.0;
    /// The image centre, where the task's goal shows the target.
    pub const CENTER: [f64; 2] = [0.5, 0.5];
    /// Growths the window accepts (each coarser level's sigma over the finer one's).
    pub const GROWTH: std::ops::RangeInclusive<f64> = 0.25..=4.0;

    fn one() -> f64 {
        1.0
    }

    fn is_one(growth: &f64) -> bool {
        *growth == 1.0
    }

    /// A window of std `sigma` centred on the image.
    pub fn centered(sigma: f64) -> Result<Self, ServoError> {
        let w = Self {
            sigma,
            center: Self::CENTER,
            growth: 1.0,
        };
        w.validate()?;
        Ok(w)
    }

    /// The window of a user-facing sigma (the config key, Python's `window=`, `onboard
    /// --window`): 0 is none (the paper's servo), anything else a centred window, checked.
    pub fn from_sigma(sigma: f64) -> Result<Option<Self>, ServoError> {
        if sigma == 0.0 {
            Ok(None)
        } else {
            Self::centered(sigma).map(Some)
        }
    }

    /// Check sigma (finite, within [`Window::SIGMA`]), the centre (finite, in [0, 1]^2) and
    /// the growth (finite, within [`Window::GROWTH`]).
    pub fn validate(&self) -> Result<(), ServoError> {
        let center = "0..=1 (fractions of the image)";
        match first_out_of_range([
            (
                "sigma",
                self.sigma,
                Self::SIGMA,
                "0.01..=4 (fractions of the image width)",
            ),
            ("center x", self.center[0], 0.0..=1.0, center),
            ("center y", self.center[1], 0.0..=1.0, center),
            ("growth", self.growth, Self::GROWTH, "0.25..=4"),
        ]) {
            Some((what, value, valid)) => Err(ServoError::Window { what, value, valid }),
            None => Ok(()),
        }
    }

    /// The square roots of the weights m(p) of an `h` x `w` map at the finest level's sigma,
    /// row-major (the servo multiplies z and J by them, so that the terms weigh by m).
    pub fn sqrt_weights(&self, h: usize, w: usize) -> Vec<f32> {
        self.sqrt_weights_at(self.sigma, h, w)
    }

    /// The std of level `level` (0: the finest): sigma x growth^level.
    pub fn level_sigma(&self, level: usize) -> f64 {
        self.sigma * self.growth.powi(level as i32)
    }

    /// [`Window::sqrt_weights`] with std `sigma`.
    fn sqrt_weights_at(&self, sigma: f64, h: usize, w: usize) -> Vec<f32> {
        let (hf, wf) = (h as f64, w as f64);
        let aspect = hf / wf;
        let mut m: Vec<f64> = (0..h * w)
            .map(|p| {
                let (i, j) = ((p / w) as f64, (p % w) as f64);
                let dx = (j + 0.5) / wf - self.center[0];
                let dy = ((i + 0.5) / hf - self.center[1]) * aspect;
                (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp()
            })
            .collect();
        let mean = m.iter().sum::<f64>() / m.len().max(1) as f64;
        // A window far narrower than a cell may underflow everywhere: weigh the map evenly
        // rather than by 0 / 0.
        if !(mean > 0.0 && mean.is_finite()) {
            m.iter_mut().for_each(|v| *v = 1.0);
        } else {
            m.iter_mut().for_each(|v| *v /= mean);
        }
        m.into_iter().map(|v| v.sqrt() as f32).collect()
    }

    /// The square-root weights of every level of a pyramid with `sizes` (h, w), finest first,
    /// each at its [`Window::level_sigma`].
    pub fn pyramid_weights(&self, sizes: &[(usize, usize)]) -> WindowWeights {
        WindowWeights {
            levels: sizes
                .iter()
                .enumerate()
                .map(|(l, &(h, w))| self.sqrt_weights_at(self.level_sigma(l), h, w))
                .collect(),
        }
    }
}

/// The servo's feedforward of its prediction residual (not in the paper; issue 22). The
/// bilinear model predicts how the features move with the camera; what it does not explain
/// step after step is mostly the target's own motion (the car drives on). The servo keeps
/// an exponential mean R of the residuals r_t = y_t - f(y_{t-1}, u_{t-1}) and expects that
/// motion again: it servos on the goal y* - gain R, i.e. on z = y* - f(y, 0) - gain R, so
/// that y_{t+1} = f(y_t, u) + R meets y*. Against a steadily moving target this removes the
/// one-step servo's lag, like the integral action of a classical controller. The mean
/// starts with the first residual of an episode (a new goal clears it).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Feedforward {
    /// The exponential mean's rate alpha: R <- (1 - alpha) R + alpha r (1: the last
    /// residual alone).
    pub rate: f64,
    /// How much of R the servo expects again (1: all of it).
    pub gain: f64,
}

impl Feedforward {
    /// Rates the feedforward accepts.
    pub const RATE: std::ops::RangeInclusive<f64> = 0.001..=1.0;
    /// Gains the feedforward accepts.
    pub const GAIN: std::ops::RangeInclusive<f64> = 0.0..=4.0;

    /// The feedforward of a user-facing rate (the config key, Python's `feedforward=`,
    /// `onboard --feedforward`): 0 is none (the paper's servo), anything else that rate with
    /// gain 1, checked.
    pub fn from_rate(rate: f64) -> Result<Option<Self>, ServoError> {
        if rate == 0.0 {
            return Ok(None);
        }
        let f = Self { rate, gain: 1.0 };
        f.validate()?;
        Ok(Some(f))
    }

    /// Check the rate (finite, within [`Feedforward::RATE`]) and the gain (finite, within
    /// [`Feedforward::GAIN`]).
    pub fn validate(&self) -> Result<(), ServoError> {
        match first_out_of_range([
            ("rate", self.rate, Self::RATE, "0.001..=1"),
            ("gain", self.gain, Self::GAIN, "0..=4"),
        ]) {
            Some((what, value, valid)) => Err(ServoError::Feedforward { what, value, valid }),
            None => Ok(()),
        }
    }
}

/// The first of `checks` (name, value, valid range, that range as errors state it) whose value
/// is not finite and within its range: its name, value and stated range.
fn first_out_of_range<const N: usize>(
    checks: [(
        &'static str,
        f64,
        std::ops::RangeInclusive<f64>,
        &'static str,
    ); N],
) -> Option<(&'static str, f64, &'static str)> {
    checks
        .into_iter()
        .find(|(_, value, range, _)| !(value.is_finite() && range.contains(value)))
        .map(|(what, value, _, valid)| (what, value, valid))
}

/// A [`Window`]'s square-root weights per pyramid level (row-major maps).
#[derive(Clone, Debug, PartialEq)]
pub struct WindowWeights {
    pub levels: Vec<Vec<f32>>,
}

/// How the servo treats the action bounds [-1, 1]^4. Spelled `"clip"` and `"exact"` in
/// configs, bundles, Python and on the command line (files written before 2026-12-24 said
/// `"Clip"` / `"Exact"`, which still load).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BoxMode {
    /// Unconstrained minimiser, then clipped (the authors' default).
    #[default]
    Clip,
    /// Exact minimiser over the box.
    Exact,
}

impl<'de> serde::Deserialize<'de> for BoxMode {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(|e| match e {
            // The message alone: whoever reads the spec names it once.
            ServoError::Spec(m) => serde::de::Error::custom(m),
            e => serde::de::Error::custom(e),
        })
    }
}

impl BoxMode {
    /// The mode's one spelling.
    pub fn key(self) -> &'static str {
        match self {
            BoxMode::Clip => "clip",
            BoxMode::Exact => "exact",
        }
    }
}

/// What a parser says when it reads box mode `"box"`: the mode's one spelling is `"exact"`.
pub const BOX_SPELLING_NOTE: &str = "box mode \"box\" is read as \"exact\" (the exact solve over \
     the box), its one spelling since 2026-12-24: write \"exact\"";

std::thread_local! {
    static SPELLING_NOTES: std::cell::RefCell<Vec<&'static str>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// The notes the servo's parsers left on this thread since the last call: an old spelling
/// read as its new one (today only [`BOX_SPELLING_NOTE`]). The parsers accept the old
/// spelling and say so here, since the lean servo build has no logger; an entry point
/// (the binaries, the Python bindings) passes them on to its user, once each.
pub fn take_spelling_notes() -> Vec<&'static str> {
    SPELLING_NOTES.with(|n| {
        let mut v = std::mem::take(&mut *n.borrow_mut());
        v.dedup();
        v
    })
}

impl std::str::FromStr for BoxMode {
    type Err = ServoError;

    /// `"clip"` or `"exact"`; `"box"` (Python's spelling before 2026-12-24) reads as
    /// `"exact"` and leaves [`BOX_SPELLING_NOTE`] for the caller ([`take_spelling_notes`]).
    fn from_str(s: &str) -> Result<Self, ServoError> {
        match s {
            "clip" | "Clip" => Ok(BoxMode::Clip),
            "exact" | "Exact" => Ok(BoxMode::Exact),
            "box" => {
                SPELLING_NOTES.with(|n| n.borrow_mut().push(BOX_SPELLING_NOTE));
                Ok(BoxMode::Exact)
            }
            other => Err(ServoError::Spec(format!(
                "box mode {other:?}: valid \"clip\" or \"exact\""
            ))),
        }
    }
}

/// The weighted normal equations H u = g of the servo, H = sum w jj + diag(lambda), g = sum w jz.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormalEquations {
    pub h: Matrix4<f64>,
    pub g: Vector4<f64>,
}

impl NormalEquations {
    /// Accumulate `sum_k w[k] * terms[k]` plus the action penalty; `w` holds one weight per
    /// (channel, level) term. A term whose weight is 0 is skipped (so it cannot contribute a
    /// NaN).
    pub fn accumulate(
        terms: &[ChannelTerms],
        w: &[f64],
        lambda: &[f64; 4],
    ) -> Result<Self, ServoError> {
        if terms.len() != w.len() {
            return Err(ServoError::Length {
                what: "servo weights w (one per (channel, level) term)",
                expected: terms.len(),
                found: w.len(),
            });
        }
        let mut jj = [0.0f64; 10];
        let mut jz = [0.0f64; 4];
        for (t, &wk) in terms.iter().zip(w) {
            if wk == 0.0 {
                continue;
            }
            for k in 0..10 {
                jj[k] += wk * t.jj[k];
            }
            for k in 0..4 {
                jz[k] += wk * t.jz[k];
            }
        }
        let mut h = Matrix4::from_fn(|i, j| jj[sym4_index(i, j)]);
        for j in 0..4 {
            h[(j, j)] += lambda[j];
        }
        Ok(Self {
            h,
            g: Vector4::from(jz),
        })
    }

    /// Solve for the action. A finite but singular system gives u = 0 (SPEC section 4); a
    /// system holding NaN or infinity is an error, never a silent u = 0: it means the model,
    /// the features or theta are corrupt.
    pub fn solve(&self, mode: BoxMode) -> Result<[f64; 4], ServoError> {
        if let Some(i) = self.h.iter().position(|x| !x.is_finite()) {
            return Err(ServoError::NonFinite {
                what: "H (column-major)",
                index: i,
                value: self.h[i],
            });
        }
        if let Some(i) = self.g.iter().position(|x| !x.is_finite()) {
            return Err(ServoError::NonFinite {
                what: "g",
                index: i,
                value: self.g[i],
            });
        }
        let Some(u) = self.h.cholesky().map(|c| c.solve(&self.g)) else {
            return Ok([0.0; 4]);
        };
        // Finite data whose solution overflows: numerically singular, the same rule.
        if !u.iter().all(|x| x.is_finite()) {
            return Ok([0.0; 4]);
        }
        Ok(match mode {
            BoxMode::Clip => std::array::from_fn(|j| u[j].clamp(-1.0, 1.0)),
            BoxMode::Exact => {
                if u.iter().all(|x| x.abs() <= 1.0) {
                    std::array::from_fn(|j| u[j])
                } else {
                    self.solve_box()
                }
            }
        })
    }

    /// Exact minimiser of 1/2 u^T H u - g^T u over [-1, 1]^4 by enumerating the 3^4 active sets
    /// (each coordinate free, at -1 or at +1): H is positive definite, so the optimum is the
    /// best feasible point among these KKT candidates.
    ///
    /// Allocation-free: for an active set, the free coordinates solve H_ff x = g_f - H_fa u_a,
    /// written as one 4x4 system whose fixed rows and columns are replaced by the identity
    /// (still positive definite).
    fn solve_box(&self) -> [f64; 4] {
        let mut best = [0.0f64; 4];
        let mut best_val = f64::INFINITY;
        for code in 0..81u32 {
            let mut state = [0i8; 4]; // 0 free, -1 lower, +1 upper
            let mut c = code;
            for s in state.iter_mut() {
                *s = (c % 3) as i8 - 1;
                c /= 3;
            }
            let fixed = |j: usize| state[j] != 0;
            let mut m = Matrix4::<f64>::identity();
            let mut rhs = Vector4::<f64>::zeros();
            for i in 0..4 {
                if fixed(i) {
                    rhs[i] = state[i] as f64;
                    continue;
                }
                rhs[i] = self.g[i];
                for j in 0..4 {
                    if fixed(j) {
                        rhs[i] -= self.h[(i, j)] * state[j] as f64;
                    } else {
                        m[(i, j)] = self.h[(i, j)];
                    }
                }
            }
            let Some(x) = m.cholesky().map(|ch| ch.solve(&rhs)) else {
                continue;
            };
            if x.iter().any(|v| v.abs() > 1.0 + 1e-12 || !v.is_finite()) {
                continue;
            }
            let u: [f64; 4] = std::array::from_fn(|j| x[j].clamp(-1.0, 1.0));
            let uv = Vector4::from(u);
            let val = 0.5 * uv.dot(&(self.h * uv)) - self.g.dot(&uv);
            if val < best_val {
                best_val = val;
                best = u;
            }
        }
        best
    }
}

/// The servo action for one state: accumulate and solve (errors as
/// [`NormalEquations::accumulate`] and [`NormalEquations::solve`]).
pub fn servo_action(
    terms: &[ChannelTerms],
    w: &[f64],
    lambda: &[f64; 4],
    mode: BoxMode,
) -> Result<[f64; 4], ServoError> {
    NormalEquations::accumulate(terms, w, lambda)?.solve(mode)
}

/// Servo parameters theta = (w, lambda) >= 0 (SPEC sections 4-5).
/// `w[k]` weights (channel c, level l) with the project-wide flat index k = l * C + c.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Theta {
    pub w: Vec<f64>,
    pub lambda: [f64; 4],
}

impl Theta {
    /// The paper's initialisation: w = 1, lambda = 1.
    pub fn ones(n_cl: usize) -> Self {
        Self {
            w: vec![1.0; n_cl],
            lambda: [1.0; 4],
        }
    }

    /// Number of parameters, |theta| = n_cl + 4.
    pub fn len(&self) -> usize {
        self.w.len() + ACTION_DIM
    }

    pub fn is_empty(&self) -> bool {
        self.w.is_empty()
    }

    /// theta as one vector (w then lambda), the order FQI's features phi use.
    pub fn to_vec(&self) -> Vec<f64> {
        self.w.iter().copied().chain(self.lambda).collect()
    }

    /// Inverse of [`Theta::to_vec`]; `v.len()` must be at least 5.
    pub fn from_slice(v: &[f64]) -> Result<Self, ThetaError> {
        if v.len() <= ACTION_DIM {
            return Err(ThetaError::Length {
                expected_at_least: ACTION_DIM + 1,
                found: v.len(),
            });
        }
        let n = v.len() - ACTION_DIM;
        let t = Self {
            w: v[..n].to_vec(),
            lambda: std::array::from_fn(|j| v[n + j]),
        };
        t.validate(n)?;
        Ok(t)
    }

    /// Parse theta from JSON, `{"w": [...], "lambda": [l0, l1, l2, l3]}` (what
    /// [`Theta::save`] and serde write), and check it: at least one weight, every entry finite
    /// and >= 0. The number of weights is checked against a model later, by
    /// [`Theta::validate`].
    pub fn from_json_str(json: &str) -> Result<Self, ThetaError> {
        let t: Theta = serde_json::from_str(json).map_err(|e| ThetaError::Parse(e.to_string()))?;
        t.check_nonempty()?;
        t.validate(t.w.len())?;
        Ok(t)
    }

    /// Read and check a theta file written by [`Theta::save`] (see [`Theta::from_json_str`]).
    pub fn load(path: impl AsRef<std::path::Path>) -> crate::Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| crate::DynamicsError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json_str(&text).map_err(|source| crate::DynamicsError::ThetaFile {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Write theta as pretty JSON to `path` atomically (temporary file + rename): a reader
    /// never sees a partial file, and a failed save leaves no file behind.
    pub fn save(&self, path: impl AsRef<std::path::Path>) -> crate::Result<()> {
        let path = path.as_ref();
        let file_err = |source| crate::DynamicsError::ThetaFile {
            path: path.to_path_buf(),
            source,
        };
        self.check_nonempty().map_err(file_err)?;
        self.validate(self.w.len()).map_err(file_err)?;
        let json = serde_json::to_string_pretty(self)
            .map_err(|e| file_err(ThetaError::Parse(e.to_string())))?;
        crate::io::write_atomic(path, json.as_bytes())
    }

    fn check_nonempty(&self) -> Result<(), ThetaError> {
        if self.w.is_empty() {
            return Err(ThetaError::Length {
                expected_at_least: 1,
                found: 0,
            });
        }
        Ok(())
    }

    /// Check length, finiteness and theta >= 0.
    pub fn validate(&self, n_cl: usize) -> Result<(), ThetaError> {
        if self.w.len() != n_cl {
            return Err(ThetaError::Length {
                expected_at_least: n_cl,
                found: self.w.len(),
            });
        }
        for (i, &x) in self.w.iter().chain(self.lambda.iter()).enumerate() {
            if !x.is_finite() || x < 0.0 {
                return Err(ThetaError::Value { index: i, value: x });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Terms of random (J, z) of `n` rows, computed directly.
    fn random_terms(rng: &mut ChaCha8Rng, n: usize, scale: f64) -> ChannelTerms {
        let mut t = ChannelTerms::default();
        for _ in 0..n {
            let j: [f64; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let z = scale * rng.random_range(-1.0..1.0);
            t.zz += z * z / n as f64;
            for a in 0..4 {
                t.jz[a] += j[a] * z / n as f64;
                for b in a..4 {
                    t.jj[sym4_index(a, b)] += j[a] * j[b] / n as f64;
                }
            }
        }
        t
    }

    /// The servo objective, evaluated through `ChannelTerms::error` (not through H and g).
    fn objective(terms: &[ChannelTerms], w: &[f64], lambda: &[f64; 4], u: &[f64; 4]) -> f64 {
        terms
            .iter()
            .zip(w)
            .map(|(t, &wk)| wk * t.error(u))
            .sum::<f64>()
            + (0..4).map(|j| lambda[j] * u[j] * u[j]).sum::<f64>()
    }

    fn instance(rng: &mut ChaCha8Rng, scale: f64) -> (Vec<ChannelTerms>, Vec<f64>, [f64; 4]) {
        let terms: Vec<ChannelTerms> = (0..6).map(|_| random_terms(rng, 5, scale)).collect();
        let w: Vec<f64> = (0..6).map(|_| rng.random_range(0.0..2.0)).collect();
        let lambda = std::array::from_fn(|_| rng.random_range(0.0..0.5));
        (terms, w, lambda)
    }

    #[test]
    fn a_window_weighs_the_centre_most_with_mean_one_and_refuses_bad_values() {
        let w = Window::centered(0.125).unwrap();
        for (h, wd) in [(32, 32), (16, 16), (8, 8), (4, 8)] {
            let s = w.sqrt_weights(h, wd);
            assert_eq!(s.len(), h * wd);
            let mean: f64 = s.iter().map(|v| (v * v) as f64).sum::<f64>() / s.len() as f64;
            assert!((mean - 1.0).abs() < 1e-5, "{h}x{wd}: mean {mean}");
            // Symmetric about the centre, largest there, smallest in the corners.
            let at = |i: usize, j: usize| s[i * wd + j];
            assert_eq!(at(0, 0), at(h - 1, wd - 1));
            assert!(at(h / 2, wd / 2) > at(0, wd / 2) && at(0, wd / 2) > at(0, 0));
        }
        // Off-centre: the weight follows the centre.
        let off = Window {
            sigma: 0.1,
            center: [0.25, 0.5],
            growth: 1.0,
        };
        let s = off.sqrt_weights(8, 8);
        assert!(s[4 * 8 + 1] > s[4 * 8 + 6]);
        // A window narrower than a cell between cell centres still weighs something finite.
        let tiny = Window {
            sigma: 0.01,
            center: [0.0, 0.0],
            growth: 1.0,
        };
        assert!(tiny.sqrt_weights(8, 8).iter().all(|v| v.is_finite()));
        for bad in [0.0, -0.1, f64::NAN, f64::INFINITY, 5.0] {
            let e = Window::centered(bad).unwrap_err().to_string();
            assert!(e.contains("sigma"), "{e}");
        }
        // The user-facing sigma: 0 is none, anything else must be a valid window.
        assert_eq!(Window::from_sigma(0.0), Ok(None));
        assert_eq!(Window::from_sigma(0.125), Ok(Some(w)));
        assert!(Window::from_sigma(-0.1).is_err());
        let e = Window {
            sigma: 0.1,
            center: [0.5, -0.1],
            growth: 1.0,
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("center y"), "{e}");
    }

    #[test]
    fn a_growing_window_widens_level_by_level_and_growth_one_is_one_sigma() {
        let sizes = [(32, 32), (16, 16), (8, 8)];
        // Growth 1: every level at the one sigma, exactly as before growth existed.
        let flat = Window::centered(0.0625).unwrap();
        let same = flat.pyramid_weights(&sizes);
        for (l, &(h, w)) in sizes.iter().enumerate() {
            assert_eq!(same.levels[l], flat.sqrt_weights(h, w), "level {l}");
        }
        // Growth 2: level l is the centred window of sigma 0.0625 x 2^l.
        let grow = Window {
            growth: 2.0,
            ..flat
        };
        assert_eq!(grow.validate(), Ok(()));
        let wide = grow.pyramid_weights(&sizes);
        for (l, &(h, w)) in sizes.iter().enumerate() {
            let at_level = Window::centered(0.0625 * f64::powi(2.0, l as i32)).unwrap();
            assert_eq!(wide.levels[l], at_level.sqrt_weights(h, w), "level {l}");
        }
        // The finest level is unchanged; a coarser one weighs its corner more than before.
        assert_eq!(wide.levels[0], same.levels[0]);
        assert!(wide.levels[2][0] > same.levels[2][0]);
        for bad in [0.0, 0.2, 5.0, f64::NAN, f64::INFINITY] {
            let e = Window {
                growth: bad,
                ..flat
            }
            .validate()
            .unwrap_err()
            .to_string();
            assert!(e.contains("growth"), "{bad}: {e}");
        }
    }

    #[test]
    fn sym4_index_packs_the_upper_triangle() {
        let mut seen = [false; 10];
        for i in 0..4 {
            for j in i..4 {
                let k = sym4_index(i, j);
                assert!(!seen[k]);
                seen[k] = true;
                assert_eq!(sym4_index(j, i), k);
            }
        }
        assert!(seen.iter().all(|&s| s));
    }

    #[test]
    fn clip_mode_is_the_clipped_stationary_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(50);
        for _ in 0..50 {
            let (terms, w, lambda) = instance(&mut rng, 0.3);
            let ne = NormalEquations::accumulate(&terms, &w, &lambda).unwrap();
            // Unconstrained minimiser by an independent route: LU solve, then check the
            // objective's finite-difference gradient vanishes there.
            let u_lu = ne.h.lu().solve(&ne.g).unwrap();
            let u: [f64; 4] = std::array::from_fn(|j| u_lu[j]);
            for j in 0..4 {
                let (mut up, mut um) = (u, u);
                up[j] += 1e-4;
                um[j] -= 1e-4;
                let d = (objective(&terms, &w, &lambda, &up) - objective(&terms, &w, &lambda, &um))
                    / 2e-4;
                assert!(d.abs() < 1e-6, "gradient {d}");
            }
            let got = ne.solve(BoxMode::Clip).unwrap();
            for j in 0..4 {
                assert!((got[j] - u[j].clamp(-1.0, 1.0)).abs() < 1e-9);
            }
            assert_eq!(
                got,
                servo_action(&terms, &w, &lambda, BoxMode::Clip).unwrap()
            );
        }
    }

    #[test]
    fn exact_mode_matches_projected_gradient_descent() {
        let mut rng = ChaCha8Rng::seed_from_u64(51);
        let mut some_active = 0;
        for _ in 0..40 {
            // A large z scale pushes the unconstrained minimiser outside the box.
            let (terms, w, lambda) = instance(&mut rng, 4.0);
            let ne = NormalEquations::accumulate(&terms, &w, &lambda).unwrap();
            let exact = ne.solve(BoxMode::Exact).unwrap();
            let mut u = [0.0f64; 4];
            let step = 1.0 / (2.0 * ne.h.norm());
            for _ in 0..20_000 {
                for j in 0..4 {
                    let grad: f64 =
                        2.0 * ((0..4).map(|k| ne.h[(j, k)] * u[k]).sum::<f64>() - ne.g[j]);
                    u[j] = (u[j] - step * grad).clamp(-1.0, 1.0);
                }
            }
            let (fe, fp) = (
                objective(&terms, &w, &lambda, &exact),
                objective(&terms, &w, &lambda, &u),
            );
            assert!(
                fe <= fp + 1e-9,
                "exact {fe} worse than projected gradient {fp}"
            );
            assert!(
                exact.iter().zip(&u).all(|(a, b)| (a - b).abs() < 1e-4),
                "{exact:?} vs {u:?}"
            );
            assert!(exact.iter().all(|v| v.abs() <= 1.0));
            if exact.iter().any(|v| v.abs() == 1.0) {
                some_active += 1;
            }
            let clip = ne.solve(BoxMode::Clip).unwrap();
            assert!(fe <= objective(&terms, &w, &lambda, &clip) + 1e-12);
        }
        assert!(
            some_active > 10,
            "the instances should exercise the box ({some_active})"
        );
    }

    #[test]
    fn singular_system_gives_zero_action_but_a_non_finite_one_is_an_error() {
        let terms = vec![ChannelTerms {
            zz: 1.0,
            jz: [0.5, 0.0, 0.0, 0.0],
            jj: [0.0; 10],
        }];
        for mode in [BoxMode::Clip, BoxMode::Exact] {
            // Finite and singular: the documented u = 0 (SPEC section 4).
            assert_eq!(
                servo_action(&terms, &[1.0], &[0.0; 4], mode).unwrap(),
                [0.0; 4]
            );
            // NaN / inf anywhere in the weighted system: an error, never a silent u = 0.
            for bad in [f64::NAN, f64::INFINITY] {
                let nan = vec![ChannelTerms {
                    zz: 1.0,
                    jz: [bad; 4],
                    jj: [1.0; 10],
                }];
                let e = servo_action(&nan, &[1.0], &[1.0; 4], mode).unwrap_err();
                assert!(matches!(e, ServoError::NonFinite { what: "g", .. }), "{e}");
                let mut jj = [0.0; 10];
                jj[sym4_index(1, 1)] = bad;
                let t = vec![ChannelTerms {
                    zz: 1.0,
                    jz: [0.1; 4],
                    jj,
                }];
                assert!(matches!(
                    servo_action(&t, &[1.0], &[1.0; 4], mode),
                    Err(ServoError::NonFinite { .. })
                ));
                // A bad lambda is as bad as a bad term.
                let mut lam = [1.0; 4];
                lam[2] = bad;
                assert!(servo_action(&terms, &[1.0], &lam, mode).is_err());
            }
            // A NaN term with weight 0 does not enter the system.
            let mixed = vec![
                terms[0],
                ChannelTerms {
                    zz: f64::NAN,
                    jz: [f64::NAN; 4],
                    jj: [f64::NAN; 10],
                },
            ];
            assert_eq!(
                servo_action(&mixed, &[1.0, 0.0], &[0.0; 4], mode).unwrap(),
                [0.0; 4]
            );
        }
    }

    #[test]
    fn mismatched_lengths_are_errors_not_panics() {
        let terms = [ChannelTerms::default(); 2];
        for w in [&[1.0][..], &[1.0; 3][..], &[][..]] {
            let e = NormalEquations::accumulate(&terms, w, &[1.0; 4]).unwrap_err();
            assert_eq!(
                e,
                ServoError::Length {
                    what: "servo weights w (one per (channel, level) term)",
                    expected: 2,
                    found: w.len()
                }
            );
            assert!(servo_action(&terms, w, &[1.0; 4], BoxMode::Exact).is_err());
        }
    }

    #[test]
    fn theta_json_loader_checks_values_and_save_is_atomic() {
        let t = Theta {
            w: vec![0.5, 0.0, 2.25],
            lambda: [0.1, 1.0, 0.0, 3.0],
        };
        let json = serde_json::to_string(&t).unwrap();
        assert_eq!(Theta::from_json_str(&json).unwrap(), t);
        for (bad, why) in [
            (
                r#"{"w": [1.0, -0.5], "lambda": [1, 1, 1, 1]}"#,
                "negative w",
            ),
            (
                r#"{"w": [1.0], "lambda": [1, 1, -1e-9, 1]}"#,
                "negative lambda",
            ),
            (r#"{"w": [], "lambda": [1, 1, 1, 1]}"#, "no weights"),
            (r#"{"w": [1e999], "lambda": [1, 1, 1, 1]}"#, "infinite"),
            (
                r#"{"w": [null], "lambda": [1, 1, 1, 1]}"#,
                "NaN written by serde",
            ),
            (r#"{"w": [1.0], "lambda": [1, 1, 1]}"#, "three lambdas"),
            (r#"{"w": [1.0]}"#, "no lambda"),
            (r#"{"w": [1.0], "lambda": [1, 1, 1, 1]"#, "truncated"),
            ("", "empty"),
        ] {
            assert!(Theta::from_json_str(bad).is_err(), "{why}: {bad}");
        }
        let dir = std::env::temp_dir().join(format!("vs-dynamics-theta-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("theta.json");
        t.save(&p).unwrap();
        assert_eq!(Theta::load(&p).unwrap(), t);
        // Bitwise round trip, also for values whose shortest decimal form is hard to parse back
        // (found by the loader fuzzer: serde_json needs its float_roundtrip feature).
        let awkward = Theta {
            w: vec![
                7.059439365640958e-69,
                0.1 + 0.2,
                f64::MIN_POSITIVE,
                5e-324,
                1e300,
            ],
            lambda: [2.0f64.sqrt(), 1.0 / 3.0, 0.0, 123456.789e-10],
        };
        awkward.save(&p).unwrap();
        let back = Theta::load(&p).unwrap();
        let bits = |t: &Theta| t.to_vec().iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back), bits(&awkward));
        t.save(&p).unwrap();
        // A theta that cannot be saved leaves the previous file as it was.
        let mut neg = t.clone();
        neg.w[1] = -1.0;
        let e = neg.save(&p).unwrap_err();
        assert!(e.to_string().contains("theta.json"), "{e}");
        assert_eq!(Theta::load(&p).unwrap(), t);
        std::fs::write(&p, r#"{"w": [1.0, -2.0], "lambda": [1, 1, 1, 1]}"#).unwrap();
        let e = Theta::load(&p).unwrap_err();
        assert!(
            matches!(
                &e,
                crate::DynamicsError::ThetaFile {
                    source: ThetaError::Value { index: 1, .. },
                    ..
                }
            ),
            "{e}"
        );
        // Saving into a missing directory fails and creates nothing.
        assert!(t.save(dir.join("missing").join("theta.json")).is_err());
        assert!(!dir.join("missing").exists());
        let leftovers: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .filter(|n| n.to_string_lossy().contains(".tmp"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn theta_validation() {
        let t = Theta::ones(9);
        assert_eq!(t.len(), 13);
        t.validate(9).unwrap();
        assert!(t.validate(8).is_err());
        assert_eq!(Theta::from_slice(&t.to_vec()).unwrap(), t);
        assert!(Theta::from_slice(&[1.0; 4]).is_err());
        let mut bad = t.clone();
        bad.w[3] = -0.1;
        assert!(matches!(
            bad.validate(9),
            Err(ThetaError::Value { index: 3, .. })
        ));
        bad.w[3] = f64::INFINITY;
        assert!(bad.validate(9).is_err());
        let mut bad = t;
        bad.lambda[2] = f64::NAN;
        assert!(matches!(
            bad.validate(9),
            Err(ThetaError::Value { index: 11, .. })
        ));
    }
}
