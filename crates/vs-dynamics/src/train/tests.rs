//! Unit tests of training: gradients against finite differences, recovery of known models,
//! reproducibility, checkpoint resume, data-set conversion and the bitwise reference hashes.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::bilinear::{BilinearDynamics, LevelModel, Variant, N_TERMS};
use crate::checkpoint::TrainCheckpoint;
use crate::dataset::{DatasetFeatures, DynamicsDataset, FeatureData, FeatureDtype};
use crate::features::{FeaturePyramid, Standardizer};
use crate::testing::{random_model, random_pyramid};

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
                .map(|_| random_pyramid(rng, c, sizes, 1.0))
                .collect();
            let us = (0..t_len)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0f32..1.0)))
                .collect();
            (fs, us)
        })
        .collect();
    TransitionSet::from_trajectories(trajs).unwrap()
}

/// A model to recover: Glorot weights scaled by 0.3, biases uniform in [-0.2, 0.2).
fn known_model(
    rng: &mut ChaCha8Rng,
    c: usize,
    sizes: &[(usize, usize)],
    variant: Variant,
    n_f: usize,
) -> BilinearDynamics {
    let mut truth = random_model(rng, c, sizes, variant, n_f, 0.2);
    for l in &mut truth.levels {
        for w in &mut l.w {
            *w *= 0.3;
        }
    }
    truth
}

/// Independent (y, u, y') pairs: random features, y' from the true model; `per_traj` of
/// them in each of `n_traj` trajectories.
fn known_model_set(
    rng: &mut ChaCha8Rng,
    truth: &BilinearDynamics,
    n_traj: usize,
    per_traj: usize,
) -> TransitionSet {
    let (c, sizes) = (truth.channels, truth.level_sizes());
    let (mut frames, mut transitions) = (Vec::new(), Vec::new());
    for n in 0..n_traj {
        for _ in 0..per_traj {
            let y = random_pyramid(rng, c, &sizes, 1.0);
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
    TransitionSet::new(frames, transitions).unwrap()
}

/// Train a fresh Glorot model of `truth`'s shape on [`known_model_set`]'s pairs, split by
/// trajectory with `split_seed`, with no weight decay (the truth is the optimum). The
/// validation loss must end below 1e-3 of the baseline's (predicting no change).
fn recover(
    rng: &mut ChaCha8Rng,
    truth: &BilinearDynamics,
    n_traj: usize,
    per_traj: usize,
    split_seed: u64,
) -> (BilinearDynamics, TrainReport) {
    let data = known_model_set(rng, truth, n_traj, per_traj);
    let split = data.split_by_trajectory(0.2, split_seed).unwrap();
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
    let sizes = truth.level_sizes();
    let mut model =
        BilinearDynamics::glorot(truth.channels, &sizes, truth.variant, truth.n_f, rng).unwrap();
    let report = train(&mut model, &data, &split, &params).unwrap();
    let (val, base) = (report.val_loss.unwrap(), report.val_baseline_loss.unwrap());
    assert!(val < 1e-3 * base, "val {val} vs baseline {base}");
    (model, report)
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
    0.5 * s / batch.len() as f64 + 0.5 * wd * weights_squared(m)
}

/// Sum of the squared weights (not biases) of `m`, in f64.
fn weights_squared(m: &BilinearDynamics) -> f64 {
    m.levels
        .iter()
        .flat_map(|l| l.w.iter())
        .map(|&w| (w as f64).powi(2))
        .sum()
}

#[test]
fn gradient_matches_finite_differences_for_every_parameter_kind() {
    let mut rng = ChaCha8Rng::seed_from_u64(20);
    // 8x8 takes the specialised (SIMD) locally connected kernels, 4x4 the generic ones.
    let sizes = [(8, 8), (4, 4)];
    for (v, nf) in [(Variant::LocallyConnected, 3), (Variant::FullyConnected, 0)] {
        let data = random_set(&mut rng, 2, &sizes, 2, 3);
        let m = random_model(&mut rng, 2, &sizes, v, nf, 0.3);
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
                        let what = || format!("{v:?} B l{l} c{c} t{t} p{p}");
                        assert_fd_agrees(fd, grad.levels[l].b[bi], what);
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
                        let what = || format!("{v:?} W l{l} c{c} t{t}");
                        assert_fd_agrees(fd, grad.levels[l].w[wi], what);
                        checked += 1;
                    }
                }
            }
        }
        assert_eq!(checked, sizes.len() * 2 * N_TERMS * 4);
    }
}

/// Assert that the analytic gradient `an` matches the finite difference `fd` (`what` names
/// the parameter).
fn assert_fd_agrees(fd: f64, an: f32, what: impl Fn() -> String) {
    let an = an as f64;
    assert!(
        (fd - an).abs() < 2e-3 * (1.0 + an.abs()),
        "{}: fd {fd} an {an}",
        what()
    );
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
    let truth = known_model(&mut rng, 1, &[(8, 8), (4, 4)], Variant::LocallyConnected, 3);
    // 6 x 30 pairs: enough equations (>= 144 x 64) to pin down the 3,200 parameters per unit.
    let (model, report) = recover(&mut rng, &truth, 6, 30, 1);
    let base = report.val_baseline_loss.unwrap();
    assert!(
        report.final_train_loss < 1e-3 * base,
        "train {} vs baseline {base}",
        report.final_train_loss
    );
    // The weights that matter (those inside the image) match the truth.
    let (mut err, mut norm) = (0.0f64, 0.0f64);
    for (l, (h, w)) in truth.level_sizes().into_iter().enumerate() {
        for t in 0..N_TERMS {
            for row in 1..h - 1 {
                for x in 1..w - 1 {
                    for dy in 0..3 {
                        for dx in 0..3 {
                            let i = model.lc_w_index(l, 0, t, row, x, dy, dx);
                            err += ((model.levels[l].w[i] - truth.levels[l].w[i]) as f64).powi(2);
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
    let truth = known_model(&mut rng, 2, &[(4, 4), (2, 2)], Variant::FullyConnected, 0);
    // 200 pairs x 16 values: more equations than the 1,360 parameters of a 4x4 unit.
    let (model, _) = recover(&mut rng, &truth, 5, 40, 3);
    let err: f64 = model
        .levels
        .iter()
        .zip(&truth.levels)
        .flat_map(|(a, b)| a.w.iter().zip(&b.w))
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum();
    let norm = weights_squared(&truth);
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
    let init = BilinearDynamics::glorot(2, &sizes, Variant::LocallyConnected, 3, &mut rng).unwrap();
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
            let mut resumed = BilinearDynamics::glorot(2, &sizes, variant, n_f, &mut rng).unwrap();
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
    let init = BilinearDynamics::glorot(2, &sizes, Variant::LocallyConnected, 3, &mut rng).unwrap();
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
                    FeaturePyramid::build(&ds.feature_maps(n, t).unwrap(), &std, p.levels).unwrap()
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
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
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
