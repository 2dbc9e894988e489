//! The (channel, level) units training runs in parallel: each owns a disjoint slice of the
//! parameters, its gradient, its Adam state and its scratch; and the per-level parameter
//! layout the gradient and the checkpoints share.

use std::ops::Range;

use crate::bilinear::{BilinearDynamics, LevelGeom, LevelModel};

use super::frames::BatchMaps;

/// One (channel, level): its parameter slices, gradient, Adam state and scratch.
pub(super) struct Unit<'a> {
    pub(super) l: usize,
    pub(super) c: usize,
    pub(super) g: LevelGeom,
    pub(super) w: &'a mut [f32],
    pub(super) b: &'a mut [f32],
    pub(super) gw: Vec<f32>,
    pub(super) gb: Vec<f32>,
    pub(super) m: Vec<f32>,
    pub(super) v: Vec<f32>,
    pub(super) mb: Vec<f32>,
    pub(super) vb: Vec<f32>,
    pub(super) fc: FcScratch,
    /// Scratch for the maps of y and y' when frames are pooled on the fly.
    pub(super) sy: Vec<f32>,
    pub(super) sy1: Vec<f32>,
    /// ... one per batch sample for the batched kernel.
    pub(super) maps: BatchMaps,
    /// The batched kernels' padded maps and losses.
    pub(super) scratch: crate::bilinear::kernels::TrainScratch,
    pub(super) loss: f64,
}

/// Batch matrices of the fully connected variant (column-major, one column per sample),
/// sized on first use.
#[derive(Default)]
pub(super) struct FcScratch {
    /// Inputs y_b, HW x B.
    pub(super) y: Vec<f32>,
    /// Term maps W y_b (no bias), 5HW x B; reused for the gradient G.
    pub(super) a: Vec<f32>,
}

/// One unit per (channel, level) of `model`, largest first; Adam moments only `with_adam`.
pub(super) fn make_units(model: &mut BilinearDynamics, with_adam: bool) -> Vec<Unit<'_>> {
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
                maps: BatchMaps::default(),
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
    /// Where this unit's weights and biases lie in its level's `w` and `b`.
    pub(super) fn ranges(&self) -> (Range<usize>, Range<usize>) {
        let (nw, nb) = (self.g.w_len(), self.g.b_len());
        (
            self.c * nw..(self.c + 1) * nw,
            self.c * nb..(self.c + 1) * nb,
        )
    }
}

/// (height, width, weights, biases) of every level.
pub(super) type LevelShape = (usize, usize, usize, usize);

/// The [`LevelShape`] of each of `levels`.
pub(super) fn level_shapes(levels: &[LevelModel]) -> Vec<LevelShape> {
    levels
        .iter()
        .map(|l| (l.height, l.width, l.w.len(), l.b.len()))
        .collect()
}

/// Levels of these shapes with every weight and bias zero.
pub(super) fn zero_levels(shapes: &[LevelShape]) -> Vec<LevelModel> {
    shapes
        .iter()
        .map(|&(height, width, nw, nb)| LevelModel {
            height,
            width,
            w: vec![0.0; nw],
            b: vec![0.0; nb],
        })
        .collect()
}

/// Number of parameters of one (channel, level) unit (for reporting).
pub fn unit_params(model: &BilinearDynamics, l: usize) -> usize {
    let g = model.geom(l);
    g.w_len() + g.b_len()
}
