//! The loss and its analytic gradient: per unit over a mini-batch (the locally connected
//! model's batched kernel, the fully connected one's two matrix products), the data loss
//! over a split, and the public [`mean_loss`] and [`loss_and_gradient`].

use rayon::prelude::*;

use crate::bilinear::{forward, BilinearDynamics, LevelModel, Variant, N_TERMS};
use crate::error::{invalid, Result};
use crate::servo::ACTION_DIM;

use super::frames::{Batch, TransitionSet};
use super::unit::{level_shapes, make_units, zero_levels, Unit};

/// The gradient of the loss, laid out exactly like the model's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Gradient {
    /// One entry per level: d loss / d w and d loss / d b.
    pub levels: Vec<LevelModel>,
}

impl Unit<'_> {
    /// Zero the gradient, then accumulate the data loss 1/2 sum_batch |r|^2 / B and its
    /// gradient (plus weight decay) over the mini-batch.
    pub(super) fn loss_and_grad(
        &mut self,
        data: &TransitionSet,
        batch: &[usize],
        weight_decay: f32,
    ) {
        let (g, l, c) = (self.g, self.l, self.c);
        if g.variant == Variant::FullyConnected {
            self.gb.fill(0.0);
            let loss = self.fc_data_grad(data, batch);
            self.add_decay(loss, batch.len(), weight_decay);
            return;
        }
        let mut maps = std::mem::take(&mut self.maps);
        self.lc_loss_and_grad(&maps.gather(data, batch, c, l), weight_decay);
        self.maps = maps;
    }

    /// [`Self::loss_and_grad`] of the locally connected variant on the batch's maps of this
    /// unit's level.
    pub(super) fn lc_loss_and_grad(&mut self, b: &Batch<'_>, weight_decay: f32) {
        self.gb.fill(0.0);
        self.gw.fill(0.0);
        let n = b.ys.len();
        let loss = self
            .lc_data_grad(b, 1.0 / n as f32)
            .expect("every locally connected shape has a batched kernel");
        self.add_decay(loss, n, weight_decay);
    }

    /// Add weight decay to the gradient and set `self.loss` from the data term's sum |r|^2
    /// over `n` samples and the decay term.
    fn add_decay(&mut self, l2: f64, n: usize, weight_decay: f32) {
        let decay = decay_norm(self.w, weight_decay);
        if weight_decay > 0.0 {
            for (d, &w) in self.gw.iter_mut().zip(self.w.iter()) {
                *d += weight_decay * w;
            }
        }
        self.loss = batch_loss(l2, n, weight_decay, decay);
    }

    /// Adds `scale` times the locally connected data term's gradient over the batch's maps of
    /// this unit's level to `gw`, `gb` and returns sum |r|^2 (None where the batched kernel
    /// lacks the shape: never in training, whose units all have one).
    fn lc_data_grad(&mut self, b: &Batch<'_>, scale: f32) -> Option<f64> {
        crate::bilinear::kernels::lc_train_batch(
            &self.g,
            self.w,
            self.b,
            &b.ys,
            &b.y1s,
            &b.us,
            scale,
            &mut self.gw,
            &mut self.gb,
            &mut self.scratch,
        )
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
                let r = residual(yb[p], &a, &u, y1[p]);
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
    pub(super) fn data_loss(&mut self, data: &TransitionSet, idx: &[usize], baseline: bool) {
        let (g, l, c) = (self.g, self.l, self.c);
        if !baseline && g.variant == Variant::LocallyConnected {
            let mut loss = 0.0f64;
            let mut fast = true;
            let mut maps = std::mem::take(&mut self.maps);
            for chunk in idx.chunks(32) {
                match self.lc_data_grad(&maps.gather(data, chunk, c, l), 1.0) {
                    Some(l2) => loss += l2,
                    None => {
                        fast = false;
                        break;
                    }
                }
            }
            self.maps = maps;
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
                let r = residual(y[p], a, &u, y1[p]);
                loss += (r as f64) * (r as f64);
            });
        }
        self.loss = 0.5 * loss;
    }
}

/// Mean over `idx` of the data loss sum_l 1/2 |y'_l - yhat'_l|^2 (no weight decay): the
/// quantity the validation numbers of [`TrainReport`](super::TrainReport) report. `baseline` scores y' = y instead.
pub fn mean_loss(
    model: &BilinearDynamics,
    data: &TransitionSet,
    idx: &[usize],
    baseline: bool,
) -> Result<f64> {
    check_inputs(model, data, idx, "loss indices", "loss indices")?;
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
    check_inputs(model, data, batch, "batch indices", "batch")?;
    let mut m = model.clone();
    let mut grad = Gradient {
        levels: zero_levels(&level_shapes(&model.levels)),
    };
    let mut units = make_units(&mut m, false);
    units
        .par_iter_mut()
        .for_each(|u| u.loss_and_grad(data, batch, weight_decay as f32));
    units.sort_by_key(|u| (u.l, u.c));
    let loss = units.iter().map(|u| u.loss).sum();
    for u in &units {
        let (ws, bs) = u.ranges();
        grad.levels[u.l].w[ws].copy_from_slice(&u.gw);
        grad.levels[u.l].b[bs].copy_from_slice(&u.gb);
    }
    Ok((loss, grad))
}

/// Error unless `model` is valid, fits `data`'s frames and `idx` is a non-empty list of its
/// transitions (`what` names the indices, `empty` the list when it is empty).
fn check_inputs(
    model: &BilinearDynamics,
    data: &TransitionSet,
    idx: &[usize],
    what: &str,
    empty: &str,
) -> Result<()> {
    model.check()?;
    data.check_model(model)?;
    data.check_indices(what, idx)?;
    if idx.is_empty() {
        return Err(invalid(empty, "empty"));
    }
    Ok(())
}

/// The residual y + a_0 + sum_j u_j a_(j+1) - y' of one pixel, from its term maps `a`.
#[inline]
fn residual(y: f32, a: &[f32; N_TERMS], u: &[f32; ACTION_DIM], y1: f32) -> f32 {
    y + a[0] + u[0] * a[1] + u[1] * a[2] + u[2] * a[3] + u[3] * a[4] - y1
}

/// |w|^2 in f64 (summed in order) when `weight_decay` > 0, else 0: the decay term's norm.
pub(super) fn decay_norm(w: &[f32], weight_decay: f32) -> f64 {
    let mut decay = 0.0f64;
    if weight_decay > 0.0 {
        for &w in w {
            decay += (w as f64) * (w as f64);
        }
    }
    decay
}

/// A unit's mini-batch loss 1/2 sum |r|^2 / n + weight_decay / 2 |w|^2, from its data term's
/// sum |r|^2 over `n` samples and [`decay_norm`].
pub(super) fn batch_loss(l2: f64, n: usize, weight_decay: f32, decay: f64) -> f64 {
    0.5 * l2 / n as f64 + 0.5 * weight_decay as f64 * decay
}

const _: () = assert!(N_TERMS == ACTION_DIM + 1);
