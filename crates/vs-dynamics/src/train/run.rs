//! The training loop ([`train`], [`train_checkpointed`]): Adam over the units on rayon's
//! pool, the checkpoint hook and resume, and the [`TrainReport`].

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::bilinear::BilinearDynamics;
use crate::checkpoint::TrainCheckpoint;
use crate::error::{invalid, shape_err, Result};

use super::adam::{train_channel, Step};
use super::frames::{BatchMaps, Split, TransitionSet};
use super::grad::mean_loss;
use super::params::TrainParams;
use super::unit::{level_shapes, make_units, zero_levels, LevelShape, Unit};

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
        if level_shapes(levels) != level_shapes(&model.levels) {
            return Err(shape_err(
                format!("training checkpoint {what} (levels: h, w, weights, biases)"),
                format!("{:?}", level_shapes(&model.levels)),
                format!("{:?}", level_shapes(levels)),
            ));
        }
    }
    Ok(())
}

/// The training state of `units` (one per (channel, level)) after `iteration` iterations.
fn snapshot(
    units: &[Unit<'_>],
    shapes: &[LevelShape],
    iteration: usize,
    rng: &ChaCha8Rng,
    history: &[(usize, f64)],
) -> TrainCheckpoint {
    let (mut weights, mut adam_m, mut adam_v) = (
        zero_levels(shapes),
        zero_levels(shapes),
        zero_levels(shapes),
    );
    for u in units {
        let (ws, bs) = u.ranges();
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
    let shapes = level_shapes(&model.levels);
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
                let (ws, bs) = u.ranges();
                u.m.copy_from_slice(&m[u.l].w[ws.clone()]);
                u.mb.copy_from_slice(&m[u.l].b[bs.clone()]);
                u.v.copy_from_slice(&v[u.l].w[ws]);
                u.vb.copy_from_slice(&v[u.l].b[bs]);
            }
        }
        // One rayon task per channel, its levels in order (see train_channel).
        let n_levels = model_levels.max(1);
        units.sort_by_key(|u| (u.c, u.l));
        let mut maps: Vec<BatchMaps> = (0..units.len() / n_levels)
            .map(|_| BatchMaps::default())
            .collect();
        for iter in first..params.iterations {
            if crate::cancel::cancelled() {
                return Err(crate::error::DynamicsError::Cancelled);
            }
            for b in batch.iter_mut() {
                *b = split.train[rng.random_range(0..split.train.len())];
            }
            let log = iter % 100 == 0 || iter + 1 == params.iterations;
            let step = Step {
                params,
                t: (iter + 1).min(i32::MAX as usize) as i32,
                lr: params.lr_at(iter),
                weight_decay: params.weight_decay as f32,
                with_loss: log,
            };
            units
                .par_chunks_mut(n_levels)
                .zip(maps.par_iter_mut())
                .for_each(|(us, mp)| train_channel(us, mp, data, &batch, &step));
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
