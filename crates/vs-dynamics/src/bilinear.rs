//! Bilinear feature dynamics (SPEC section 3), one model per pyramid level, no channel mixing:
//!
//! ```text
//! yhat'_c = y_c + sum_{j=1..4} (W_cj * y_c + B_cj) u_j + (W_c0 * y_c + B_c0)
//! ```
//!
//! In code the five "terms" are indexed `t = 0` (the drift W_c0, B_c0) and `t = j + 1` for
//! action component `j = 0..4`; `a_t = W_ct * y_c + B_ct` is a term map, so
//! `yhat' = y + a_0 + sum_j u_j a_{j+1}` and the Jacobian column of `u_j` is `a_{j+1}`.
//!
//! # Weight layout (the order the hot loop reads them)
//!
//! * Locally connected (`n_f` x `n_f` untied neighbourhood, zero padding): per level,
//!   `w` is `[c][row][t][dy][dx][x]` (C, H, 5, n_f, n_f, W) and `b` is `[c][row][t][x]`
//!   (C, H, 5, W). The logical W_ct of SPEC shape (H, W, n_f, n_f) is
//!   `w[c][row][t][dy][dx][x]` = weight of input `(row + dy - r, x + dx - r)`, `r = n_f / 2`, for
//!   output `(row, x)`. Keeping `x` innermost lets one row of outputs be computed with
//!   contiguous, vectorisable multiply-adds while every weight is read exactly once, in order.
//! * Fully connected (dense HW x HW per channel and term; each channel has its own matrices,
//!   as SPEC section 3 says, unlike the authors' code which shared one matrix across the three
//!   colour channels): `w` is `[c][p][t][q]` (C, HW, 5, HW) and `b` is `[c][p][t]` (C, HW, 5),
//!   output position `p`, input position `q`.

/// The SIMD kernels of the locally connected model (forward, Jacobian terms, training).
pub(crate) mod kernels;

// Glorot initialisation (training; the unit tests draw models with it in every build).
#[cfg(any(feature = "train", test))]
use rand::{
    distr::{Distribution, Uniform},
    Rng,
};
#[cfg(feature = "parallel")]
use rayon::prelude::*;

use crate::error::{invalid, shape_err, Result};
use crate::features::{cl_index, FeaturePyramid};
use crate::servo::{sym4_index, ChannelTerms, WindowWeights, ACTION_DIM};

/// Number of term maps per channel: the drift plus one per action component.
pub const N_TERMS: usize = ACTION_DIM + 1;
/// The authors' neighbourhood size for the locally connected model.
pub const DEFAULT_NF: usize = 5;
/// Columns processed together by the locally connected kernel (stack accumulator width).
const CHUNK: usize = 32;
/// Below this many weights per call, `servo_terms` stays on the calling thread.
const PAR_MIN_WEIGHTS: usize = 1 << 21;

/// Which linear map `W_ct *` is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// Untied `n_f` x `n_f` neighbourhood per output position (the paper's default).
    LocallyConnected,
    /// Dense HW x HW matrix per channel (pixels only in the paper).
    FullyConnected,
}

impl Variant {
    /// Name used in model files and CLIs.
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::LocallyConnected => "locally_connected",
            Variant::FullyConnected => "fully_connected",
        }
    }

    /// Inverse of [`Variant::as_str`].
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "locally_connected" => Ok(Variant::LocallyConnected),
            "fully_connected" => Ok(Variant::FullyConnected),
            _ => Err(invalid(
                "model variant",
                format!("`{s}` (expected locally_connected or fully_connected)"),
            )),
        }
    }
}

/// Where [`BilinearDynamics::servo_terms_with`] runs the (channel, level) pairs.
///
/// The thread pool needs the crate's `parallel` feature (on by default). Without it there is
/// no pool: `Auto` and `Parallel` run on the calling thread exactly as `Sequential` does, with
/// the same results.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Parallelism {
    /// Rayon's pool for large models, the calling thread for small ones.
    #[default]
    Auto,
    /// Always the calling thread (strictly allocation-free).
    Sequential,
    /// Always rayon's pool (its scheduler may allocate internally now and then).
    Parallel,
}

/// The most weights a model may hold (2^34 f32 values, 64 GiB): a bound that keeps every size
/// computation in range and a corrupt header from asking for absurd allocations.
pub const MAX_WEIGHTS: usize = 1 << 34;

/// (weights, biases) of one level of `channels` channels, or None on overflow.
fn level_counts(
    channels: usize,
    h: usize,
    w: usize,
    nf: usize,
    variant: Variant,
) -> Option<(usize, usize)> {
    let hw = h.checked_mul(w)?;
    let per_channel = match variant {
        Variant::LocallyConnected => hw.checked_mul(N_TERMS)?.checked_mul(nf)?.checked_mul(nf)?,
        Variant::FullyConnected => hw.checked_mul(N_TERMS)?.checked_mul(hw)?,
    };
    Some((
        per_channel.checked_mul(channels)?,
        hw.checked_mul(N_TERMS)?.checked_mul(channels)?,
    ))
}

/// Geometry of one level: everything the kernels need besides the numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct LevelGeom {
    pub h: usize,
    pub w: usize,
    pub nf: usize,
    pub variant: Variant,
}

impl LevelGeom {
    /// Weights per channel.
    pub fn w_len(&self) -> usize {
        match self.variant {
            Variant::LocallyConnected => self.h * N_TERMS * self.nf * self.nf * self.w,
            Variant::FullyConnected => self.h * self.w * N_TERMS * self.h * self.w,
        }
    }

    /// Biases per channel (= term-map values per channel).
    pub fn b_len(&self) -> usize {
        self.h * self.w * N_TERMS
    }

    /// Index of term `t` at position `p` in a bias-layout buffer of one channel.
    #[inline]
    pub fn b_index(&self, t: usize, p: usize) -> usize {
        match self.variant {
            Variant::LocallyConnected => {
                let (row, x) = (p / self.w, p % self.w);
                (row * N_TERMS + t) * self.w + x
            }
            Variant::FullyConnected => p * N_TERMS + t,
        }
    }
}

/// The parameters of one pyramid level, all channels.
#[derive(Clone, Debug, PartialEq)]
pub struct LevelModel {
    /// Rows H of this level.
    pub height: usize,
    /// Columns W of this level.
    pub width: usize,
    /// Weights, layout in the module docs.
    pub w: Vec<f32>,
    /// Biases, layout in the module docs.
    pub b: Vec<f32>,
}

/// The bilinear model of every level.
#[derive(Clone, Debug, PartialEq)]
pub struct BilinearDynamics {
    /// Locally or fully connected.
    pub variant: Variant,
    /// Neighbourhood size (odd) of the locally connected variant; 0 for fully connected.
    pub n_f: usize,
    /// Channels C (every level has the same).
    pub channels: usize,
    /// One model per pyramid level, finest first.
    pub levels: Vec<LevelModel>,
}

/// The exact Jacobian of a prediction: per level, `(C, H*W, 4)` row-major, entry
/// `[(c * HW + p) * 4 + j]` = d yhat'_c(p) / d u_j.
#[derive(Clone, Debug, PartialEq)]
pub struct Jacobian {
    /// One array per level.
    pub levels: Vec<Vec<f32>>,
}

impl BilinearDynamics {
    /// A model with all weights and biases zero (it predicts y' = y).
    /// `sizes` are (H, W) per level, finest first, and must form a pyramid (each level exactly
    /// half the one before, see [`crate::features::check_pyramid_sizes`]); `n_f` is ignored
    /// (stored as 0) for fully connected models and must be odd for locally connected ones.
    pub fn zeros(
        channels: usize,
        sizes: &[(usize, usize)],
        variant: Variant,
        n_f: usize,
    ) -> Result<Self> {
        let (n_f, counts) = Self::check_layout(channels, sizes, variant, n_f)?;
        let levels = sizes
            .iter()
            .zip(counts)
            .map(|(&(h, w), (nw, nb))| LevelModel {
                height: h,
                width: w,
                w: vec![0.0; nw],
                b: vec![0.0; nb],
            })
            .collect();
        Ok(Self {
            variant,
            n_f,
            channels,
            levels,
        })
    }

    /// Check a layout before anything is allocated for it (what [`BilinearDynamics::zeros`]
    /// and model files rely on): channels > 0, `n_f` odd and positive for the locally
    /// connected variant, `sizes` a pyramid, and at most [`MAX_WEIGHTS`] weights, all sizes
    /// computed without overflow. Returns the stored `n_f` (0 for fully connected) and the
    /// (weight, bias) counts of every level.
    pub fn check_layout(
        channels: usize,
        sizes: &[(usize, usize)],
        variant: Variant,
        n_f: usize,
    ) -> Result<(usize, Vec<(usize, usize)>)> {
        let n_f = match variant {
            Variant::LocallyConnected => {
                if n_f == 0 || n_f % 2 == 0 {
                    return Err(invalid("n_f", format!("{n_f} (must be odd and positive)")));
                }
                n_f
            }
            Variant::FullyConnected => 0,
        };
        if channels == 0 {
            return Err(invalid(
                "model layout",
                format!("{channels} channels, levels {sizes:?} (need channels > 0)"),
            ));
        }
        crate::features::check_pyramid_sizes("model levels", sizes)?;
        let mut total = 0usize;
        let mut counts = Vec::with_capacity(sizes.len());
        for &(h, w) in sizes {
            let c = level_counts(channels, h, w, n_f, variant)
                .filter(|&(nw, _)| total.checked_add(nw).is_some_and(|t| t <= MAX_WEIGHTS));
            let Some((nw, nb)) = c else {
                return Err(invalid(
                    "model layout",
                    format!(
                        "{channels} channels, levels {sizes:?}, n_f {n_f}: more than {MAX_WEIGHTS} weights"
                    ),
                ));
            };
            total += nw;
            counts.push((nw, nb));
        }
        Ok((n_f, counts))
    }

    /// Glorot-uniform weights, zero biases (SPEC section 3). The fan of every output is its
    /// receptive field: fan_in = fan_out = n_f^2 (locally connected) or HW (fully connected),
    /// so the bound is sqrt(6 / (2 fan)). Needs the `train` feature.
    #[cfg(any(feature = "train", test))]
    pub fn glorot<R: Rng + ?Sized>(
        channels: usize,
        sizes: &[(usize, usize)],
        variant: Variant,
        n_f: usize,
        rng: &mut R,
    ) -> Result<Self> {
        let mut m = Self::zeros(channels, sizes, variant, n_f)?;
        for lvl in &mut m.levels {
            let fan = match variant {
                Variant::LocallyConnected => (n_f * n_f) as f64,
                Variant::FullyConnected => (lvl.height * lvl.width) as f64,
            };
            let a = (6.0 / (2.0 * fan)).sqrt() as f32;
            let dist = Uniform::new_inclusive(-a, a)
                .map_err(|e| invalid("glorot bound", e.to_string()))?;
            for v in &mut lvl.w {
                *v = dist.sample(rng);
            }
        }
        Ok(m)
    }

    /// Check the model: the layout (as [`BilinearDynamics::check_layout`]), buffer lengths
    /// that match it, and finite weights and biases. The finiteness scan reads every
    /// parameter once; the per-step methods run only the cheap structural part.
    pub fn check(&self) -> Result<()> {
        self.check_structure()?;
        for (l, lvl) in self.levels.iter().enumerate() {
            for (what, v) in [("weight", &lvl.w), ("bias", &lvl.b)] {
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(invalid(
                        format!("model level {l} {what}s"),
                        format!("{what} #{i} is {} (must be finite)", v[i]),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The structural part of [`BilinearDynamics::check`]; allocation-free when it holds.
    pub(crate) fn check_structure(&self) -> Result<()> {
        if self.variant == Variant::LocallyConnected && (self.n_f == 0 || self.n_f % 2 == 0) {
            return Err(invalid(
                "n_f",
                format!("{} (must be odd and positive)", self.n_f),
            ));
        }
        if self.channels == 0 || self.levels.is_empty() {
            return Err(invalid("model layout", "no channels or no levels"));
        }
        crate::features::check_halving(
            "model levels",
            self.levels.iter().map(|l| (l.height, l.width)),
        )?;
        let mut total = 0usize;
        for (l, lvl) in self.levels.iter().enumerate() {
            let counts = level_counts(self.channels, lvl.height, lvl.width, self.n_f, self.variant)
                .filter(|&(nw, _)| total.checked_add(nw).is_some_and(|t| t <= MAX_WEIGHTS));
            let Some((nw, nb)) = counts else {
                return Err(invalid(
                    "model layout",
                    format!("level {l} has more than {MAX_WEIGHTS} weights in total"),
                ));
            };
            total += nw;
            if lvl.w.len() != nw {
                return Err(shape_err(
                    format!("level {l} weight count"),
                    nw,
                    lvl.w.len(),
                ));
            }
            if lvl.b.len() != nb {
                return Err(shape_err(format!("level {l} bias count"), nb, lvl.b.len()));
            }
        }
        Ok(())
    }

    pub(crate) fn geom(&self, l: usize) -> LevelGeom {
        let lvl = &self.levels[l];
        LevelGeom {
            h: lvl.height,
            w: lvl.width,
            nf: self.n_f,
            variant: self.variant,
        }
    }

    /// Number of levels L.
    pub fn n_levels(&self) -> usize {
        self.levels.len()
    }

    /// (H, W) of every level.
    pub fn level_sizes(&self) -> Vec<(usize, usize)> {
        self.levels.iter().map(|l| (l.height, l.width)).collect()
    }

    /// L * C, the number of (channel, level) pairs and of servo weights w.
    pub fn n_cl(&self) -> usize {
        self.channels * self.levels.len()
    }

    /// Bytes of all weights and biases (what one servo step must read).
    pub fn param_bytes(&self) -> usize {
        self.levels
            .iter()
            .map(|l| (l.w.len() + l.b.len()) * 4)
            .sum()
    }

    /// Index into `levels[l].w` of the locally connected weight of term `t`, output (row, x),
    /// neighbour offset (dy, dx) in 0..n_f (input `(row + dy - r, x + dx - r)`).
    #[allow(clippy::too_many_arguments)]
    pub fn lc_w_index(
        &self,
        l: usize,
        c: usize,
        t: usize,
        row: usize,
        x: usize,
        dy: usize,
        dx: usize,
    ) -> usize {
        let g = self.geom(l);
        c * g.w_len() + (((row * N_TERMS + t) * g.nf + dy) * g.nf + dx) * g.w + x
    }

    /// Index into `levels[l].w` of the fully connected weight of term `t`, output p, input q.
    pub fn fc_w_index(&self, l: usize, c: usize, t: usize, p: usize, q: usize) -> usize {
        let g = self.geom(l);
        let hw = g.h * g.w;
        c * g.w_len() + (p * N_TERMS + t) * hw + q
    }

    /// Index into `levels[l].b` of the bias of term `t` at position p = row * W + x.
    pub fn b_index(&self, l: usize, c: usize, t: usize, p: usize) -> usize {
        let g = self.geom(l);
        c * g.b_len() + g.b_index(t, p)
    }

    /// Error unless `y` has this model's channels and level sizes (allocation-free when it does).
    pub fn expect_input(&self, what: &str, y: &FeaturePyramid) -> Result<()> {
        let ok = y.levels.len() == self.levels.len()
            && y.levels.iter().zip(&self.levels).all(|(m, l)| {
                m.channels == self.channels
                    && m.height == l.height
                    && m.width == l.width
                    && m.data.len() == self.channels * l.height * l.width
            });
        if ok {
            Ok(())
        } else {
            y.expect_layout(what, self.channels, &self.level_sizes())
        }
    }

    /// Term maps `a_t = W_ct * y_c + B_ct` of every channel and level, in bias layout.
    fn term_maps(&self, y: &FeaturePyramid) -> Vec<Vec<f32>> {
        self.levels
            .iter()
            .enumerate()
            .map(|(l, lvl)| {
                let g = self.geom(l);
                let mut out = vec![0.0f32; lvl.b.len()];
                for c in 0..self.channels {
                    let (w, b) = channel_params(&g, lvl, c);
                    let o = &mut out[c * g.b_len()..(c + 1) * g.b_len()];
                    forward(&g, w, b, y.map(c, l), |p, a| {
                        for t in 0..N_TERMS {
                            o[g.b_index(t, p)] = a[t];
                        }
                    });
                }
                out
            })
            .collect()
    }

    /// Predicted next features yhat' for action `u` (normalized, any real values).
    pub fn predict(&self, y: &FeaturePyramid, u: &[f32; 4]) -> Result<FeaturePyramid> {
        self.check_structure()?;
        self.expect_input("predict input", y)?;
        if !u.iter().all(|v| v.is_finite()) {
            return Err(invalid("predict action", format!("{u:?} is not finite")));
        }
        let maps = self.term_maps(y);
        let mut out = y.clone();
        for (l, m) in maps.iter().enumerate() {
            let g = self.geom(l);
            let lvl = &mut out.levels[l];
            for c in 0..self.channels {
                let a = &m[c * g.b_len()..(c + 1) * g.b_len()];
                for (p, v) in lvl.channel_mut(c).iter_mut().enumerate() {
                    let mut s = a[g.b_index(0, p)];
                    for j in 0..ACTION_DIM {
                        s += u[j] * a[g.b_index(j + 1, p)];
                    }
                    *v += s;
                }
            }
        }
        Ok(out)
    }

    /// [`BilinearDynamics::predict`] into `out` (a pyramid of this model's layout), allocating
    /// nothing: the servo's feedforward predicts every step with it.
    pub fn predict_into(
        &self,
        y: &FeaturePyramid,
        u: &[f64; 4],
        out: &mut FeaturePyramid,
    ) -> Result<()> {
        self.check_structure()?;
        self.expect_input("predict input", y)?;
        self.expect_input("predict output", out)?;
        if !u.iter().all(|v| v.is_finite()) {
            return Err(invalid("predict action", format!("{u:?} is not finite")));
        }
        let uf = u.map(|v| v as f32);
        for (l, lvl) in self.levels.iter().enumerate() {
            let g = self.geom(l);
            for c in 0..self.channels {
                let (w, b) = channel_params(&g, lvl, c);
                let yc = y.map(c, l);
                let o = out.levels[l].channel_mut(c);
                forward(&g, w, b, yc, |p, a| {
                    let mut s = a[0];
                    for j in 0..ACTION_DIM {
                        s += uf[j] * a[j + 1];
                    }
                    o[p] = yc[p] + s;
                });
            }
        }
        Ok(())
    }

    /// `(f(y, 0), J)`: the prediction at u = 0 and the exact Jacobian d yhat' / d u
    /// (J_cj = W_cj * y_c + B_cj: the model is linear in u).
    pub fn jacobian(&self, y: &FeaturePyramid) -> Result<(FeaturePyramid, Jacobian)> {
        self.check_structure()?;
        self.expect_input("jacobian input", y)?;
        let maps = self.term_maps(y);
        let mut f0 = y.clone();
        let mut jac = Vec::with_capacity(self.levels.len());
        for (l, m) in maps.iter().enumerate() {
            let g = self.geom(l);
            let hw = g.h * g.w;
            let mut jl = vec![0.0f32; self.channels * hw * ACTION_DIM];
            for c in 0..self.channels {
                let a = &m[c * g.b_len()..(c + 1) * g.b_len()];
                for (p, v) in f0.levels[l].channel_mut(c).iter_mut().enumerate() {
                    *v += a[g.b_index(0, p)];
                    for j in 0..ACTION_DIM {
                        jl[(c * hw + p) * ACTION_DIM + j] = a[g.b_index(j + 1, p)];
                    }
                }
            }
            jac.push(jl);
        }
        Ok((f0, Jacobian { levels: jac }))
    }

    /// The servo's per-(channel, level) terms (SPEC section 4) for current features `y` and
    /// goal `y_star`: with z = y* - f(y, 0) and J the Jacobian, `out[l * C + c]` gets
    /// zz = z^T z / |y|, jz = J^T z / |y|, jj = J^T J / |y| (|y| = H_l W_l).
    ///
    /// This is the servo's hot path: it never materialises J, reads every weight once in
    /// storage order, allocates nothing, and runs the (channel, level) pairs on rayon's pool
    /// when the model is large (with the `parallel` feature; see [`Parallelism`]).
    pub fn servo_terms(
        &self,
        y: &FeaturePyramid,
        y_star: &FeaturePyramid,
        out: &mut [ChannelTerms],
    ) -> Result<()> {
        self.servo_terms_with(y, y_star, out, Parallelism::Auto)
    }

    /// [`BilinearDynamics::servo_terms`] with an explicit threading choice.
    pub fn servo_terms_with(
        &self,
        y: &FeaturePyramid,
        y_star: &FeaturePyramid,
        out: &mut [ChannelTerms],
        parallelism: Parallelism,
    ) -> Result<()> {
        self.servo_terms_windowed(y, y_star, None, out, parallelism)
    }

    /// [`BilinearDynamics::servo_terms_with`] under a spatial window
    /// ([`crate::servo::Window`]): position p of level l contributes with weight
    /// `window.levels[l][p]^2` (None: every position 1, the paper's servo).
    pub fn servo_terms_windowed(
        &self,
        y: &FeaturePyramid,
        y_star: &FeaturePyramid,
        window: Option<&WindowWeights>,
        out: &mut [ChannelTerms],
        parallelism: Parallelism,
    ) -> Result<()> {
        self.servo_terms_impl(y, y_star, window, out, None, parallelism)
    }

    /// [`BilinearDynamics::servo_terms_windowed`] that also keeps the term maps it computed
    /// in `maps` (made by [`BilinearDynamics::term_maps_buffer`]), so that
    /// [`BilinearDynamics::predict_from_maps`] gives f(y, u) for the action solved from these
    /// terms without a second pass over the weights (the servo's feedforward).
    pub fn servo_terms_keeping_maps(
        &self,
        y: &FeaturePyramid,
        y_star: &FeaturePyramid,
        window: Option<&WindowWeights>,
        out: &mut [ChannelTerms],
        maps: &mut TermMaps,
        parallelism: Parallelism,
    ) -> Result<()> {
        self.check_term_maps(maps)?;
        self.servo_terms_impl(y, y_star, window, out, Some(maps), parallelism)
    }

    /// A buffer for the term maps of every (channel, level) of this model.
    pub fn term_maps_buffer(&self) -> TermMaps {
        let maps = (0..self.n_cl())
            .map(|k| {
                let l = &self.levels[k / self.channels];
                vec![0.0; N_TERMS * l.height * l.width]
            })
            .collect();
        TermMaps { maps }
    }

    fn check_term_maps(&self, maps: &TermMaps) -> Result<()> {
        let fits = maps.maps.len() == self.n_cl()
            && maps.maps.iter().enumerate().all(|(k, m)| {
                let l = &self.levels[k / self.channels];
                m.len() == N_TERMS * l.height * l.width
            });
        if fits {
            Ok(())
        } else {
            Err(invalid(
                "servo term maps",
                "not this model's layout: make them with term_maps_buffer",
            ))
        }
    }

    /// f(y, u) = y + a_0 + sum_j u_j a_(j+1) into `out` from the term maps `maps` that
    /// [`BilinearDynamics::servo_terms_keeping_maps`] kept for `y`: what
    /// [`BilinearDynamics::predict_into`] computes (up to float rounding: the servo's kernel
    /// may accumulate with FMA), with no pass over the weights. Allocates nothing.
    pub fn predict_from_maps(
        &self,
        y: &FeaturePyramid,
        maps: &TermMaps,
        u: &[f64; 4],
        out: &mut FeaturePyramid,
    ) -> Result<()> {
        self.check_term_maps(maps)?;
        self.expect_input("predict input", y)?;
        self.expect_input("predict output", out)?;
        if !u.iter().all(|v| v.is_finite()) {
            return Err(invalid("predict action", format!("{u:?} is not finite")));
        }
        let uf = u.map(|v| v as f32);
        for (k, m) in maps.maps.iter().enumerate() {
            let (c, l) = (k % self.channels, k / self.channels);
            let yc = y.map(c, l);
            let hw = yc.len();
            let o = out.levels[l].channel_mut(c);
            for (p, (o, &yv)) in o.iter_mut().zip(yc).enumerate() {
                let mut s = m[p];
                for j in 0..ACTION_DIM {
                    s += uf[j] * m[(j + 1) * hw + p];
                }
                *o = yv + s;
            }
        }
        Ok(())
    }

    fn servo_terms_impl(
        &self,
        y: &FeaturePyramid,
        y_star: &FeaturePyramid,
        window: Option<&WindowWeights>,
        out: &mut [ChannelTerms],
        maps: Option<&mut TermMaps>,
        parallelism: Parallelism,
    ) -> Result<()> {
        // The fields are public: the buffers must match the layout before slicing them.
        self.check_structure()?;
        self.expect_input("servo features y", y)?;
        self.expect_input("servo goal y*", y_star)?;
        if out.len() != self.n_cl() {
            return Err(shape_err(
                "servo terms buffer (L * C)",
                self.n_cl(),
                out.len(),
            ));
        }
        if let Some(win) = window {
            // Checked on every call without allocating (the servo's hot path).
            let fits = win.levels.len() == self.levels.len()
                && win
                    .levels
                    .iter()
                    .zip(&self.levels)
                    .all(|(w, l)| w.len() == l.height * l.width);
            if !fits {
                let found: Vec<usize> = win.levels.iter().map(Vec::len).collect();
                return Err(invalid(
                    "servo window weights",
                    format!(
                        "level sizes {found:?}, the model's maps are {:?}",
                        self.level_sizes()
                    ),
                ));
            }
        }
        let c_n = self.channels;
        let one = |k: usize, t: &mut ChannelTerms, m: Option<&mut Vec<f32>>| {
            let (c, l) = (k % c_n, k / c_n);
            let g = self.geom(l);
            let (w, b) = channel_params(&g, &self.levels[l], c);
            let sw = window.map(|win| win.levels[l].as_slice());
            let m = m.map(|m| m.as_mut_slice());
            *t = channel_terms(&g, w, b, y.map(c, l), y_star.map(c, l), sw, m);
        };
        let total: usize = self.levels.iter().map(|l| l.w.len()).sum();
        // Without the `parallel` feature there is no pool: every choice runs on this thread.
        let parallel = cfg!(feature = "parallel")
            && match parallelism {
                Parallelism::Auto => total >= PAR_MIN_WEIGHTS,
                Parallelism::Sequential => false,
                Parallelism::Parallel => true,
            };
        match (parallel, maps) {
            #[cfg(feature = "parallel")]
            (true, Some(maps)) => out
                .par_iter_mut()
                .zip(maps.maps.par_iter_mut())
                .enumerate()
                .for_each(|(k, (t, m))| one(k, t, Some(m))),
            #[cfg(feature = "parallel")]
            (true, None) => out
                .par_iter_mut()
                .enumerate()
                .for_each(|(k, t)| one(k, t, None)),
            (_, Some(maps)) => out
                .iter_mut()
                .zip(maps.maps.iter_mut())
                .enumerate()
                .for_each(|(k, (t, m))| one(k, t, Some(m))),
            (_, None) => out
                .iter_mut()
                .enumerate()
                .for_each(|(k, t)| one(k, t, None)),
        }
        debug_assert_eq!(cl_index(c_n - 1, self.levels.len() - 1, c_n), out.len() - 1);
        Ok(())
    }
}

/// The term maps a_t(p) = (W_t * y + B_t)(p), t = 0..5, of every (channel, level) (k = l * C
/// + c, each `[t][p]`), as [`BilinearDynamics::servo_terms_keeping_maps`] keeps them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TermMaps {
    maps: Vec<Vec<f32>>,
}

/// Weights and biases of channel `c` of one level.
#[inline]
pub(crate) fn channel_params<'a>(
    g: &LevelGeom,
    lvl: &'a LevelModel,
    c: usize,
) -> (&'a [f32], &'a [f32]) {
    let (nw, nb) = (g.w_len(), g.b_len());
    (&lvl.w[c * nw..(c + 1) * nw], &lvl.b[c * nb..(c + 1) * nb])
}

/// One (channel, level) of [`BilinearDynamics::servo_terms`].
#[inline]
pub(crate) fn channel_terms(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    y_star: &[f32],
    sw: Option<&[f32]>,
    mut maps: Option<&mut [f32]>,
) -> ChannelTerms {
    if let Some(t) = crate::bilinear::kernels::lc_terms(g, w, b, y, y_star, sw, maps.as_deref_mut())
    {
        return t;
    }
    if let Some(m) = maps {
        let hw = g.h * g.w;
        forward(g, w, b, y, |p, a| {
            for (t, &v) in a.iter().enumerate() {
                m[t * hw + p] = v;
            }
        });
    }
    channel_terms_generic(g, w, b, y, y_star, sw)
}

/// The generic (any shape) version of [`channel_terms`], accumulating in f64.
pub(crate) fn channel_terms_generic(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    y_star: &[f32],
    sw: Option<&[f32]>,
) -> ChannelTerms {
    let mut zz = 0.0f64;
    let mut jz = [0.0f64; 4];
    let mut jj = [0.0f64; 10];
    forward(g, w, b, y, |p, a| {
        let s = sw.map_or(1.0, |s| s[p] as f64);
        let z = (y_star[p] - (y[p] + a[0])) as f64 * s;
        let j = [a[1] as f64, a[2] as f64, a[3] as f64, a[4] as f64].map(|v| v * s);
        zz += z * z;
        for i in 0..4 {
            jz[i] += j[i] * z;
        }
        jj[sym4_index(0, 0)] += j[0] * j[0];
        jj[sym4_index(0, 1)] += j[0] * j[1];
        jj[sym4_index(0, 2)] += j[0] * j[2];
        jj[sym4_index(0, 3)] += j[0] * j[3];
        jj[sym4_index(1, 1)] += j[1] * j[1];
        jj[sym4_index(1, 2)] += j[1] * j[2];
        jj[sym4_index(1, 3)] += j[1] * j[3];
        jj[sym4_index(2, 2)] += j[2] * j[2];
        jj[sym4_index(2, 3)] += j[2] * j[3];
        jj[sym4_index(3, 3)] += j[3] * j[3];
    });
    let inv = 1.0 / (g.h * g.w) as f64;
    ChannelTerms {
        zz: zz * inv,
        jz: jz.map(|v| v * inv),
        jj: jj.map(|v| v * inv),
    }
}

/// Compute the term maps a_t(p) = (W_t * y + B_t)(p) of one channel of one level and hand
/// them to `f(p, &a)`, positions in row-major order. Allocation-free.
#[inline]
pub(crate) fn forward<F: FnMut(usize, &[f32; N_TERMS])>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    f: F,
) {
    match g.variant {
        Variant::LocallyConnected => forward_lc(g, w, b, y, f),
        Variant::FullyConnected => forward_fc(g, w, b, y, f),
    }
}

#[inline]
fn forward_lc<F: FnMut(usize, &[f32; N_TERMS])>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    mut f: F,
) {
    let (h, wd, nf) = (g.h, g.w, g.nf);
    let r = (nf / 2) as isize;
    let row_w = N_TERMS * nf * nf * wd;
    debug_assert_eq!(w.len(), h * row_w);
    debug_assert_eq!(y.len(), h * wd);
    for row in 0..h {
        let wr = &w[row * row_w..(row + 1) * row_w];
        let br = &b[row * N_TERMS * wd..(row + 1) * N_TERMS * wd];
        let mut x0 = 0;
        while x0 < wd {
            let x1 = (x0 + CHUNK).min(wd);
            let n = x1 - x0;
            let mut acc = [[0.0f32; CHUNK]; N_TERMS];
            for (t, a) in acc.iter_mut().enumerate() {
                a[..n].copy_from_slice(&br[t * wd + x0..t * wd + x1]);
                for dy in 0..nf {
                    let yy = row as isize + dy as isize - r;
                    if yy < 0 || yy >= h as isize {
                        continue;
                    }
                    let yrow = &y[yy as usize * wd..(yy as usize + 1) * wd];
                    for dx in 0..nf {
                        let ox = dx as isize - r;
                        // Compared as signed numbers: for a map narrower than the
                        // neighbourhood radius, `wd - ox` is negative.
                        let lo = (x0 as isize).max(-ox);
                        let hi = (x1 as isize).min(wd as isize - ox);
                        if lo >= hi {
                            continue;
                        }
                        let (lo, hi) = (lo as usize, hi as usize);
                        let wo = ((t * nf + dy) * nf + dx) * wd;
                        let ws = &wr[wo + lo..wo + hi];
                        let ys = &yrow[(lo as isize + ox) as usize..(hi as isize + ox) as usize];
                        for ((av, &wv), &yv) in a[lo - x0..hi - x0].iter_mut().zip(ws).zip(ys) {
                            *av += wv * yv;
                        }
                    }
                }
            }
            for i in 0..n {
                let a = [acc[0][i], acc[1][i], acc[2][i], acc[3][i], acc[4][i]];
                f(row * wd + x0 + i, &a);
            }
            x0 = x1;
        }
    }
}

#[inline]
fn forward_fc<F: FnMut(usize, &[f32; N_TERMS])>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    mut f: F,
) {
    let hw = g.h * g.w;
    for p in 0..hw {
        let wp = &w[p * N_TERMS * hw..(p + 1) * N_TERMS * hw];
        let mut a = [0.0f32; N_TERMS];
        for (t, av) in a.iter_mut().enumerate() {
            *av = b[p * N_TERMS + t] + dot(&wp[t * hw..(t + 1) * hw], y);
        }
        f(p, &a);
    }
}

/// Dot product with 8 independent accumulators (vectorisable).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// Backward pass of one channel of one level for one sample: with `gt` the loss gradient with
/// respect to the term maps (bias layout), add d/dW to `gw` and d/dB to `gb`. The reference
/// of the kernels' tests.
#[cfg(test)]
pub(crate) fn backward(g: &LevelGeom, gt: &[f32], y: &[f32], gw: &mut [f32], gb: &mut [f32]) {
    for (d, &s) in gb.iter_mut().zip(gt) {
        *d += s;
    }
    match g.variant {
        Variant::LocallyConnected => {
            let (h, wd, nf) = (g.h, g.w, g.nf);
            let r = (nf / 2) as isize;
            let row_w = N_TERMS * nf * nf * wd;
            for row in 0..h {
                let gwr = &mut gw[row * row_w..(row + 1) * row_w];
                for t in 0..N_TERMS {
                    let gr = &gt[(row * N_TERMS + t) * wd..(row * N_TERMS + t + 1) * wd];
                    for dy in 0..nf {
                        let yy = row as isize + dy as isize - r;
                        if yy < 0 || yy >= h as isize {
                            continue;
                        }
                        let yrow = &y[yy as usize * wd..(yy as usize + 1) * wd];
                        for dx in 0..nf {
                            let ox = dx as isize - r;
                            let lo = (-ox).max(0);
                            let hi = (wd as isize - ox).min(wd as isize);
                            if lo >= hi {
                                continue;
                            }
                            let (lo, hi) = (lo as usize, hi as usize);
                            let wo = ((t * nf + dy) * nf + dx) * wd;
                            let ys =
                                &yrow[(lo as isize + ox) as usize..(hi as isize + ox) as usize];
                            for ((d, &gv), &yv) in
                                gwr[wo + lo..wo + hi].iter_mut().zip(&gr[lo..hi]).zip(ys)
                            {
                                *d += gv * yv;
                            }
                        }
                    }
                }
            }
        }
        Variant::FullyConnected => {
            let hw = g.h * g.w;
            for (pt, row) in gw.chunks_exact_mut(hw).enumerate() {
                let s = gt[pt];
                if s == 0.0 {
                    continue;
                }
                for (d, &yv) in row.iter_mut().zip(y) {
                    *d += s * yv;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{random_model, random_pyramid};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Independent, naive evaluation of a_t(p) straight from the SPEC formula.
    fn naive_term(
        m: &BilinearDynamics,
        y: &FeaturePyramid,
        l: usize,
        c: usize,
        t: usize,
        p: usize,
    ) -> f64 {
        let (h, w) = m.level_sizes()[l];
        let lvl = &m.levels[l];
        let mut s = lvl.b[m.b_index(l, c, t, p)] as f64;
        let (row, x) = (p / w, p % w);
        match m.variant {
            Variant::LocallyConnected => {
                let r = (m.n_f / 2) as isize;
                for dy in 0..m.n_f {
                    for dx in 0..m.n_f {
                        let (yy, xx) =
                            (row as isize + dy as isize - r, x as isize + dx as isize - r);
                        if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                            continue;
                        }
                        let v = y.levels[l].get(c, yy as usize, xx as usize) as f64;
                        s += lvl.w[m.lc_w_index(l, c, t, row, x, dy, dx)] as f64 * v;
                    }
                }
            }
            Variant::FullyConnected => {
                for q in 0..h * w {
                    s += lvl.w[m.fc_w_index(l, c, t, p, q)] as f64 * y.map(c, l)[q] as f64;
                }
            }
        }
        s
    }

    #[test]
    fn jacobian_matches_naive_formula_and_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let sizes = [(8, 8), (4, 4), (2, 2)];
        for (v, nf) in [
            (Variant::LocallyConnected, 5),
            (Variant::LocallyConnected, 3),
            (Variant::FullyConnected, 0),
        ] {
            let m = random_model(&mut rng, 2, &sizes, v, nf, 0.5);
            let y = random_pyramid(&mut rng, 2, &sizes, 1.5);
            let (f0, jac) = m.jacobian(&y).unwrap();
            let u: [f32; 4] = [0.3, -0.7, 0.9, -0.2];
            let yu = m.predict(&y, &u).unwrap();
            for (l, &(h, w)) in sizes.iter().enumerate() {
                let hw = h * w;
                for c in 0..2 {
                    for p in 0..hw {
                        let want0 = y.map(c, l)[p] as f64 + naive_term(&m, &y, l, c, 0, p);
                        assert!(
                            (f0.map(c, l)[p] as f64 - want0).abs() < 1e-4,
                            "{v:?} f0 l{l} c{c} p{p}"
                        );
                        let mut lin = want0;
                        for j in 0..4 {
                            let want = naive_term(&m, &y, l, c, j + 1, p);
                            let got = jac.levels[l][(c * hw + p) * 4 + j] as f64;
                            assert!(
                                (got - want).abs() < 1e-4,
                                "{v:?} J l{l} c{c} p{p} j{j}: {got} vs {want}"
                            );
                            lin += u[j] as f64 * want;
                        }
                        assert!((yu.map(c, l)[p] as f64 - lin).abs() < 1e-4);
                    }
                }
            }
            // Finite differences of predict in u recover J (the model is linear in u).
            for j in 0..4 {
                let mut up = u;
                let mut um = u;
                up[j] += 0.5;
                um[j] -= 0.5;
                let (pp, pm) = (m.predict(&y, &up).unwrap(), m.predict(&y, &um).unwrap());
                for l in 0..sizes.len() {
                    let hw = sizes[l].0 * sizes[l].1;
                    for c in 0..2 {
                        for p in 0..hw {
                            let fd = (pp.map(c, l)[p] - pm.map(c, l)[p]) as f64;
                            let jv = jac.levels[l][(c * hw + p) * 4 + j] as f64;
                            assert!(
                                (fd - jv).abs() < 1e-4 * (1.0 + jv.abs()),
                                "fd {fd} vs J {jv}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn wide_levels_use_several_column_chunks() {
        // Widths above the kernel's 32-column chunk take the multi-chunk path.
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let sizes = [(3, 45)];
        let m = random_model(&mut rng, 1, &sizes, Variant::LocallyConnected, 5, 0.5);
        let y = random_pyramid(&mut rng, 1, &sizes, 1.5);
        let (_, jac) = m.jacobian(&y).unwrap();
        for p in 0..3 * 45 {
            for j in 0..4 {
                let want = naive_term(&m, &y, 0, 0, j + 1, p);
                assert!(
                    (jac.levels[0][p * 4 + j] as f64 - want).abs() < 1e-4,
                    "p{p} j{j}"
                );
            }
        }
    }

    #[test]
    fn levels_narrower_than_the_neighbourhood_radius_work() {
        // A 6-level pyramid ends at 1x1: with n_f = 5 (radius 2) the column bounds of the
        // generic kernels went negative and panicked (found by the loader fuzzer).
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        for (sizes, nf) in [
            (vec![(4, 4), (2, 2), (1, 1)], 5),
            (vec![(11, 1)], 5),
            (vec![(2, 2), (1, 1)], 7),
        ] {
            let m = random_model(&mut rng, 2, &sizes, Variant::LocallyConnected, nf, 0.5);
            let y = random_pyramid(&mut rng, 2, &sizes, 1.5);
            let (f0, jac) = m.jacobian(&y).unwrap();
            for (l, &(h, w)) in sizes.iter().enumerate() {
                for c in 0..2 {
                    for p in 0..h * w {
                        let want0 = y.map(c, l)[p] as f64 + naive_term(&m, &y, l, c, 0, p);
                        assert!((f0.map(c, l)[p] as f64 - want0).abs() < 1e-4);
                        for j in 0..4 {
                            let want = naive_term(&m, &y, l, c, j + 1, p);
                            let got = jac.levels[l][(c * h * w + p) * 4 + j] as f64;
                            assert!((got - want).abs() < 1e-4, "{sizes:?} n_f {nf}");
                        }
                    }
                }
            }
            let mut terms = vec![ChannelTerms::default(); m.n_cl()];
            m.servo_terms(&y, &y, &mut terms).unwrap();
            // Backward: d/dW of <gt, a> is gt(row, x) * y(row + dy - r, x + dx - r).
            for (l, &(h, w)) in sizes.iter().enumerate() {
                let g = m.geom(l);
                let gt: Vec<f32> = (0..g.b_len())
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                let (mut gw, mut gb) = (vec![0.0f32; g.w_len()], vec![0.0f32; g.b_len()]);
                let yl = y.map(0, l);
                backward(&g, &gt, yl, &mut gw, &mut gb);
                let r = (nf / 2) as isize;
                for t in 0..N_TERMS {
                    for row in 0..h {
                        for x in 0..w {
                            let gv = gt[g.b_index(t, row * w + x)];
                            for dy in 0..nf {
                                for dx in 0..nf {
                                    let (yy, xx) = (
                                        row as isize + dy as isize - r,
                                        x as isize + dx as isize - r,
                                    );
                                    let inside =
                                        yy >= 0 && xx >= 0 && yy < h as isize && xx < w as isize;
                                    let want = if inside {
                                        gv * yl[yy as usize * w + xx as usize]
                                    } else {
                                        0.0
                                    };
                                    let got = gw[m.lc_w_index(l, 0, t, row, x, dy, dx)];
                                    assert!((got - want).abs() < 1e-6, "{sizes:?} n_f {nf}");
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn servo_terms_agree_with_terms_from_jacobian() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let sizes = [(32, 32), (16, 16), (8, 8)];
        for (v, nf, c_n) in [
            (Variant::LocallyConnected, 5, 3),
            (Variant::FullyConnected, 0, 2),
        ] {
            let sz: &[(usize, usize)] = if v == Variant::FullyConnected {
                &sizes[1..]
            } else {
                &sizes
            };
            let m = random_model(&mut rng, c_n, sz, v, nf, 0.5);
            let y = random_pyramid(&mut rng, c_n, sz, 1.5);
            let ys = random_pyramid(&mut rng, c_n, sz, 1.5);
            let mut out = vec![ChannelTerms::default(); m.n_cl()];
            m.servo_terms(&y, &ys, &mut out).unwrap();
            let (f0, jac) = m.jacobian(&y).unwrap();
            for (l, &(h, w)) in sz.iter().enumerate() {
                let hw = h * w;
                for c in 0..c_n {
                    let mut want = ChannelTerms::default();
                    for p in 0..hw {
                        let z = (ys.map(c, l)[p] - f0.map(c, l)[p]) as f64;
                        let jr: Vec<f64> = (0..4)
                            .map(|j| jac.levels[l][(c * hw + p) * 4 + j] as f64)
                            .collect();
                        want.zz += z * z / hw as f64;
                        for i in 0..4 {
                            want.jz[i] += jr[i] * z / hw as f64;
                            for j in i..4 {
                                want.jj[sym4_index(i, j)] += jr[i] * jr[j] / hw as f64;
                            }
                        }
                    }
                    let got = out[cl_index(c, l, c_n)];
                    let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * (1.0 + b.abs());
                    assert!(close(got.zz, want.zz), "{v:?} zz {} vs {}", got.zz, want.zz);
                    assert!(
                        got.jz.iter().zip(&want.jz).all(|(a, b)| close(*a, *b)),
                        "{v:?} jz"
                    );
                    assert!(
                        got.jj.iter().zip(&want.jj).all(|(a, b)| close(*a, *b)),
                        "{v:?} jj"
                    );
                }
            }
            // Shape errors instead of panics.
            let mut short = vec![ChannelTerms::default(); m.n_cl() - 1];
            assert!(m.servo_terms(&y, &ys, &mut short).is_err());
            let wrong = random_pyramid(&mut rng, c_n + 1, sz, 1.5);
            assert!(m.servo_terms(&wrong, &ys, &mut out).is_err());
        }
    }

    #[test]
    fn zero_model_predicts_no_change_and_layout_is_validated() {
        let sizes = [(4, 4), (2, 2)];
        let m = BilinearDynamics::zeros(3, &sizes, Variant::LocallyConnected, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let y = random_pyramid(&mut rng, 3, &sizes, 1.5);
        assert_eq!(m.predict(&y, &[1.0, -1.0, 0.5, 0.0]).unwrap(), y);
        assert!(BilinearDynamics::zeros(3, &sizes, Variant::LocallyConnected, 4).is_err());
        assert!(BilinearDynamics::zeros(0, &sizes, Variant::LocallyConnected, 3).is_err());
        let mut bad = m.clone();
        bad.levels[1].w.pop();
        assert!(bad.check().is_err());
        assert_eq!(
            Variant::parse(Variant::FullyConnected.as_str()).unwrap(),
            Variant::FullyConnected
        );
        assert!(Variant::parse("conv").is_err());
    }
}
