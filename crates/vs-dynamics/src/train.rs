//! Training the bilinear dynamics with a hand-written Adam (SPEC section 3).
//!
//! Loss = sum over levels of 1/2 mean-over-batch |y'_l - yhat'_l|^2 + weight_decay / 2 |W|^2
//! (biases not decayed). Gradients are analytic: with r = yhat' - y' and the term maps
//! a_t = W_t * y + B_t, d loss / d a_t = r u_t / batch (u_0 = 1 for the drift), and the
//! convolution-shaped backward pass of [`crate::bilinear`] carries that to W and B.
//!
//! Channels and levels never interact, so every (channel, level) "unit" owns a disjoint slice
//! of the parameters and its own Adam state; each iteration runs the channels (each with its
//! levels' units) in parallel with rayon on the same mini-batch. For the locally connected
//! model the gradient and the Adam step are one fused pass over the parameters
//! ([`crate::bilinear::kernels::lc_train_batch_adam`]), bitwise the separate passes. Batches are drawn (with replacement) from one seeded
//! ChaCha8 stream, and per-unit losses are summed in a fixed order, so a run is reproducible.

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::bilinear::{forward, BilinearDynamics, LevelGeom, LevelModel, Variant, N_TERMS};
use crate::checkpoint::TrainCheckpoint;
use crate::dataset::{DatasetFeatures, DynamicsDataset, FeatureData, FeatureDtype};
use crate::error::{invalid, shape_err, Result};
use crate::features::{pixel_features, FeatureMaps, FeaturePyramid, Standardizer};
use crate::model::ModelFile;
use crate::servo::ACTION_DIM;

/// Every knob of training, with the paper's values as defaults (SPEC section 3).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrainParams {
    /// Adam iterations (10,000).
    pub iterations: usize,
    /// Transitions per mini-batch (32).
    pub batch_size: usize,
    /// Initial learning rate (1e-3).
    pub learning_rate: f64,
    /// Multiplicative learning-rate decay (0.9) ...
    pub lr_decay: f64,
    /// ... applied every this many iterations (1000): lr = lr0 * decay^floor(iter / every).
    pub lr_decay_every: usize,
    /// Adam beta1 (0.9).
    pub beta1: f64,
    /// Adam beta2 (0.999).
    pub beta2: f64,
    /// Adam epsilon (1e-8).
    pub epsilon: f64,
    /// L2 weight decay on W, not on biases (5e-4).
    pub weight_decay: f64,
    /// Seed of initialisation, batch sampling and the train/validation split.
    pub seed: u64,
    /// Fraction of trajectories held out for validation (0.1; the authors used a separate
    /// 10-trajectory set next to 100 training trajectories).
    pub val_fraction: f64,
    /// Pyramid levels (3: 32, 16, 8).
    pub levels: usize,
    /// Hide the progress bar (it is also hidden when stderr is not a terminal).
    pub quiet: bool,
}

impl Default for TrainParams {
    fn default() -> Self {
        Self {
            iterations: 10_000,
            batch_size: 32,
            learning_rate: 1e-3,
            lr_decay: 0.9,
            lr_decay_every: 1000,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            weight_decay: 5e-4,
            seed: 0,
            val_fraction: 0.1,
            levels: crate::features::DEFAULT_LEVELS,
            quiet: false,
        }
    }
}

impl TrainParams {
    /// The most Adam iterations.
    pub const MAX_ITERATIONS: usize = 100_000_000;
    /// The largest mini-batch.
    pub const MAX_BATCH_SIZE: usize = 1 << 16;
    /// The most pyramid levels of 32x32 maps (32, 16, 8, 4, 2, 1).
    pub const MAX_LEVELS: usize = 6;

    /// Reject values that would make training meaningless or non-finite: the first one out
    /// of its range is a [`DynamicsError::InvalidParam`] naming the field and the range.
    pub fn check(&self) -> Result<()> {
        fn bad(name: &'static str, value: impl std::fmt::Display, valid: &str) -> Result<()> {
            Err(crate::error::DynamicsError::InvalidParam {
                name,
                value: value.to_string(),
                valid: valid.to_string(),
            })
        }
        let in_range = |name, v: usize, max: usize| {
            if (1..=max).contains(&v) {
                Ok(())
            } else {
                bad(name, v, &format!("1..={max}"))
            }
        };
        let positive = |name, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bad(name, v, "> 0 (finite)")
            }
        };
        let unit_open = |name, v: f64| {
            if (0.0..1.0).contains(&v) {
                Ok(())
            } else {
                bad(name, v, "[0, 1)")
            }
        };
        in_range("iterations", self.iterations, Self::MAX_ITERATIONS)?;
        in_range("batch_size", self.batch_size, Self::MAX_BATCH_SIZE)?;
        positive("learning_rate", self.learning_rate)?;
        positive("lr_decay", self.lr_decay)?;
        in_range("lr_decay_every", self.lr_decay_every, usize::MAX)?;
        unit_open("beta1", self.beta1)?;
        unit_open("beta2", self.beta2)?;
        positive("epsilon", self.epsilon)?;
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("weight_decay", self.weight_decay, ">= 0 (finite)");
        }
        unit_open("val_fraction", self.val_fraction)?;
        in_range("levels", self.levels, Self::MAX_LEVELS)?;
        Ok(())
    }

    /// Learning rate at (0-based) iteration `iter`.
    pub fn lr_at(&self, iter: usize) -> f64 {
        self.learning_rate * self.lr_decay.powi((iter / self.lr_decay_every) as i32)
    }
}

/// One transition (y_t, u_t, y_{t+1}), as indices into [`TransitionSet::frames`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// Frame of y_t.
    pub from: usize,
    /// Frame of y_{t+1}.
    pub to: usize,
    /// Normalized action u_t.
    pub u: [f32; ACTION_DIM],
    /// Trajectory this transition belongs to (for the train/validation split).
    pub trajectory: usize,
}

/// Raw level-0 feature maps of every frame plus the standardizer: training standardizes and
/// pools each (frame, channel, level) map when it reads it, with exactly the arithmetic of
/// [`FeaturePyramid::build`], so no pyramid is ever stored. With f16 data this holds 512
/// channels x 10,000 frames in about 10 GB, where f32 pyramids would take 27 GB.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrames {
    /// Frame after frame, C x H x W each (the data set's buffer, shared).
    pub data: FeatureData,
    /// Channels C.
    pub channels: usize,
    /// Level-0 height H.
    pub height: usize,
    /// Level-0 width W.
    pub width: usize,
    /// Pyramid levels L.
    pub levels: usize,
    /// Per-channel standardization of the raw values.
    pub standardizer: Standardizer,
}

/// The features training reads: explicit standardized pyramids (any values; tests and small
/// sets) or raw frames pooled on the fly.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameStore {
    /// One pyramid per frame, all with the same layout.
    Pyramids(Vec<FeaturePyramid>),
    /// Raw level-0 maps, standardized and pooled when read.
    Raw(RawFrames),
}

impl FrameStore {
    /// Number of frames.
    pub fn len(&self) -> usize {
        match self {
            Self::Pyramids(p) => p.len(),
            Self::Raw(r) => r.data.len() / (r.channels * r.height * r.width).max(1),
        }
    }

    /// True when there are no frames.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Channels C.
    pub fn channels(&self) -> usize {
        match self {
            Self::Pyramids(p) => p.first().map_or(0, |f| f.channels()),
            Self::Raw(r) => r.channels,
        }
    }

    /// (H_l, W_l) of every level.
    pub fn level_sizes(&self) -> Vec<(usize, usize)> {
        match self {
            Self::Pyramids(p) => p.first().map(|f| f.level_sizes()).unwrap_or_default(),
            Self::Raw(r) => (0..r.levels)
                .map(|l| (r.height >> l, r.width >> l))
                .collect(),
        }
    }

    /// The standardized map of channel `c`, level `l` of `frame`; `scratch` holds the pooled
    /// levels of a raw frame (sized on first use).
    pub fn map<'a>(
        &'a self,
        frame: usize,
        c: usize,
        l: usize,
        scratch: &'a mut Vec<f32>,
    ) -> &'a [f32] {
        match self {
            Self::Pyramids(p) => p[frame].map(c, l),
            Self::Raw(r) => {
                let (h, w) = (r.height, r.width);
                let total: usize = (0..=l).map(|k| (h >> k) * (w >> k)).sum();
                scratch.resize(total, 0.0);
                let base = &mut scratch[..h * w];
                r.data.read_into((frame * r.channels + c) * h * w, base);
                // As Standardizer::apply_in_place, then FeaturePyramid's 2x2 mean pools.
                let (m, inv) = (r.standardizer.mean[c], 1.0 / r.standardizer.std[c]);
                for v in base.iter_mut() {
                    *v = (*v - m) * inv;
                }
                let mut start = 0;
                for k in 1..=l {
                    let (sh, sw) = (h >> (k - 1), w >> (k - 1));
                    let (dh, dw) = (h >> k, w >> k);
                    let (src, dst) = scratch[start..].split_at_mut(sh * sw);
                    for y in 0..dh {
                        for x in 0..dw {
                            let i = 2 * y * sw + 2 * x;
                            dst[y * dw + x] =
                                0.25 * (src[i] + src[i + 1] + src[i + sw] + src[i + sw + 1]);
                        }
                    }
                    start += sh * sw;
                }
                &scratch[start..start + (h >> l) * (w >> l)]
            }
        }
    }

    /// The whole standardized pyramid of `frame` (materialized).
    pub fn pyramid(&self, frame: usize) -> Result<FeaturePyramid> {
        match self {
            Self::Pyramids(p) => Ok(p[frame].clone()),
            Self::Raw(r) => {
                let plane = r.channels * r.height * r.width;
                let mut raw = FeatureMaps::zeros(r.channels, r.height, r.width);
                r.data.read_into(frame * plane, &mut raw.data);
                FeaturePyramid::build(&raw, &r.standardizer, r.levels)
            }
        }
    }

    fn expect_layout(&self, what: &str, channels: usize, sizes: &[(usize, usize)]) -> Result<()> {
        if self.channels() != channels || self.level_sizes() != sizes {
            return Err(shape_err(
                what,
                format!("{channels} channels, levels {sizes:?}"),
                format!(
                    "{} channels, levels {:?}",
                    self.channels(),
                    self.level_sizes()
                ),
            ));
        }
        Ok(())
    }
}

/// Feature maps of every frame, stored once, plus the transitions between them.
#[derive(Clone, Debug, PartialEq)]
pub struct TransitionSet {
    /// The frames' features.
    pub frames: FrameStore,
    /// Transitions indexing `frames`.
    pub transitions: Vec<Transition>,
}

/// Indices into [`TransitionSet::transitions`] used for training and for validation.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Split {
    /// Training transitions.
    pub train: Vec<usize>,
    /// Validation transitions.
    pub val: Vec<usize>,
}

impl TransitionSet {
    /// Check and wrap frames and transitions (indices in range, one layout, finite actions).
    pub fn new(frames: Vec<FeaturePyramid>, transitions: Vec<Transition>) -> Result<Self> {
        let Some(first) = frames.first() else {
            return Err(invalid("transition set", "no frames"));
        };
        let (c, sizes) = (first.channels(), first.level_sizes());
        for (i, f) in frames.iter().enumerate() {
            f.expect_layout(&format!("frame {i} of the transition set"), c, &sizes)?;
        }
        Self::with_store(FrameStore::Pyramids(frames), transitions)
    }

    /// Wrap raw frames (checked: sizes divisible by 2^(L-1), standardizer of C channels) and
    /// transitions.
    pub fn from_raw(raw: RawFrames, transitions: Vec<Transition>) -> Result<Self> {
        raw.standardizer.check()?;
        let div = 1usize << raw.levels.saturating_sub(1);
        if raw.levels == 0
            || raw.channels == 0
            || raw.height % div != 0
            || raw.width % div != 0
            || raw.standardizer.channels() != raw.channels
            || raw.data.len() % (raw.channels * raw.height * raw.width) != 0
        {
            return Err(invalid(
                "raw training frames",
                format!(
                    "{} values of {} x {} x {} with {} levels and a {}-channel standardizer",
                    raw.data.len(),
                    raw.channels,
                    raw.height,
                    raw.width,
                    raw.levels,
                    raw.standardizer.channels()
                ),
            ));
        }
        Self::with_store(FrameStore::Raw(raw), transitions)
    }

    fn with_store(frames: FrameStore, transitions: Vec<Transition>) -> Result<Self> {
        let n = frames.len();
        for (i, t) in transitions.iter().enumerate() {
            if t.from >= n || t.to >= n {
                return Err(invalid(
                    format!("transition {i}"),
                    format!("frames {} -> {} out of {n}", t.from, t.to),
                ));
            }
            if !t.u.iter().all(|v| v.is_finite()) {
                return Err(invalid(
                    format!("transition {i}"),
                    format!("non-finite action {:?}", t.u),
                ));
            }
        }
        Ok(Self {
            frames,
            transitions,
        })
    }

    /// Build from trajectories: `frames[n]` has T+1 pyramids and `actions[n]` T actions.
    pub fn from_trajectories(
        trajectories: Vec<(Vec<FeaturePyramid>, Vec<[f32; ACTION_DIM]>)>,
    ) -> Result<Self> {
        let mut frames = Vec::new();
        let mut transitions = Vec::new();
        for (n, (fs, us)) in trajectories.into_iter().enumerate() {
            if fs.len() != us.len() + 1 {
                return Err(shape_err(
                    format!("trajectory {n} frames (actions + 1)"),
                    us.len() + 1,
                    fs.len(),
                ));
            }
            let base = frames.len();
            for (t, u) in us.into_iter().enumerate() {
                transitions.push(Transition {
                    from: base + t,
                    to: base + t + 1,
                    u,
                    trajectory: n,
                });
            }
            frames.extend(fs);
        }
        Self::new(frames, transitions)
    }

    /// Number of distinct trajectories.
    pub fn n_trajectories(&self) -> usize {
        let mut ids: Vec<usize> = self.transitions.iter().map(|t| t.trajectory).collect();
        ids.sort_unstable();
        ids.dedup();
        ids.len()
    }

    /// Hold out round(fraction * n_traj) whole trajectories (at least one when fraction > 0
    /// and there are two or more), chosen with a seeded shuffle.
    pub fn split_by_trajectory(&self, val_fraction: f64, seed: u64) -> Result<Split> {
        if !(0.0..1.0).contains(&val_fraction) {
            return Err(invalid(
                "validation fraction",
                format!("{val_fraction} (must be in [0, 1))"),
            ));
        }
        let mut ids: Vec<usize> = self.transitions.iter().map(|t| t.trajectory).collect();
        ids.sort_unstable();
        ids.dedup();
        let val_ids = val_trajectories(&ids, val_fraction, seed);
        let (mut train, mut val) = (Vec::new(), Vec::new());
        for (i, t) in self.transitions.iter().enumerate() {
            if val_ids.contains(&t.trajectory) {
                val.push(i);
            } else {
                train.push(i);
            }
        }
        Ok(Split { train, val })
    }

    pub(crate) fn check_model(&self, model: &BilinearDynamics) -> Result<()> {
        self.frames.expect_layout(
            "training frames for this model",
            model.channels,
            &model.level_sizes(),
        )
    }

    pub(crate) fn check_indices(&self, what: &str, idx: &[usize]) -> Result<()> {
        if let Some(&i) = idx.iter().find(|&&i| i >= self.transitions.len()) {
            return Err(invalid(
                what,
                format!("transition index {i} out of {}", self.transitions.len()),
            ));
        }
        Ok(())
    }
}

/// The validation trajectories among sorted, distinct `ids`: round(fraction * n) of them (at
/// least one when fraction > 0 and n >= 2, never all), chosen by a seeded shuffle.
fn val_trajectories(
    ids: &[usize],
    val_fraction: f64,
    seed: u64,
) -> std::collections::HashSet<usize> {
    let mut ids = ids.to_vec();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_5911_u64);
    for i in (1..ids.len()).rev() {
        ids.swap(i, rng.random_range(0..=i));
    }
    let mut n_val = (val_fraction * ids.len() as f64).round() as usize;
    if val_fraction > 0.0 && ids.len() >= 2 {
        n_val = n_val.clamp(1, ids.len() - 1);
    }
    ids[..n_val.min(ids.len())].iter().copied().collect()
}

/// What a training run achieved.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainReport {
    /// Data loss (no weight decay) on the whole training split after the last iteration.
    pub final_train_loss: f64,
    /// Data loss on the validation split (None when it is empty).
    pub val_loss: Option<f64>,
    /// Validation loss of the no-change prediction y' = y (None when the split is empty).
    pub val_baseline_loss: Option<f64>,
    /// Iterations run.
    pub iterations: usize,
    /// Wall-clock seconds of the Adam loop.
    pub seconds: f64,
    /// (iteration, mini-batch loss including weight decay) every 100 iterations and at the end.
    pub history: Vec<(usize, f64)>,
}

/// The gradient of the loss, laid out exactly like the model's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Gradient {
    /// One entry per level: d loss / d w and d loss / d b.
    pub levels: Vec<LevelModel>,
}

/// One (channel, level): its parameter slices, gradient, Adam state and scratch.
struct Unit<'a> {
    l: usize,
    c: usize,
    g: LevelGeom,
    w: &'a mut [f32],
    b: &'a mut [f32],
    gw: Vec<f32>,
    gb: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
    mb: Vec<f32>,
    vb: Vec<f32>,
    fc: FcScratch,
    /// Scratch for the maps of y and y' when frames are pooled on the fly.
    sy: Vec<f32>,
    sy1: Vec<f32>,
    /// ... one per batch sample for the batched kernel, with its padded maps and losses.
    sys: Vec<Vec<f32>>,
    sy1s: Vec<Vec<f32>>,
    scratch: crate::bilinear::kernels::TrainScratch,
    loss: f64,
}

/// Batch matrices of the fully connected variant (column-major, one column per sample),
/// sized on first use.
#[derive(Default)]
struct FcScratch {
    /// Inputs y_b, HW x B.
    y: Vec<f32>,
    /// Term maps W y_b (no bias), 5HW x B; reused for the gradient G.
    a: Vec<f32>,
}

fn make_units(model: &mut BilinearDynamics, with_adam: bool) -> Vec<Unit<'_>> {
    let channels = model.channels;
    let geoms: Vec<LevelGeom> = (0..model.n_levels()).map(|l| model.geom(l)).collect();
    let mut units = Vec::with_capacity(model.n_cl());
    for (l, lvl) in model.levels.iter_mut().enumerate() {
        let g = geoms[l];
        let (nw, nb) = (g.w_len(), g.b_len());
        for (c, (w, b)) in lvl
            .w
            .chunks_exact_mut(nw)
            .zip(lvl.b.chunks_exact_mut(nb))
            .enumerate()
        {
            let adam = |n: usize| {
                if with_adam {
                    vec![0.0f32; n]
                } else {
                    Vec::new()
                }
            };
            units.push(Unit {
                l,
                c,
                g,
                w,
                b,
                gw: vec![0.0; nw],
                gb: vec![0.0; nb],
                m: adam(nw),
                v: adam(nw),
                mb: adam(nb),
                vb: adam(nb),
                fc: FcScratch::default(),
                sy: Vec::new(),
                sy1: Vec::new(),
                sys: Vec::new(),
                sy1s: Vec::new(),
                scratch: Default::default(),
                loss: 0.0,
            });
        }
        debug_assert!(units.len() == (l + 1) * channels);
    }
    // Largest units first so that rayon's splitting balances the two cores better.
    units.sort_by_key(|u| std::cmp::Reverse(u.g.w_len()));
    units
}

impl Unit<'_> {
    /// One training iteration of this unit: the mini-batch loss and gradient, then Adam step
    /// `t` with learning rate `lr`. Fused into one pass over the parameters where the kernel
    /// exists (bitwise the separate passes); `self.loss` is set only when `with_loss`.
    #[allow(clippy::too_many_arguments)]
    fn train_step(
        &mut self,
        data: &TransitionSet,
        batch: &[usize],
        weight_decay: f32,
        t: i32,
        lr: f64,
        p: &TrainParams,
        with_loss: bool,
    ) {
        if !crate::bilinear::kernels::has_fused_adam_kernel(&self.g) {
            self.loss_and_grad(data, batch, weight_decay);
            self.adam(t, lr, p);
            return;
        }
        let (l, c) = (self.l, self.c);
        let (mut sys, mut sy1s) = (
            std::mem::take(&mut self.sys),
            std::mem::take(&mut self.sy1s),
        );
        if sys.len() < batch.len() {
            sys.resize_with(batch.len(), Vec::new);
            sy1s.resize_with(batch.len(), Vec::new);
        }
        let ys: Vec<&[f32]> = batch
            .iter()
            .zip(sys.iter_mut())
            .map(|(&i, s)| data.frames.map(data.transitions[i].from, c, l, s))
            .collect();
        let y1s: Vec<&[f32]> = batch
            .iter()
            .zip(sy1s.iter_mut())
            .map(|(&i, s)| data.frames.map(data.transitions[i].to, c, l, s))
            .collect();
        let us: Vec<[f32; ACTION_DIM]> = batch.iter().map(|&i| data.transitions[i].u).collect();
        self.fused_step(&ys, &y1s, &us, weight_decay, t, lr, p, with_loss);
        (self.sys, self.sy1s) = (sys, sy1s);
    }

    /// [`Self::train_step`] with the fused kernel, on the batch's maps of this unit's level.
    #[allow(clippy::too_many_arguments)]
    fn fused_step(
        &mut self,
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; ACTION_DIM]],
        weight_decay: f32,
        t: i32,
        lr: f64,
        p: &TrainParams,
        with_loss: bool,
    ) {
        // The decay term of the loss, from the weights before the step (as loss_and_grad).
        let mut decay = 0.0f64;
        if with_loss && weight_decay > 0.0 {
            for &w in self.w.iter() {
                decay += (w as f64) * (w as f64);
            }
        }
        let n = ys.len();
        let l2 = crate::bilinear::kernels::lc_train_batch_adam(
            &self.g,
            self.w,
            self.b,
            ys,
            y1s,
            us,
            1.0 / n as f32,
            adam_step(t, lr, p, weight_decay),
            (&mut self.m, &mut self.v),
            (&mut self.mb, &mut self.vb),
            &mut self.scratch,
        )
        .expect("the fused kernel exists for this unit");
        self.loss = if with_loss {
            0.5 * l2 / n as f64 + 0.5 * weight_decay as f64 * decay
        } else {
            f64::NAN
        };
    }

    /// Zero the gradient, then accumulate the data loss 1/2 sum_batch |r|^2 / B and its
    /// gradient (plus weight decay) over the mini-batch.
    fn loss_and_grad(&mut self, data: &TransitionSet, batch: &[usize], weight_decay: f32) {
        let (g, l, c) = (self.g, self.l, self.c);
        if g.variant == Variant::FullyConnected {
            self.gb.fill(0.0);
            let loss = self.fc_data_grad(data, batch);
            self.add_decay(loss, batch.len(), weight_decay);
            return;
        }
        let (mut sys, mut sy1s) = (
            std::mem::take(&mut self.sys),
            std::mem::take(&mut self.sy1s),
        );
        if sys.len() < batch.len() {
            sys.resize_with(batch.len(), Vec::new);
            sy1s.resize_with(batch.len(), Vec::new);
        }
        let ys: Vec<&[f32]> = batch
            .iter()
            .zip(sys.iter_mut())
            .map(|(&i, s)| data.frames.map(data.transitions[i].from, c, l, s))
            .collect();
        let y1s: Vec<&[f32]> = batch
            .iter()
            .zip(sy1s.iter_mut())
            .map(|(&i, s)| data.frames.map(data.transitions[i].to, c, l, s))
            .collect();
        let us: Vec<[f32; ACTION_DIM]> = batch.iter().map(|&i| data.transitions[i].u).collect();
        self.lc_loss_and_grad(&ys, &y1s, &us, weight_decay);
        (self.sys, self.sy1s) = (sys, sy1s);
    }

    /// [`Self::loss_and_grad`] of the locally connected variant on the batch's maps of this
    /// unit's level.
    fn lc_loss_and_grad(
        &mut self,
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; ACTION_DIM]],
        weight_decay: f32,
    ) {
        self.gb.fill(0.0);
        self.gw.fill(0.0);
        let loss = self.lc_data_grad(ys, y1s, us, 1.0 / ys.len() as f32);
        self.add_decay(loss, ys.len(), weight_decay);
    }

    /// Add weight decay to the gradient and set `self.loss` from the data term's sum |r|^2
    /// over `n` samples and the decay term.
    fn add_decay(&mut self, l2: f64, n: usize, weight_decay: f32) {
        let mut decay = 0.0f64;
        if weight_decay > 0.0 {
            for (d, &w) in self.gw.iter_mut().zip(self.w.iter()) {
                *d += weight_decay * w;
                decay += (w as f64) * (w as f64);
            }
        }
        self.loss = 0.5 * l2 / n as f64 + 0.5 * weight_decay as f64 * decay;
    }

    /// Adds the locally connected data term's gradient over the batch's maps of this unit's
    /// level (`scale` = 1 / batch size) to `gw`, `gb`; returns sum |r|^2.
    fn lc_data_grad(
        &mut self,
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; ACTION_DIM]],
        scale: f32,
    ) -> f64 {
        crate::bilinear::kernels::lc_train_batch(
            &self.g,
            self.w,
            self.b,
            ys,
            y1s,
            us,
            scale,
            &mut self.gw,
            &mut self.gb,
            &mut self.scratch,
        )
        .expect("every locally connected shape has a batched kernel")
    }

    /// Fully connected data term as two matrix products (faer): A = W Y for the whole batch,
    /// then dW = G Y^T with G = d loss / d A. Returns sum |r|^2; sets `gw` and adds to `gb`.
    fn fc_data_grad(&mut self, data: &TransitionSet, batch: &[usize]) -> f64 {
        use faer::linalg::matmul::matmul;
        use faer::{Accum, MatMut, MatRef, Par};
        let (g, l, c) = (self.g, self.l, self.c);
        let (n, nb) = (g.h * g.w, batch.len());
        let m = N_TERMS * n;
        self.fc.y.resize(n * nb, 0.0);
        self.fc.a.resize(m * nb, 0.0);
        for (col, &i) in self.fc.y.chunks_exact_mut(n).zip(batch) {
            col.copy_from_slice(
                data.frames
                    .map(data.transitions[i].from, c, l, &mut self.sy),
            );
        }
        let wm = MatRef::from_row_major_slice(&*self.w, m, n);
        let ym = MatRef::from_column_major_slice(&self.fc.y, n, nb);
        matmul(
            MatMut::from_column_major_slice_mut(&mut self.fc.a, m, nb),
            Accum::Replace,
            wm,
            ym,
            1.0f32,
            Par::Seq,
        );
        let scale = 1.0 / nb as f32;
        let mut loss = 0.0f64;
        for ((col, yb), &i) in self
            .fc
            .a
            .chunks_exact_mut(m)
            .zip(self.fc.y.chunks_exact(n))
            .zip(batch)
        {
            let tr = &data.transitions[i];
            let (y1, u) = (data.frames.map(tr.to, c, l, &mut self.sy1), tr.u);
            for p in 0..n {
                let at = &mut col[p * N_TERMS..(p + 1) * N_TERMS];
                let bt = &self.b[p * N_TERMS..(p + 1) * N_TERMS];
                let a: [f32; N_TERMS] = std::array::from_fn(|t| at[t] + bt[t]);
                let r =
                    yb[p] + a[0] + u[0] * a[1] + u[1] * a[2] + u[2] * a[3] + u[3] * a[4] - y1[p];
                loss += (r as f64) * (r as f64);
                let rs = r * scale;
                at[0] = rs;
                for j in 0..ACTION_DIM {
                    at[j + 1] = rs * u[j];
                }
                for t in 0..N_TERMS {
                    self.gb[p * N_TERMS + t] += at[t];
                }
            }
        }
        let gm = MatRef::from_column_major_slice(&self.fc.a, m, nb);
        let yt = MatRef::from_row_major_slice(&self.fc.y, nb, n);
        matmul(
            MatMut::from_row_major_slice_mut(&mut self.gw, m, n),
            Accum::Replace,
            gm,
            yt,
            1.0f32,
            Par::Seq,
        );
        loss
    }

    /// Data loss only, summed (not averaged) over `idx`: 1/2 sum |r|^2. The locally connected
    /// model takes the batched training kernel, 32 transitions at a time (its gradient is
    /// discarded): several times faster than the per-pixel loop below, which sums in another
    /// order, so the two agree to rounding (a test checks 1e-5 relative), not bitwise.
    fn data_loss(&mut self, data: &TransitionSet, idx: &[usize], baseline: bool) {
        let (g, l, c) = (self.g, self.l, self.c);
        if !baseline && g.variant == Variant::LocallyConnected {
            let mut loss = 0.0f64;
            let mut fast = true;
            for chunk in idx.chunks(32) {
                if self.sys.len() < chunk.len() {
                    self.sys.resize_with(chunk.len(), Vec::new);
                    self.sy1s.resize_with(chunk.len(), Vec::new);
                }
                let ys: Vec<&[f32]> = chunk
                    .iter()
                    .zip(self.sys.iter_mut())
                    .map(|(&i, s)| data.frames.map(data.transitions[i].from, c, l, s))
                    .collect();
                let y1s: Vec<&[f32]> = chunk
                    .iter()
                    .zip(self.sy1s.iter_mut())
                    .map(|(&i, s)| data.frames.map(data.transitions[i].to, c, l, s))
                    .collect();
                let us: Vec<[f32; ACTION_DIM]> =
                    chunk.iter().map(|&i| data.transitions[i].u).collect();
                match crate::bilinear::kernels::lc_train_batch(
                    &g,
                    self.w,
                    self.b,
                    &ys,
                    &y1s,
                    &us,
                    1.0,
                    &mut self.gw,
                    &mut self.gb,
                    &mut self.scratch,
                ) {
                    Some(l2) => loss += l2,
                    None => {
                        fast = false;
                        break;
                    }
                }
            }
            if fast {
                self.loss = 0.5 * loss;
                return;
            }
        }
        let mut loss = 0.0f64;
        for &i in idx {
            let tr = &data.transitions[i];
            let y = data.frames.map(tr.from, c, l, &mut self.sy);
            let y1 = data.frames.map(tr.to, c, l, &mut self.sy1);
            if baseline {
                loss += y
                    .iter()
                    .zip(y1)
                    .map(|(&a, &b)| ((a - b) as f64).powi(2))
                    .sum::<f64>();
                continue;
            }
            let u = tr.u;
            forward(&g, self.w, self.b, y, |p, a| {
                let r = y[p] + a[0] + u[0] * a[1] + u[1] * a[2] + u[2] * a[3] + u[3] * a[4] - y1[p];
                loss += (r as f64) * (r as f64);
            });
        }
        self.loss = 0.5 * loss;
    }

    /// One Adam step at (1-based) step `t` with learning rate `lr`.
    fn adam(&mut self, t: i32, lr: f64, p: &TrainParams) {
        let s = adam_step(t, lr, p, 0.0);
        let (b1, b2, c1, c2, lr, eps) = (s.b1, s.b2, s.c1, s.c2, s.lr, s.eps);
        let step = |x: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
            for (((x, &g), m), v) in x.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *x -= lr * (*m * c1) / ((*v * c2).sqrt() + eps);
            }
        };
        step(self.w, &self.gw, &mut self.m, &mut self.v);
        step(self.b, &self.gb, &mut self.mb, &mut self.vb);
    }
}

/// The pooled maps of one channel's batch frames, every level (raw frames only).
#[derive(Default)]
struct ChannelMaps {
    ys: Vec<Vec<f32>>,
    y1s: Vec<Vec<f32>>,
}

/// One training iteration of one channel's units (all its levels, in level order). Raw frames
/// are standardized and pooled once per frame for all levels rather than once per level: the
/// maps are the very values [`FrameStore::map`] gives each level (so a level without the
/// fused kernel, on CPUs without AVX2 + FMA, steps bitwise as [`Unit::train_step`] would).
#[allow(clippy::too_many_arguments)]
fn train_channel(
    units: &mut [Unit<'_>],
    maps: &mut ChannelMaps,
    data: &TransitionSet,
    batch: &[usize],
    weight_decay: f32,
    t: i32,
    lr: f64,
    p: &TrainParams,
    with_loss: bool,
) {
    let shared = matches!(data.frames, FrameStore::Raw(_))
        && units
            .iter()
            .enumerate()
            .all(|(l, u)| u.l == l && u.g.variant == Variant::LocallyConnected);
    if !shared {
        for u in units.iter_mut() {
            u.train_step(data, batch, weight_decay, t, lr, p, with_loss);
        }
        return;
    }
    let (c, top) = (units[0].c, units.len() - 1);
    if maps.ys.len() < batch.len() {
        maps.ys.resize_with(batch.len(), Vec::new);
        maps.y1s.resize_with(batch.len(), Vec::new);
    }
    for ((&i, y), y1) in batch.iter().zip(&mut maps.ys).zip(&mut maps.y1s) {
        let tr = &data.transitions[i];
        data.frames.map(tr.from, c, top, y);
        data.frames.map(tr.to, c, top, y1);
    }
    let us: Vec<[f32; ACTION_DIM]> = batch.iter().map(|&i| data.transitions[i].u).collect();
    // Level l's map starts after those of levels 0..l in the pooled scratch.
    let mut start = 0;
    for u in units.iter_mut() {
        let n = u.g.h * u.g.w;
        fn level(v: &[Vec<f32>], range: std::ops::Range<usize>) -> Vec<&[f32]> {
            v.iter().map(|m| &m[range.clone()]).collect()
        }
        let ys = level(&maps.ys[..batch.len()], start..start + n);
        let y1s = level(&maps.y1s[..batch.len()], start..start + n);
        if crate::bilinear::kernels::has_fused_adam_kernel(&u.g) {
            u.fused_step(&ys, &y1s, &us, weight_decay, t, lr, p, with_loss);
        } else {
            // CPUs without AVX2 + FMA: the gradient, then a separate Adam pass.
            u.lc_loss_and_grad(&ys, &y1s, &us, weight_decay);
            u.adam(t, lr, p);
        }
        start += n;
    }
}

/// Adam's constants of (1-based) step `t` as f32, shared by the separate and the fused step.
fn adam_step(
    t: i32,
    lr: f64,
    p: &TrainParams,
    weight_decay: f32,
) -> crate::bilinear::kernels::AdamStep {
    crate::bilinear::kernels::AdamStep {
        b1: p.beta1 as f32,
        b2: p.beta2 as f32,
        c1: 1.0 / (1.0 - p.beta1.powi(t)) as f32,
        c2: 1.0 / (1.0 - p.beta2.powi(t)) as f32,
        lr: lr as f32,
        eps: p.epsilon as f32,
        weight_decay,
    }
}

/// Mean over `idx` of the data loss sum_l 1/2 |y'_l - yhat'_l|^2 (no weight decay): the
/// quantity the validation numbers of [`TrainReport`] report. `baseline` scores y' = y instead.
pub fn mean_loss(
    model: &BilinearDynamics,
    data: &TransitionSet,
    idx: &[usize],
    baseline: bool,
) -> Result<f64> {
    model.check()?;
    data.check_model(model)?;
    data.check_indices("loss indices", idx)?;
    if idx.is_empty() {
        return Err(invalid("loss indices", "empty"));
    }
    // Units only read the model here; a clone keeps the borrow simple and costs one copy.
    let mut m = model.clone();
    let mut units = make_units(&mut m, false);
    units
        .par_iter_mut()
        .for_each(|u| u.data_loss(data, idx, baseline));
    units.sort_by_key(|u| (u.l, u.c));
    Ok(units.iter().map(|u| u.loss).sum::<f64>() / idx.len() as f64)
}

/// The training loss on one mini-batch (data term + weight_decay / 2 |W|^2) and its analytic
/// gradient: exactly what each Adam step uses.
pub fn loss_and_gradient(
    model: &BilinearDynamics,
    data: &TransitionSet,
    batch: &[usize],
    weight_decay: f64,
) -> Result<(f64, Gradient)> {
    model.check()?;
    data.check_model(model)?;
    data.check_indices("batch indices", batch)?;
    if batch.is_empty() {
        return Err(invalid("batch", "empty"));
    }
    let mut m = model.clone();
    let mut grad = Gradient {
        levels: model
            .levels
            .iter()
            .map(|l| LevelModel {
                height: l.height,
                width: l.width,
                w: vec![0.0; l.w.len()],
                b: vec![0.0; l.b.len()],
            })
            .collect(),
    };
    let mut units = make_units(&mut m, false);
    units
        .par_iter_mut()
        .for_each(|u| u.loss_and_grad(data, batch, weight_decay as f32));
    units.sort_by_key(|u| (u.l, u.c));
    let loss = units.iter().map(|u| u.loss).sum();
    for u in &units {
        let (nw, nb) = (u.g.w_len(), u.g.b_len());
        grad.levels[u.l].w[u.c * nw..(u.c + 1) * nw].copy_from_slice(&u.gw);
        grad.levels[u.l].b[u.c * nb..(u.c + 1) * nb].copy_from_slice(&u.gb);
    }
    Ok((loss, grad))
}

/// Train `model` in place with Adam on `split.train`, then score both splits.
pub fn train(
    model: &mut BilinearDynamics,
    data: &TransitionSet,
    split: &Split,
    params: &TrainParams,
) -> Result<TrainReport> {
    train_checkpointed(model, data, split, params, TrainCheckpoints::none())
}

/// Receives the training state (e.g. to write it to disk with [`TrainCheckpoint::save`]).
pub type SaveCheckpoint<'a> = dyn FnMut(&TrainCheckpoint) -> Result<()> + 'a;

/// Checkpointing of [`train_checkpointed`]: a state to continue from, and a hook that receives
/// the state every `every` iterations (a resumed run then ends bitwise where an uninterrupted
/// one would: weights, Adam moments, mini-batch stream and loss history are all restored).
pub struct TrainCheckpoints<'a> {
    /// Continue from this state instead of iteration 0 (the model's weights are replaced).
    pub resume: Option<TrainCheckpoint>,
    /// Call `save` after every `every` completed iterations (0: never), except after the last.
    pub every: usize,
    pub save: Option<&'a mut SaveCheckpoint<'a>>,
}

impl TrainCheckpoints<'_> {
    /// No resume, no checkpoints.
    pub fn none() -> Self {
        Self {
            resume: None,
            every: 0,
            save: None,
        }
    }
}

/// Error unless `cp` can continue training `model` under `params`.
fn check_resume(
    cp: &TrainCheckpoint,
    model: &BilinearDynamics,
    params: &TrainParams,
) -> Result<()> {
    if cp.iteration > params.iterations {
        return Err(invalid(
            "training checkpoint",
            format!(
                "it has {} iterations done, more than the {} asked for",
                cp.iteration, params.iterations
            ),
        ));
    }
    for (what, levels) in [
        ("weights", &cp.weights),
        ("Adam first moments", &cp.adam_m),
        ("Adam second moments", &cp.adam_v),
    ] {
        let layout = |ls: &[LevelModel]| -> Vec<(usize, usize, usize, usize)> {
            ls.iter()
                .map(|l| (l.height, l.width, l.w.len(), l.b.len()))
                .collect()
        };
        if layout(levels) != layout(&model.levels) {
            return Err(shape_err(
                format!("training checkpoint {what} (levels: h, w, weights, biases)"),
                format!("{:?}", layout(&model.levels)),
                format!("{:?}", layout(levels)),
            ));
        }
    }
    Ok(())
}

/// The training state of `units` (one per (channel, level)) after `iteration` iterations.
fn snapshot(
    units: &[Unit<'_>],
    shapes: &[(usize, usize, usize, usize)],
    iteration: usize,
    rng: &ChaCha8Rng,
    history: &[(usize, f64)],
) -> TrainCheckpoint {
    let empty = || -> Vec<LevelModel> {
        shapes
            .iter()
            .map(|&(height, width, nw, nb)| LevelModel {
                height,
                width,
                w: vec![0.0; nw],
                b: vec![0.0; nb],
            })
            .collect()
    };
    let (mut weights, mut adam_m, mut adam_v) = (empty(), empty(), empty());
    for u in units {
        let (nw, nb) = (u.g.w_len(), u.g.b_len());
        let (ws, bs) = (u.c * nw..(u.c + 1) * nw, u.c * nb..(u.c + 1) * nb);
        weights[u.l].w[ws.clone()].copy_from_slice(u.w);
        weights[u.l].b[bs.clone()].copy_from_slice(u.b);
        adam_m[u.l].w[ws.clone()].copy_from_slice(&u.m);
        adam_m[u.l].b[bs.clone()].copy_from_slice(&u.mb);
        adam_v[u.l].w[ws].copy_from_slice(&u.v);
        adam_v[u.l].b[bs].copy_from_slice(&u.vb);
    }
    TrainCheckpoint {
        iteration,
        rng_word_pos: rng.get_word_pos(),
        weights,
        adam_m,
        adam_v,
        history: history.to_vec(),
    }
}

/// [`train`], resuming from `ckpt.resume` if given and handing the state to `ckpt.save` every
/// `ckpt.every` iterations. The report's `seconds` counts this call's iterations only.
pub fn train_checkpointed(
    model: &mut BilinearDynamics,
    data: &TransitionSet,
    split: &Split,
    params: &TrainParams,
    mut ckpt: TrainCheckpoints<'_>,
) -> Result<TrainReport> {
    params.check()?;
    model.check()?;
    data.check_model(model)?;
    data.check_indices("training split", &split.train)?;
    data.check_indices("validation split", &split.val)?;
    if split.train.is_empty() {
        return Err(invalid("training split", "no transitions"));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut history = Vec::new();
    let mut first = 0;
    let mut moments = None;
    if let Some(cp) = ckpt.resume.take() {
        check_resume(&cp, model, params)?;
        for (lvl, w) in model.levels.iter_mut().zip(cp.weights) {
            (lvl.w, lvl.b) = (w.w, w.b);
        }
        model.check()?;
        rng.set_word_pos(cp.rng_word_pos);
        history = cp.history;
        first = cp.iteration;
        moments = Some((cp.adam_m, cp.adam_v));
    }
    let shapes: Vec<(usize, usize, usize, usize)> = model
        .levels
        .iter()
        .map(|l| (l.height, l.width, l.w.len(), l.b.len()))
        .collect();
    let bar = if params.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(params.iterations as u64)
    };
    if let Ok(style) = ProgressStyle::with_template(
        "train dynamics {bar:30} {pos}/{len} loss {msg} [{elapsed} < {eta}]",
    ) {
        bar.set_style(style);
    }
    bar.set_position(first as u64);
    let mut batch = vec![0usize; params.batch_size];
    let model_levels = model.n_levels();
    let start = Instant::now();
    {
        let mut units = make_units(model, true);
        if let Some((m, v)) = &moments {
            for u in units.iter_mut() {
                let (nw, nb) = (u.g.w_len(), u.g.b_len());
                let (ws, bs) = (u.c * nw..(u.c + 1) * nw, u.c * nb..(u.c + 1) * nb);
                u.m.copy_from_slice(&m[u.l].w[ws.clone()]);
                u.mb.copy_from_slice(&m[u.l].b[bs.clone()]);
                u.v.copy_from_slice(&v[u.l].w[ws]);
                u.vb.copy_from_slice(&v[u.l].b[bs]);
            }
        }
        // One rayon task per channel, its levels in order (see train_channel).
        let n_levels = model_levels.max(1);
        units.sort_by_key(|u| (u.c, u.l));
        let mut maps: Vec<ChannelMaps> = (0..units.len() / n_levels)
            .map(|_| ChannelMaps::default())
            .collect();
        let wd = params.weight_decay as f32;
        for iter in first..params.iterations {
            if crate::cancel::cancelled() {
                return Err(crate::error::DynamicsError::Cancelled);
            }
            for b in batch.iter_mut() {
                *b = split.train[rng.random_range(0..split.train.len())];
            }
            let lr = params.lr_at(iter);
            let t = (iter + 1).min(i32::MAX as usize) as i32;
            let log = iter % 100 == 0 || iter + 1 == params.iterations;
            units
                .par_chunks_mut(n_levels)
                .zip(maps.par_iter_mut())
                .for_each(|(us, mp)| train_channel(us, mp, data, &batch, wd, t, lr, params, log));
            if log {
                let mut losses: Vec<(usize, usize, f64)> =
                    units.iter().map(|u| (u.l, u.c, u.loss)).collect();
                losses.sort_by_key(|x| (x.0, x.1));
                let loss: f64 = losses.iter().map(|x| x.2).sum();
                if !loss.is_finite() {
                    return Err(invalid(
                        "training",
                        format!("loss became {loss} at iteration {iter} (learning rate too high?)"),
                    ));
                }
                history.push((iter, loss));
                bar.set_message(format!("{loss:.4}"));
            }
            bar.inc(1);
            let done = iter + 1;
            if ckpt.every > 0 && done % ckpt.every == 0 && done < params.iterations {
                if let Some(save) = ckpt.save.as_mut() {
                    save(&snapshot(&units, &shapes, done, &rng, &history))?;
                }
            }
        }
    }
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    let final_train_loss = mean_loss(model, data, &split.train, false)?;
    let (val_loss, val_baseline_loss) = if split.val.is_empty() {
        (None, None)
    } else {
        (
            Some(mean_loss(model, data, &split.val, false)?),
            Some(mean_loss(model, data, &split.val, true)?),
        )
    };
    Ok(TrainReport {
        final_train_loss,
        val_loss,
        val_baseline_loss,
        iterations: params.iterations,
        seconds,
        history,
    })
}

/// A data set as training sees it: its transitions over standardized raw frames, the
/// train/validation split by trajectory, and the standardizer.
pub struct DatasetTransitions {
    /// The features' kind ("pixels" when the data set has no precomputed features).
    pub kind: String,
    pub data: TransitionSet,
    pub split: Split,
    pub standardizer: Standardizer,
}

/// The transitions [`train_from_dataset`] trains on, with `params`' levels and split (the
/// same trajectories held out for the same `params.seed` and `val_fraction`). With
/// `standardizer` None one is fitted on the training trajectories (what training does); pass
/// a trained model's to score it on the very frames it was validated on.
pub fn dataset_transitions(
    ds: &DynamicsDataset,
    params: &TrainParams,
    standardizer: Option<Standardizer>,
) -> Result<DatasetTransitions> {
    ds.check()?;
    params.check()?;
    let n_frames = ds.n_traj * (ds.horizon + 1);
    // The data set's raw features (shared, not copied), or pixel features of its images.
    let (kind, feats) = match &ds.features {
        Some(f) => (f.kind.clone(), f.clone()),
        None => {
            let maps = (0..n_frames)
                .into_par_iter()
                .map(|i| {
                    pixel_features(
                        ds.image(i / (ds.horizon + 1), i % (ds.horizon + 1)),
                        ds.width,
                        ds.height,
                    )
                })
                .collect::<Result<Vec<_>>>()?;
            let data = maps.into_iter().flat_map(|m| m.data).collect();
            (
                "pixels".to_string(),
                DatasetFeatures {
                    kind: "pixels".into(),
                    channels: 3,
                    height: crate::features::FEATURE_SIZE,
                    width: crate::features::FEATURE_SIZE,
                    data: FeatureData::from_f32(data, FeatureDtype::F32),
                },
            )
        }
    };
    let ids: Vec<usize> = (0..ds.n_traj).collect();
    let val = val_trajectories(&ids, params.val_fraction, params.seed);
    // Statistics over the training trajectories only, one frame at a time (or the model's).
    let standardizer = match standardizer {
        Some(s) => {
            s.check()?;
            if s.channels() != feats.channels {
                return Err(shape_err(
                    "standardizer channels for this data set",
                    feats.channels,
                    s.channels(),
                ));
            }
            s
        }
        None => Standardizer::fit(
            (0..n_frames)
                .filter(|i| !val.contains(&(i / (ds.horizon + 1))))
                .map(|i| feats.frame(i)),
        )?,
    };
    let mut transitions = Vec::with_capacity(ds.n_traj * ds.horizon);
    for n in 0..ds.n_traj {
        for t in 0..ds.horizon {
            let from = n * (ds.horizon + 1) + t;
            transitions.push(Transition {
                from,
                to: from + 1,
                u: ds.action(n, t),
                trajectory: n,
            });
        }
    }
    let raw = RawFrames {
        data: feats.data,
        channels: feats.channels,
        height: feats.height,
        width: feats.width,
        levels: params.levels,
        standardizer: standardizer.clone(),
    };
    let data = TransitionSet::from_raw(raw, transitions)?;
    let split = data.split_by_trajectory(params.val_fraction, params.seed)?;
    Ok(DatasetTransitions {
        kind,
        data,
        split,
        standardizer,
    })
}

/// One call from a data set to a trained model: features of every frame (the data set's
/// precomputed features, or pixel features of its images), a standardizer fitted on the
/// training trajectories only, pyramids of `params.levels` levels, a train/validation split
/// by trajectory, Glorot initialisation and Adam. The model is ready to save.
pub fn train_from_dataset(
    ds: &DynamicsDataset,
    params: &TrainParams,
    variant: Variant,
    n_f: usize,
) -> Result<(ModelFile, TrainReport)> {
    train_from_dataset_checkpointed(ds, params, variant, n_f, TrainCheckpoints::none())
}

/// [`train_from_dataset`] with [`train_checkpointed`]'s resume and checkpoint hook (the
/// checkpoint holds the weights, so resuming skips nothing but the Adam iterations done).
pub fn train_from_dataset_checkpointed(
    ds: &DynamicsDataset,
    params: &TrainParams,
    variant: Variant,
    n_f: usize,
    ckpt: TrainCheckpoints<'_>,
) -> Result<(ModelFile, TrainReport)> {
    let DatasetTransitions {
        kind,
        data,
        split,
        standardizer,
    } = dataset_transitions(ds, params, None)?;
    let (channels, sizes) = (data.frames.channels(), data.frames.level_sizes());
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed.wrapping_add(0x1417));
    let mut dynamics = BilinearDynamics::glorot(channels, &sizes, variant, n_f, &mut rng)?;
    let report = train_checkpointed(&mut dynamics, &data, &split, params, ckpt)?;
    Ok((
        ModelFile {
            feature_kind: kind,
            dynamics,
            standardizer: Some(standardizer),
        },
        report,
    ))
}

/// Number of parameters of one (channel, level) unit (for reporting).
pub fn unit_params(model: &BilinearDynamics, l: usize) -> usize {
    let g = model.geom(l);
    g.w_len() + g.b_len()
}

const _: () = assert!(N_TERMS == ACTION_DIM + 1);

#[cfg(test)]
mod tests {
    use super::*;

    fn random_set(
        rng: &mut ChaCha8Rng,
        c: usize,
        sizes: &[(usize, usize)],
        n_traj: usize,
        t_len: usize,
    ) -> TransitionSet {
        let trajs = (0..n_traj)
            .map(|_| {
                let fs = (0..=t_len)
                    .map(|_| {
                        let levels = sizes
                            .iter()
                            .map(|&(h, w)| {
                                FeatureMaps::new(
                                    c,
                                    h,
                                    w,
                                    (0..c * h * w)
                                        .map(|_| rng.random_range(-1.0f32..1.0))
                                        .collect(),
                                )
                                .unwrap()
                            })
                            .collect();
                        FeaturePyramid::from_levels(levels).unwrap()
                    })
                    .collect();
                let us = (0..t_len)
                    .map(|_| std::array::from_fn(|_| rng.random_range(-1.0f32..1.0)))
                    .collect();
                (fs, us)
            })
            .collect();
        TransitionSet::from_trajectories(trajs).unwrap()
    }

    /// Loss evaluated in f64 straight from predict(): an independent check of the training loss.
    fn loss_f64(m: &BilinearDynamics, data: &TransitionSet, batch: &[usize], wd: f64) -> f64 {
        let mut s = 0.0;
        for &i in batch {
            let t = &data.transitions[i];
            let p = m
                .predict(&data.frames.pyramid(t.from).unwrap(), &t.u)
                .unwrap();
            for (a, b) in p
                .levels
                .iter()
                .zip(&data.frames.pyramid(t.to).unwrap().levels)
            {
                s += a
                    .data
                    .iter()
                    .zip(&b.data)
                    .map(|(x, y)| ((x - y) as f64).powi(2))
                    .sum::<f64>();
            }
        }
        let w2: f64 = m
            .levels
            .iter()
            .flat_map(|l| l.w.iter())
            .map(|&w| (w as f64).powi(2))
            .sum();
        0.5 * s / batch.len() as f64 + 0.5 * wd * w2
    }

    #[test]
    fn gradient_matches_finite_differences_for_every_parameter_kind() {
        let mut rng = ChaCha8Rng::seed_from_u64(20);
        // 8x8 takes the specialised (SIMD) locally connected kernels, 4x4 the generic ones.
        let sizes = [(8, 8), (4, 4)];
        for (v, nf) in [(Variant::LocallyConnected, 3), (Variant::FullyConnected, 0)] {
            let data = random_set(&mut rng, 2, &sizes, 2, 3);
            let mut m = BilinearDynamics::glorot(2, &sizes, v, nf, &mut rng).unwrap();
            for l in &mut m.levels {
                for b in &mut l.b {
                    *b = rng.random_range(-0.3..0.3);
                }
            }
            let batch = [0usize, 3, 5, 3];
            let wd = 0.05;
            let (loss, grad) = loss_and_gradient(&m, &data, &batch, wd).unwrap();
            let l64 = loss_f64(&m, &data, &batch, wd);
            assert!((loss - l64).abs() < 1e-4 * l64, "loss {loss} vs {l64}");
            // Central differences are exact for a loss quadratic in each parameter; a large
            // step keeps f32 rounding negligible.
            let h = 0.25f32;
            let mut checked = 0;
            for l in 0..sizes.len() {
                let hw = sizes[l].0 * sizes[l].1;
                for c in 0..2 {
                    for t in 0..N_TERMS {
                        // biases of term t (t = 0: B_0, t = j + 1: B_j) at a corner and the centre
                        for p in [0, hw / 2] {
                            let bi = m.b_index(l, c, t, p);
                            let fd = fd_at(&m, &data, &batch, wd, h, |mm| &mut mm.levels[l].b[bi]);
                            let an = grad.levels[l].b[bi] as f64;
                            assert!(
                                (fd - an).abs() < 2e-3 * (1.0 + an.abs()),
                                "{v:?} B l{l} c{c} t{t} p{p}: fd {fd} an {an}"
                            );
                            checked += 1;
                        }
                        // weights of term t (W_0 or W_j)
                        let wis: Vec<usize> = match v {
                            Variant::LocallyConnected => {
                                let (hh, ww) = sizes[l];
                                vec![
                                    m.lc_w_index(l, c, t, hh / 2, ww / 2, 0, 2),
                                    m.lc_w_index(l, c, t, 0, 0, 1, 1),
                                ]
                            }
                            Variant::FullyConnected => vec![
                                m.fc_w_index(l, c, t, 1, hw - 1),
                                m.fc_w_index(l, c, t, hw / 2, 0),
                            ],
                        };
                        for wi in wis {
                            let fd = fd_at(&m, &data, &batch, wd, h, |mm| &mut mm.levels[l].w[wi]);
                            let an = grad.levels[l].w[wi] as f64;
                            assert!(
                                (fd - an).abs() < 2e-3 * (1.0 + an.abs()),
                                "{v:?} W l{l} c{c} t{t}: fd {fd} an {an}"
                            );
                            checked += 1;
                        }
                    }
                }
            }
            assert_eq!(checked, sizes.len() * 2 * N_TERMS * 4);
        }
    }

    fn fd_at(
        m: &BilinearDynamics,
        data: &TransitionSet,
        batch: &[usize],
        wd: f64,
        h: f32,
        at: impl Fn(&mut BilinearDynamics) -> &mut f32,
    ) -> f64 {
        let mut mp = m.clone();
        *at(&mut mp) += h;
        let mut mm = m.clone();
        *at(&mut mm) -= h;
        let (lp, lm) = (
            loss_f64(&mp, data, batch, wd),
            loss_f64(&mm, data, batch, wd),
        );
        (lp - lm) / (2.0 * h as f64)
    }

    #[test]
    fn training_recovers_a_known_bilinear_model() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let sizes = [(8, 8), (4, 4)];
        let mut truth =
            BilinearDynamics::glorot(1, &sizes, Variant::LocallyConnected, 3, &mut rng).unwrap();
        for l in &mut truth.levels {
            for w in &mut l.w {
                *w *= 0.3;
            }
            for b in &mut l.b {
                *b = rng.random_range(-0.2..0.2);
            }
        }
        // Independent (y, u, y') pairs: random features, y' from the true model.
        let mut frames = Vec::new();
        let mut transitions = Vec::new();
        // 6 x 30 pairs: enough equations (>= 144 x 64) to pin down the 3,200 parameters per unit.
        for n in 0..6 {
            for _ in 0..30 {
                let levels = sizes
                    .iter()
                    .map(|&(h, w)| {
                        FeatureMaps::new(
                            1,
                            h,
                            w,
                            (0..h * w).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                        )
                        .unwrap()
                    })
                    .collect();
                let y = FeaturePyramid::from_levels(levels).unwrap();
                let u: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
                let base = frames.len();
                frames.push(truth.predict(&y, &u).unwrap());
                frames.push(y);
                transitions.push(Transition {
                    from: base + 1,
                    to: base,
                    u,
                    trajectory: n,
                });
            }
        }
        let data = TransitionSet::new(frames, transitions).unwrap();
        let split = data.split_by_trajectory(0.2, 1).unwrap();
        assert!(!split.val.is_empty() && !split.train.is_empty());
        let params = TrainParams {
            iterations: 3000,
            batch_size: 32,
            learning_rate: 1e-2,
            lr_decay: 0.8,
            lr_decay_every: 500,
            weight_decay: 0.0,
            quiet: true,
            ..TrainParams::default()
        };
        let mut model =
            BilinearDynamics::glorot(1, &sizes, Variant::LocallyConnected, 3, &mut rng).unwrap();
        let report = train(&mut model, &data, &split, &params).unwrap();
        let base = report.val_baseline_loss.unwrap();
        let val = report.val_loss.unwrap();
        assert!(
            report.final_train_loss < 1e-3 * base,
            "train {} vs baseline {base}",
            report.final_train_loss
        );
        assert!(val < 1e-3 * base, "val {val} vs baseline {base}");
        // The weights that matter (those inside the image) match the truth.
        let (mut err, mut norm) = (0.0f64, 0.0f64);
        for (l, &(h, w)) in sizes.iter().enumerate() {
            for t in 0..N_TERMS {
                for row in 1..h - 1 {
                    for x in 1..w - 1 {
                        for dy in 0..3 {
                            for dx in 0..3 {
                                let i = model.lc_w_index(l, 0, t, row, x, dy, dx);
                                err +=
                                    ((model.levels[l].w[i] - truth.levels[l].w[i]) as f64).powi(2);
                                norm += (truth.levels[l].w[i] as f64).powi(2);
                            }
                        }
                    }
                }
            }
        }
        assert!(err < 1e-3 * norm, "relative weight error {}", err / norm);
    }

    #[test]
    fn training_recovers_a_known_fully_connected_model() {
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        let sizes = [(4, 4), (2, 2)];
        let mut truth =
            BilinearDynamics::glorot(2, &sizes, Variant::FullyConnected, 0, &mut rng).unwrap();
        for l in &mut truth.levels {
            for w in &mut l.w {
                *w *= 0.3;
            }
            for b in &mut l.b {
                *b = rng.random_range(-0.2..0.2);
            }
        }
        let (mut frames, mut transitions) = (Vec::new(), Vec::new());
        // 200 pairs x 16 values: more equations than the 1,360 parameters of a 4x4 unit.
        for n in 0..5 {
            for _ in 0..40 {
                let levels = sizes
                    .iter()
                    .map(|&(h, w)| {
                        FeatureMaps::new(
                            2,
                            h,
                            w,
                            (0..2 * h * w)
                                .map(|_| rng.random_range(-1.0f32..1.0))
                                .collect(),
                        )
                        .unwrap()
                    })
                    .collect();
                let y = FeaturePyramid::from_levels(levels).unwrap();
                let u: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
                let base = frames.len();
                frames.push(truth.predict(&y, &u).unwrap());
                frames.push(y);
                transitions.push(Transition {
                    from: base + 1,
                    to: base,
                    u,
                    trajectory: n,
                });
            }
        }
        let data = TransitionSet::new(frames, transitions).unwrap();
        let split = data.split_by_trajectory(0.2, 3).unwrap();
        let params = TrainParams {
            iterations: 3000,
            batch_size: 32,
            learning_rate: 1e-2,
            lr_decay: 0.8,
            lr_decay_every: 500,
            weight_decay: 0.0,
            quiet: true,
            ..TrainParams::default()
        };
        let mut model =
            BilinearDynamics::glorot(2, &sizes, Variant::FullyConnected, 0, &mut rng).unwrap();
        let report = train(&mut model, &data, &split, &params).unwrap();
        let (val, base) = (report.val_loss.unwrap(), report.val_baseline_loss.unwrap());
        assert!(val < 1e-3 * base, "val {val} vs baseline {base}");
        let err: f64 = model
            .levels
            .iter()
            .zip(&truth.levels)
            .flat_map(|(a, b)| a.w.iter().zip(&b.w))
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum();
        let norm: f64 = truth
            .levels
            .iter()
            .flat_map(|l| l.w.iter())
            .map(|&w| (w as f64).powi(2))
            .sum();
        assert!(err < 1e-3 * norm, "relative weight error {}", err / norm);
    }

    #[test]
    fn training_is_reproducible_and_rejects_bad_input() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let sizes = [(4, 4), (2, 2)];
        let data = random_set(&mut rng, 2, &sizes, 3, 4);
        let split = data.split_by_trajectory(0.34, 0).unwrap();
        assert_eq!(split.train.len() + split.val.len(), 12);
        assert_eq!(split.val.len() % 4, 0, "whole trajectories only");
        let params = TrainParams {
            iterations: 20,
            quiet: true,
            ..TrainParams::default()
        };
        let init =
            BilinearDynamics::glorot(2, &sizes, Variant::LocallyConnected, 3, &mut rng).unwrap();
        let (mut a, mut b) = (init.clone(), init.clone());
        let ra = train(&mut a, &data, &split, &params).unwrap();
        let rb = train(&mut b, &data, &split, &params).unwrap();
        assert_eq!(a, b);
        assert_eq!(ra.history, rb.history);
        assert_ne!(a, init);
        let bad = TrainParams {
            learning_rate: f64::NAN,
            ..params.clone()
        };
        assert!(train(&mut a, &data, &split, &bad).is_err());
        let wrong = BilinearDynamics::zeros(3, &sizes, Variant::LocallyConnected, 3).unwrap();
        assert!(train(&mut wrong.clone(), &data, &split, &params).is_err());
        let oob = Split {
            train: vec![99],
            val: vec![],
        };
        assert!(train(&mut a, &data, &oob, &params).is_err());
        assert!((params.lr_at(2500) - 1e-3 * 0.81).abs() < 1e-12);
    }

    #[test]
    fn resuming_from_any_checkpoint_ends_bitwise_where_an_uninterrupted_run_does() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let sizes = [(4, 4), (2, 2), (1, 1)];
        let data = random_set(&mut rng, 2, &sizes, 4, 5);
        let split = data.split_by_trajectory(0.25, 0).unwrap();
        // Decay steps inside the run, history entries on both sides of the checkpoints.
        let params = TrainParams {
            iterations: 230,
            lr_decay_every: 50,
            batch_size: 5,
            quiet: true,
            ..TrainParams::default()
        };
        for (variant, n_f) in [(Variant::LocallyConnected, 3), (Variant::FullyConnected, 0)] {
            let init = BilinearDynamics::glorot(2, &sizes, variant, n_f, &mut rng).unwrap();
            let mut whole = init.clone();
            let full = train(&mut whole, &data, &split, &params).unwrap();
            // Record every checkpoint of one run (it must not change the run itself).
            let mut saved = Vec::new();
            let mut save = |c: &TrainCheckpoint| {
                saved.push(c.clone());
                Ok(())
            };
            let mut m = init.clone();
            let ckpt = TrainCheckpoints {
                resume: None,
                every: 70,
                save: Some(&mut save),
            };
            let r = train_checkpointed(&mut m, &data, &split, &params, ckpt).unwrap();
            assert_eq!(m, whole, "{variant:?}: checkpointing changed the run");
            assert_eq!(r.history, full.history);
            assert_eq!(
                saved.iter().map(|c| c.iteration).collect::<Vec<_>>(),
                [70, 140, 210]
            );
            for cp in saved {
                let k = cp.iteration;
                // Resume into a model that holds other weights: the checkpoint replaces them.
                let mut resumed =
                    BilinearDynamics::glorot(2, &sizes, variant, n_f, &mut rng).unwrap();
                let ckpt = TrainCheckpoints {
                    resume: Some(cp),
                    every: 0,
                    save: None,
                };
                let rr = train_checkpointed(&mut resumed, &data, &split, &params, ckpt).unwrap();
                assert_eq!(resumed, whole, "{variant:?}: resumed at {k}");
                assert_eq!(rr.history, full.history, "{variant:?}: resumed at {k}");
                assert_eq!(
                    rr.final_train_loss.to_bits(),
                    full.final_train_loss.to_bits()
                );
            }
        }
        // A checkpoint of another layout, or past the end, is refused.
        let init =
            BilinearDynamics::glorot(2, &sizes, Variant::LocallyConnected, 3, &mut rng).unwrap();
        let mut saved = None;
        let mut save = |c: &TrainCheckpoint| {
            saved.get_or_insert_with(|| c.clone());
            Ok(())
        };
        let ckpt = TrainCheckpoints {
            resume: None,
            every: 10,
            save: Some(&mut save),
        };
        train_checkpointed(&mut init.clone(), &data, &split, &params, ckpt).unwrap();
        let cp = saved.unwrap();
        let mut wrong = cp.clone();
        wrong.adam_v[1].b.pop();
        let mut late = cp.clone();
        late.iteration = params.iterations + 1;
        let other =
            BilinearDynamics::glorot(2, &sizes, Variant::LocallyConnected, 1, &mut rng).unwrap();
        for (bad, model) in [(wrong, &init), (late, &init), (cp, &other)] {
            let ckpt = TrainCheckpoints {
                resume: Some(bad),
                every: 0,
                save: None,
            };
            assert!(train_checkpointed(&mut model.clone(), &data, &split, &params, ckpt).is_err());
        }
    }

    /// Images of a smooth periodic pattern that translates by 4 u_0, 4 u_1 pixels per step
    /// (one pixel of the 32x32 map): the dynamics a locally connected model can represent.
    fn translating_dataset(rng: &mut ChaCha8Rng, n_traj: usize, horizon: usize) -> DynamicsDataset {
        let (h, w) = (128usize, 128usize);
        let mut images = Vec::with_capacity(n_traj * (horizon + 1) * h * w * 3);
        let mut actions = Vec::new();
        let tau = std::f64::consts::TAU;
        for _ in 0..n_traj {
            let ph: [f64; 6] = std::array::from_fn(|_| rng.random_range(0.0..tau));
            let (mut ox, mut oy) = (0.0f64, 0.0f64);
            for t in 0..=horizon {
                for y in 0..h {
                    for x in 0..w {
                        let (xf, yf) = (x as f64 + ox, y as f64 + oy);
                        for c in 0..3 {
                            let v = 128.0
                                + 55.0 * (tau * xf / (48.0 + 8.0 * c as f64) + ph[c]).sin()
                                + 55.0 * (tau * yf / (40.0 + 12.0 * c as f64) + ph[3 + c]).sin();
                            images.push(v.round().clamp(0.0, 255.0) as u8);
                        }
                    }
                }
                if t < horizon {
                    let u: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
                    ox += 4.0 * u[0] as f64;
                    oy += 4.0 * u[1] as f64;
                    actions.extend(u);
                }
            }
        }
        DynamicsDataset {
            n_traj,
            horizon,
            height: h,
            width: w,
            images,
            actions,
            car_models: vec![0; n_traj],
            features: None,
            metadata: Default::default(),
        }
    }

    #[test]
    fn pixel_model_learns_translating_images() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let ds = translating_dataset(&mut rng, 6, 15);
        let params = TrainParams {
            iterations: 300,
            batch_size: 16,
            learning_rate: 1e-2,
            lr_decay_every: 100,
            val_fraction: 0.34,
            quiet: true,
            ..TrainParams::default()
        };
        let (file, report) =
            train_from_dataset(&ds, &params, Variant::LocallyConnected, 5).unwrap();
        assert_eq!(file.feature_kind, "pixels");
        assert_eq!(
            file.dynamics.level_sizes(),
            vec![(32, 32), (16, 16), (8, 8)]
        );
        let (val, base) = (report.val_loss.unwrap(), report.val_baseline_loss.unwrap());
        eprintln!(
            "translating images: val {val:.4}, no-change baseline {base:.4}, train {:.4}",
            report.final_train_loss
        );
        assert!(
            val < 0.5 * base,
            "validation loss {val} not clearly below the no-change baseline {base}"
        );
        // The standardizer was fitted on training trajectories: means near the pattern's 128.
        let s = file.standardizer.as_ref().unwrap();
        assert!(
            s.mean.iter().all(|&m| (m - 128.0).abs() < 20.0),
            "{:?}",
            s.mean
        );
    }

    /// A small data set with smooth random raw "deep" features (8 channels, values ~0..6 like
    /// ReLU6 activations) whose maps shift with the action, so a model can learn something.
    fn feature_dataset(dtype: FeatureDtype) -> DynamicsDataset {
        feature_dataset_at(dtype, 32)
    }

    /// Smooth moving 8-channel maps of `base` x `base` (the pyramid's base).
    fn feature_dataset_at(dtype: FeatureDtype, base: usize) -> DynamicsDataset {
        let mut rng = ChaCha8Rng::seed_from_u64(77);
        let (n, t, c) = (6, 8, 8);
        let mut data = Vec::with_capacity(n * (t + 1) * c * base * base);
        let mut actions = Vec::new();
        for _ in 0..n {
            let (mut ox, mut oy) = (rng.random_range(0.0..6.0f32), rng.random_range(0.0..6.0f32));
            for k in 0..=t {
                for ch in 0..c {
                    for y in 0..base {
                        for x in 0..base {
                            let v = 3.0
                                + 2.5
                                    * ((x as f32 + ox) * 0.3 + ch as f32).sin()
                                    * ((y as f32 + oy) * 0.2).cos();
                            data.push(v + rng.random_range(-0.05..0.05));
                        }
                    }
                }
                if k < t {
                    let u: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                    ox += 0.8 * u[1];
                    oy += 0.8 * u[2];
                    actions.extend_from_slice(&u);
                }
            }
        }
        DynamicsDataset {
            n_traj: n,
            horizon: t,
            height: 32,
            width: 32,
            images: vec![0; n * (t + 1) * 32 * 32 * 3],
            actions,
            car_models: vec![0; n],
            features: Some(DatasetFeatures {
                kind: "test:deep".into(),
                channels: c,
                height: base,
                width: base,
                data: FeatureData::from_f32(data, dtype),
            }),
            metadata: Default::default(),
        }
    }

    fn small_params() -> TrainParams {
        TrainParams {
            iterations: 400,
            batch_size: 8,
            learning_rate: 3e-3,
            val_fraction: 0.34,
            quiet: true,
            ..TrainParams::default()
        }
    }

    #[test]
    fn raw_frames_pooled_on_the_fly_equal_stored_pyramids_bitwise() {
        // Base 16's 4x4 level has no fused kernel: it steps inside the shared pooling too.
        for base in [32, 16] {
            raw_frames_equal_stored_pyramids_at(base);
        }
    }

    fn raw_frames_equal_stored_pyramids_at(base: usize) {
        let ds = feature_dataset_at(FeatureDtype::F32, base);
        let p = small_params();
        let (file, report) = train_from_dataset(&ds, &p, Variant::LocallyConnected, 3).unwrap();
        // The same training on explicitly built pyramids (the pre-FrameStore path).
        let std = file.standardizer.clone().unwrap();
        let trajs = (0..ds.n_traj)
            .map(|n| {
                let fs = (0..=ds.horizon)
                    .map(|t| {
                        FeaturePyramid::build(&ds.feature_maps(n, t).unwrap(), &std, p.levels)
                            .unwrap()
                    })
                    .collect();
                (fs, (0..ds.horizon).map(|t| ds.action(n, t)).collect())
            })
            .collect();
        let data = TransitionSet::from_trajectories(trajs).unwrap();
        let split = data.split_by_trajectory(p.val_fraction, p.seed).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(p.seed.wrapping_add(0x1417));
        let mut m = BilinearDynamics::glorot(
            8,
            &data.frames.level_sizes(),
            Variant::LocallyConnected,
            3,
            &mut rng,
        )
        .unwrap();
        let r2 = train(&mut m, &data, &split, &p).unwrap();
        assert_eq!(
            m, file.dynamics,
            "weights differ between raw and pyramid frames at base {base}"
        );
        assert_eq!(
            report.val_loss.map(f64::to_bits),
            r2.val_loss.map(f64::to_bits)
        );
        // The store's materialized pyramid is FeaturePyramid::build's.
        let raw = TransitionSet::from_raw(
            RawFrames {
                data: ds.features.as_ref().unwrap().data.clone(),
                channels: 8,
                height: base,
                width: base,
                levels: 3,
                standardizer: std.clone(),
            },
            Vec::new(),
        )
        .unwrap();
        assert_eq!(
            raw.frames.pyramid(5).unwrap(),
            data.frames.pyramid(5).unwrap()
        );
    }

    #[test]
    fn f16_features_round_trip_and_train_a_model_close_to_f32() {
        let d32 = feature_dataset(FeatureDtype::F32);
        let d16 = feature_dataset(FeatureDtype::F16);
        let (f32s, f16s) = (
            d32.features.as_ref().unwrap().data.to_f32_vec(),
            d16.features.as_ref().unwrap().data.to_f32_vec(),
        );
        // Round to nearest: relative error at most 2^-11 (values here are far from subnormal).
        for (a, b) in f32s.iter().zip(&f16s) {
            assert!(
                (a - b).abs() <= a.abs() * (2f32).powi(-11) + 1e-7,
                "{a} vs {b}"
            );
        }
        // On disk too.
        let dir = std::env::temp_dir().join(format!("vs-dyn-f16-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ds.safetensors");
        d16.save(&path).unwrap();
        let back = DynamicsDataset::load(&path).unwrap();
        assert_eq!(back, d16);
        assert_eq!(
            back.features.as_ref().unwrap().data.dtype(),
            FeatureDtype::F16
        );
        std::fs::remove_dir_all(&dir).ok();
        // Models trained on each: validation losses within 1% and weights within 2% of
        // their scale (the f16 rounding is ~5e-4 relative, far below the data's noise).
        let p = small_params();
        let (m32, r32) = train_from_dataset(&d32, &p, Variant::LocallyConnected, 3).unwrap();
        let (m16, r16) = train_from_dataset(&d16, &p, Variant::LocallyConnected, 3).unwrap();
        let (v32, v16) = (r32.val_loss.unwrap(), r16.val_loss.unwrap());
        assert!(
            (v32 - v16).abs() <= 0.01 * v32,
            "val loss f32 {v32} vs f16 {v16}"
        );
        assert!(
            v32 < 0.9 * r32.val_baseline_loss.unwrap(),
            "the model must learn something"
        );
        let (w32, w16) = (&m32.dynamics.levels[0].w, &m16.dynamics.levels[0].w);
        let scale = w32.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = w32
            .iter()
            .zip(w16)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst <= 0.02 * scale,
            "max weight difference {worst} (scale {scale})"
        );
    }

    /// FNV-1a over the bits of everything a training run produces.
    fn fnv(h: &mut u64, bits: u64, bytes: usize) {
        for k in 0..bytes {
            *h ^= (bits >> (8 * k)) & 0xff;
            *h = h.wrapping_mul(0x100_0000_01b3);
        }
    }

    fn hash_levels(h: &mut u64, levels: &[LevelModel]) {
        for l in levels {
            for &x in l.w.iter().chain(&l.b) {
                fnv(h, x.to_bits() as u64, 4);
            }
        }
    }

    /// Hash of a short LC training run (weights, Adam moments at a checkpoint, loss history;
    /// the final train / validation losses are checked against [`reference_mean_loss`]),
    /// on raw f16 frames pooled on the fly (batch 32, n_f = 5, levels 32/16/8) and on explicit
    /// pyramids (odd batch, n_f = 3, levels 48, 24 and 12 wide: the last without a fast kernel).
    fn lc_training_hashes() -> [u64; 2] {
        let mut hashes = [0u64; 2];
        let mut rng = ChaCha8Rng::seed_from_u64(4242);
        // Raw f16 frames, as deep features are trained.
        let (c, frames) = (4, 24);
        let values = (0..frames * c * 1024)
            .map(|_| rng.random_range(0.0f32..6.0))
            .collect();
        let raw = RawFrames {
            data: FeatureData::from_f32(values, FeatureDtype::F16),
            channels: c,
            height: 32,
            width: 32,
            levels: 3,
            standardizer: Standardizer {
                mean: vec![3.0; c],
                std: vec![1.7; c],
            },
        };
        let transitions = (0..frames - 1)
            .map(|i| Transition {
                from: i,
                to: i + 1,
                u: std::array::from_fn(|_| rng.random_range(-1.0f32..1.0)),
                trajectory: i / 6,
            })
            .collect();
        let raw_set = TransitionSet::from_raw(raw, transitions).unwrap();
        let pyr_set = random_set(&mut rng, 3, &[(8, 48), (4, 24), (2, 12)], 3, 5);
        // (data, level sizes, n_f, batch size, iterations)
        type Run<'a> = (&'a TransitionSet, &'a [(usize, usize)], usize, usize, usize);
        let runs: [Run; 2] = [
            (&raw_set, &[(32, 32), (16, 16), (8, 8)], 5, 32, 12),
            (&pyr_set, &[(8, 48), (4, 24), (2, 12)], 3, 7, 103),
        ];
        for (r, (set, sizes, nf, batch_size, iterations)) in runs.into_iter().enumerate() {
            let mut h = 0xcbf2_9ce4_8422_2325u64;
            let channels = set.frames.channels();
            let mut m =
                BilinearDynamics::glorot(channels, sizes, Variant::LocallyConnected, nf, &mut rng)
                    .unwrap();
            let split = Split {
                train: (0..set.transitions.len()).collect(),
                val: vec![0, 1],
            };
            let params = TrainParams {
                iterations,
                batch_size,
                learning_rate: 3e-3,
                quiet: true,
                ..TrainParams::default()
            };
            let mut snaps = Vec::new();
            let mut save = |cp: &TrainCheckpoint| {
                snaps.push(cp.clone());
                Ok(())
            };
            let ck = TrainCheckpoints {
                resume: None,
                every: iterations - 2,
                save: Some(&mut save),
            };
            let report = train_checkpointed(&mut m, set, &split, &params, ck).unwrap();
            assert_eq!(snaps.len(), 1);
            hash_levels(&mut h, &m.levels);
            for cp in &snaps {
                hash_levels(&mut h, &cp.weights);
                hash_levels(&mut h, &cp.adam_m);
                hash_levels(&mut h, &cp.adam_v);
            }
            for &(i, l) in &report.history {
                fnv(&mut h, i as u64, 8);
                fnv(&mut h, l.to_bits(), 8);
            }
            // The reported losses are sums taken in another order than the reference's f64
            // loop: checked against it to a relative 1e-5, not hashed.
            let ends = [
                (report.final_train_loss, &split.train, false),
                (report.val_loss.unwrap(), &split.val, false),
                (report.val_baseline_loss.unwrap(), &split.val, true),
            ];
            for (got, idx, baseline) in ends {
                let want = reference_mean_loss(&m, set, idx, baseline);
                assert!(
                    (got - want).abs() <= 1e-5 * want.abs(),
                    "loss {got} vs reference {want}"
                );
            }
            hashes[r] = h;
        }
        hashes
    }

    /// The mean data loss over `idx` as the plain f64 loop of the definition (the baseline
    /// scores y' = y), independent of the kernels [`mean_loss`] uses.
    fn reference_mean_loss(
        m: &BilinearDynamics,
        data: &TransitionSet,
        idx: &[usize],
        baseline: bool,
    ) -> f64 {
        if baseline {
            let mut s = 0.0f64;
            for &i in idx {
                let tr = &data.transitions[i];
                let (p, p1) = (
                    data.frames.pyramid(tr.from).unwrap(),
                    data.frames.pyramid(tr.to).unwrap(),
                );
                for (a, b) in p.levels.iter().zip(&p1.levels) {
                    for (&x, &y) in a.data.iter().zip(&b.data) {
                        s += ((x - y) as f64).powi(2);
                    }
                }
            }
            return 0.5 * s / idx.len() as f64;
        }
        loss_f64(m, data, idx, 0.0)
    }

    /// Training reproduces bitwise what the code that measured the README's tables computed
    /// (weights, Adam moments and loss history hashed; the reported losses have their own
    /// check). The first run has the shapes of every table before issue 21 (32/16/8 levels):
    /// its hash is the reference code's. The second has a level narrower than 8 columns
    /// (2x12), which since issue 21 trains with the narrow kernel (the batch on the lanes,
    /// other rounding than the scalar loop before it): its hash was recorded with the
    /// explicit AVX2 narrow kernel (each weight's gradient summed lane-wise, eight weights'
    /// lanes reduced together; the previous narrow kernel's was 0xb44e_471e_b925_4cca), with
    /// the first run's checked unchanged by the same change.
    /// The values belong to the AVX2 + FMA kernels, which every x86_64 machine this project
    /// trains on runs; other targets take the portable kernels and round differently.
    #[test]
    fn lc_training_is_bitwise_that_of_the_reference_code() {
        let h = lc_training_hashes();
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // The first value is also what the kernels before issue 21 give (checked then; their
            // second was 0xa6be_6b4a_1566_129b).
            assert_eq!(
                h[0], 0x4a3f_ed62_f586_274e,
                "tables' shapes: hash {:#018x}",
                h[0]
            );
            assert_eq!(
                h[1], 0xe7fd_c271_e12e_e56e,
                "narrow level: hash {:#018x}",
                h[1]
            );
        }
        let _ = h;
    }
}
