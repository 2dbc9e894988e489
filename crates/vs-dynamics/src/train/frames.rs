//! The frames training reads ([`FrameStore`]: stored pyramids or raw maps pooled on the fly),
//! the transitions between them, the train/validation split, and the one gather of a
//! mini-batch's maps ([`BatchMaps::gather`]).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::bilinear::BilinearDynamics;
use crate::dataset::FeatureData;
use crate::error::{invalid, shape_err, Result};
use crate::features::{FeatureMaps, FeaturePyramid, Standardizer};
use crate::servo::ACTION_DIM;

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
        self.trajectory_ids().len()
    }

    /// The distinct trajectory ids of the transitions, sorted.
    fn trajectory_ids(&self) -> Vec<usize> {
        let mut ids: Vec<usize> = self.transitions.iter().map(|t| t.trajectory).collect();
        ids.sort_unstable();
        ids.dedup();
        ids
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
        let val_ids = val_trajectories(&self.trajectory_ids(), val_fraction, seed);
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
pub(super) fn val_trajectories(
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

/// Per-sample scratch for the maps of a mini-batch's y and y' when frames are pooled on the
/// fly (sized on first use; stored pyramids are read in place).
#[derive(Default)]
pub(super) struct BatchMaps {
    /// Pooled levels of each sample's y (all levels up to the one read, finest first).
    pub(super) ys: Vec<Vec<f32>>,
    /// ... and of its y'.
    pub(super) y1s: Vec<Vec<f32>>,
}

/// A mini-batch as the kernels take it: the maps of one (channel, level) of every sample's y
/// and y', and the samples' actions.
pub(super) struct Batch<'a> {
    pub(super) ys: Vec<&'a [f32]>,
    pub(super) y1s: Vec<&'a [f32]>,
    pub(super) us: Vec<[f32; ACTION_DIM]>,
}

impl BatchMaps {
    /// The maps of channel `c`, level `l` of the transitions `batch` indexes (the scratch
    /// then also holds the finer levels of raw frames, as [`FrameStore::map`] pools them).
    pub(super) fn gather<'a>(
        &'a mut self,
        data: &'a TransitionSet,
        batch: &[usize],
        c: usize,
        l: usize,
    ) -> Batch<'a> {
        if self.ys.len() < batch.len() {
            self.ys.resize_with(batch.len(), Vec::new);
            self.y1s.resize_with(batch.len(), Vec::new);
        }
        let ys = batch
            .iter()
            .zip(self.ys.iter_mut())
            .map(|(&i, s)| data.frames.map(data.transitions[i].from, c, l, s))
            .collect();
        let y1s = batch
            .iter()
            .zip(self.y1s.iter_mut())
            .map(|(&i, s)| data.frames.map(data.transitions[i].to, c, l, s))
            .collect();
        let us = batch.iter().map(|&i| data.transitions[i].u).collect();
        Batch { ys, y1s, us }
    }
}
