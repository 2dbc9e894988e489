//! The optimizer: one Adam step of a unit, fused with the gradient pass where the kernel
//! exists ([`crate::bilinear::kernels::lc_train_batch_adam`], bitwise the separate passes)
//! and separate otherwise, and one training iteration of a channel's units.

use crate::bilinear::kernels::AdamStep;
use crate::bilinear::Variant;

use super::frames::{Batch, BatchMaps, FrameStore, TransitionSet};
use super::grad::{batch_loss, decay_norm};
use super::params::TrainParams;
use super::unit::Unit;

/// What one training iteration applies to every unit: Adam step `t` (1-based) with
/// learning rate `lr`, the weight decay, and whether the units' losses are wanted.
#[derive(Clone, Copy, Debug)]
pub(super) struct Step<'p> {
    pub(super) params: &'p TrainParams,
    pub(super) t: i32,
    pub(super) lr: f64,
    pub(super) weight_decay: f32,
    pub(super) with_loss: bool,
}

impl Step<'_> {
    /// Adam's constants of this step as f32, shared by the separate step (`weight_decay` 0:
    /// the gradient holds the decay) and the fused one.
    fn adam(&self, weight_decay: f32) -> AdamStep {
        let p = self.params;
        AdamStep {
            b1: p.beta1 as f32,
            b2: p.beta2 as f32,
            c1: 1.0 / (1.0 - p.beta1.powi(self.t)) as f32,
            c2: 1.0 / (1.0 - p.beta2.powi(self.t)) as f32,
            lr: self.lr as f32,
            eps: p.epsilon as f32,
            weight_decay,
        }
    }
}

impl Unit<'_> {
    /// One training iteration of this unit: the mini-batch loss and gradient, then Adam step
    /// `s.t` with learning rate `s.lr`. Fused into one pass over the parameters where the
    /// kernel exists (bitwise the separate passes); `self.loss` is set only when `s.with_loss`.
    pub(super) fn train_step(&mut self, data: &TransitionSet, batch: &[usize], s: &Step<'_>) {
        if !crate::bilinear::kernels::has_fused_adam_kernel(&self.g) {
            self.loss_and_grad(data, batch, s.weight_decay);
            self.adam(s);
            return;
        }
        let mut maps = std::mem::take(&mut self.maps);
        self.fused_step(&maps.gather(data, batch, self.c, self.l), s);
        self.maps = maps;
    }

    /// [`Self::train_step`] with the fused kernel, on the batch's maps of this unit's level.
    pub(super) fn fused_step(&mut self, b: &Batch<'_>, s: &Step<'_>) {
        // The decay term of the loss, from the weights before the step (as loss_and_grad).
        let decay = if s.with_loss {
            decay_norm(self.w, s.weight_decay)
        } else {
            0.0
        };
        let n = b.ys.len();
        let l2 = crate::bilinear::kernels::lc_train_batch_adam(
            &self.g,
            self.w,
            self.b,
            &b.ys,
            &b.y1s,
            &b.us,
            1.0 / n as f32,
            s.adam(s.weight_decay),
            (&mut self.m, &mut self.v),
            (&mut self.mb, &mut self.vb),
            &mut self.scratch,
        )
        .expect("the fused kernel exists for this unit");
        self.loss = if s.with_loss {
            batch_loss(l2, n, s.weight_decay, decay)
        } else {
            f64::NAN
        };
    }

    /// One separate Adam step (step `s.t`, learning rate `s.lr`) from the gradient.
    pub(super) fn adam(&mut self, s: &Step<'_>) {
        let a = s.adam(0.0);
        let (b1, b2, c1, c2, lr, eps) = (a.b1, a.b2, a.c1, a.c2, a.lr, a.eps);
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

/// One training iteration of one channel's units (all its levels, in level order). Raw frames
/// are standardized and pooled once per frame for all levels rather than once per level: the
/// maps are the very values [`FrameStore::map`] gives each level (so a level without the
/// fused kernel, on CPUs without AVX2 + FMA, steps bitwise as [`Unit::train_step`] would).
pub(super) fn train_channel(
    units: &mut [Unit<'_>],
    maps: &mut BatchMaps,
    data: &TransitionSet,
    batch: &[usize],
    s: &Step<'_>,
) {
    let shared = matches!(data.frames, FrameStore::Raw(_))
        && units
            .iter()
            .enumerate()
            .all(|(l, u)| u.l == l && u.g.variant == Variant::LocallyConnected);
    if !shared {
        for u in units.iter_mut() {
            u.train_step(data, batch, s);
        }
        return;
    }
    let (c, top) = (units[0].c, units.len() - 1);
    // Gathering the top level pools every level of each raw frame into its scratch.
    let mut us = maps.gather(data, batch, c, top).us;
    // Level l's map starts after those of levels 0..l in the pooled scratch.
    let mut start = 0;
    for u in units.iter_mut() {
        let n = u.g.h * u.g.w;
        fn level(v: &[Vec<f32>], range: std::ops::Range<usize>) -> Vec<&[f32]> {
            v.iter().map(|m| &m[range.clone()]).collect()
        }
        let b = Batch {
            ys: level(&maps.ys[..batch.len()], start..start + n),
            y1s: level(&maps.y1s[..batch.len()], start..start + n),
            us,
        };
        if crate::bilinear::kernels::has_fused_adam_kernel(&u.g) {
            u.fused_step(&b, s);
        } else {
            // CPUs without AVX2 + FMA: the gradient, then a separate Adam pass.
            u.lc_loss_and_grad(&b, s.weight_decay);
            u.adam(s);
        }
        us = b.us;
        start += n;
    }
}
