//! From a data set to training: its transitions over standardized raw frames
//! ([`dataset_transitions`]) and the one-call [`train_from_dataset`].

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::bilinear::{BilinearDynamics, Variant};
use crate::dataset::{DatasetFeatures, DynamicsDataset, FeatureData, FeatureDtype};
use crate::error::{shape_err, Result};
use crate::features::{pixel_features, Standardizer};
use crate::model::ModelFile;

use super::frames::{val_trajectories, RawFrames, Split, Transition, TransitionSet};
use super::params::TrainParams;
use super::run::{train_checkpointed, TrainCheckpoints, TrainReport};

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
