//! Building a run's cached artifacts ahead of the runs that share them (sweeps): the data
//! set's images, its features with one extractor, the dynamics model. Each stage builds only
//! what is missing from the content-addressed cache and says what it built, so a scheduler
//! can build every shared artifact once and count the builds.

use std::path::{Path, PathBuf};

use anyhow::Result;
use serde::{Deserialize, Serialize};

use crate::pipeline::{
    cache_paths, ensure_dataset, ensure_features, open_extractor, train_model, RunConfig,
};
use vs_fqi::Progress;

/// How far to build.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// The data set's images and actions.
    Data,
    /// ... and its features with the config's extractor.
    Features,
    /// ... and the trained dynamics model.
    Model,
}

/// The artifacts of a config, and which of them this call built.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Prepared {
    pub data: PathBuf,
    /// Set from the features stage on (its key needs the extractor's fingerprint).
    pub features: Option<PathBuf>,
    pub model: Option<PathBuf>,
    /// The cache files created by this call ("data", "features", "model").
    pub built: Vec<String>,
}

/// Build `cfg`'s artifacts up to `stage` in `cache` (what exists is reused).
pub fn prepare(
    cfg: &RunConfig,
    cache: &Path,
    stage: Stage,
    progress: Progress,
) -> Result<Prepared> {
    let mut built = Vec::new();
    if stage == Stage::Data {
        let data = cache_paths(cfg, "", cache)?.data;
        if !data.exists() {
            ensure_dataset(cfg, &data, progress)?;
            built.push("data".into());
        }
        return Ok(Prepared {
            data,
            features: None,
            model: None,
            built,
        });
    }
    let mut extractor = open_extractor(cfg)?;
    let paths = cache_paths(cfg, &extractor.fingerprint(), cache)?;
    let need_model = stage == Stage::Model && !paths.model.exists();
    if paths.features.exists() && !need_model {
        return Ok(Prepared {
            data: paths.data,
            features: Some(paths.features),
            model: (stage == Stage::Model).then_some(paths.model),
            built,
        });
    }
    if !paths.data.exists() {
        built.push("data".into());
    }
    let mut ds = ensure_dataset(cfg, &paths.data, progress)?;
    if !paths.features.exists() {
        built.push("features".into());
    }
    ds.features = Some(ensure_features(
        &ds,
        extractor.as_mut(),
        cfg.dtype(),
        &paths.features,
        progress,
    )?);
    if need_model {
        train_model(cfg, &ds, &paths.model)?;
        built.push("model".into());
    }
    Ok(Prepared {
        data: paths.data,
        features: Some(paths.features),
        model: (stage == Stage::Model).then_some(paths.model),
        built,
    })
}
