//! A run's cached artifacts: the data set's images, its features with one extractor, the
//! dynamics model; their content keys ([`cache_keys`], [`cache_paths`]), and the stages
//! that obtain each from the content-addressed cache or build it (a run's first three
//! stages). [`prepare`] builds them ahead of the runs that share them (sweeps): each stage
//! builds only what is missing and says what it built, so a scheduler can build every
//! shared artifact once and count the builds.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use vs_dynamics::checkpoint::TrainCheckpoint;
use vs_dynamics::dataset::{DatasetFeatures, DynamicsDataset, FeatureDtype};
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::model::ModelFile;
use vs_dynamics::quality::{channel_fit, ChannelFit};
use vs_dynamics::train::{
    dataset_transitions, train_from_dataset_checkpointed, TrainCheckpoints, TrainReport,
};
use vs_features::{FeatureSpec, SidecarOptions};

use crate::cache::{self, Obtained};
use crate::config::RunConfig;
use crate::datagen::{dataset_features, generate};
use crate::resume::RunDir;
use vs_protocol::Progress;

/// Wall time of one stage of a run (`results.json`, and the run's last line).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stage {
    pub name: String,
    pub seconds: f64,
}

impl Stage {
    pub(crate) fn new(name: &str, since: Instant) -> Self {
        Self {
            name: name.into(),
            seconds: since.elapsed().as_secs_f64(),
        }
    }
}

/// "name 12 s, ..." of stages.
pub fn stages_line(stages: &[Stage]) -> String {
    stages
        .iter()
        .map(|s| format!("{} {:.0} s", s.name, s.seconds))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The training checkpoint in a run directory's `checkpoints/`.
const TRAIN_CHECKPOINT: &str = "train.safetensors";
/// The training report in a run directory's `checkpoints/`.
const TRAIN_REPORT: &str = "train-report.json";

pub(crate) fn hash_of(parts: &[&dyn erased::Json]) -> Result<String> {
    let mut h = Sha256::new();
    for p in parts {
        h.update(p.json()?.as_bytes());
        h.update([0u8]);
    }
    Ok(h.finalize()
        .iter()
        .take(8)
        .map(|b| format!("{b:02x}"))
        .collect())
}

mod erased {
    /// Serialize anything for hashing without naming its type.
    pub trait Json {
        fn json(&self) -> anyhow::Result<String>;
    }
    impl<T: serde::Serialize> Json for T {
        fn json(&self) -> anyhow::Result<String> {
            Ok(serde_json::to_string(self)?)
        }
    }
}

/// Where a run's cached artifacts live, by content.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CachePaths {
    /// Images and actions: depends on the task and data settings only.
    pub data: PathBuf,
    /// The data set's features with one extractor (kind and weights fingerprint).
    pub features: PathBuf,
    /// The dynamics model trained on those features.
    pub model: PathBuf,
}

/// Where the data set, its features and the model for `cfg` live in `cache`; `fingerprint`
/// identifies the extractor's weights ([`FeatureExtractor::fingerprint`]).
pub fn cache_paths(cfg: &RunConfig, fingerprint: &str, cache: &Path) -> Result<CachePaths> {
    let [data_key, features_key, model_key] = cache_keys(cfg, fingerprint)?;
    Ok(CachePaths {
        data: cache.join(format!("data-{data_key}.safetensors")),
        features: cache.join(format!("features-{features_key}.safetensors")),
        model: cache.join(format!("model-{model_key}.safetensors")),
    })
}

/// The task as the data's cache key hashes it: its JSON, without the stress knobs (issue 36,
/// the task's last field) while they are off, which is the task exactly as it serialized
/// before they existed, so that the paper's task keeps its artifacts' keys.
fn task_key(task: &vs_sim::task::TaskParams) -> Result<Box<serde_json::value::RawValue>> {
    let full = serde_json::to_string(task)?;
    let json = if task.stress.is_default() {
        let tail = format!(",\"stress\":{}}}", serde_json::to_string(&task.stress)?);
        let head = full
            .strip_suffix(&tail)
            .context("the task's stress knobs are not its last field")?;
        format!("{head}}}")
    } else if task.stress.traffic == 0 {
        // `traffic` came after the other knobs (the last field of the last field): a
        // stressed task without it hashes the JSON of before, keeping its data.
        let head = full
            .strip_suffix(",\"traffic\":0}}")
            .context("the stress knob traffic is not the task's last field")?;
        format!("{head}}}}}")
    } else {
        full
    };
    Ok(serde_json::value::RawValue::from_string(json)?)
}

/// The content keys of the data set, its features and the model for `cfg` (what each
/// depends on, hashed); `fingerprint` identifies the extractor's weights. A sweep's
/// scheduler groups cells by them, with the weights file standing in for the fingerprint.
pub fn cache_keys(cfg: &RunConfig, fingerprint: &str) -> Result<[String; 3]> {
    let data_key = hash_of(&[&task_key(&cfg.task)?, &cfg.data])?;
    let features_key = hash_of(&[&data_key, &cfg.features, &fingerprint, &cfg.dtype()])?;
    let mut train = cfg.train.clone();
    train.quiet = false; // display only: not part of the model's identity
    let model_key = hash_of(&[&features_key, &train, &cfg.dynamics, &cfg.n_f])?;
    Ok([data_key, features_key, model_key])
}

/// Parse `cfg.features` and open its extractor (starting the torch sidecar if needed).
pub fn open_extractor(cfg: &RunConfig) -> Result<Box<dyn FeatureExtractor>> {
    let spec = FeatureSpec::parse(&cfg.features, cfg.feature_weights.clone())?;
    let options = SidecarOptions {
        python: None,
        threads: cfg.torch_threads,
    };
    Ok(vs_features::open(&spec, &options)?)
}

fn create_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(())
}

/// Load the cached data set or generate (and cache) it.
pub fn ensure_dataset(cfg: &RunConfig, path: &Path, progress: Progress) -> Result<DynamicsDataset> {
    Ok(obtain_dataset(cfg, path, progress)?.0)
}

/// [`ensure_dataset`], saying whether it was built here ([`cache::load_or_build`]: a corrupt
/// file is moved aside and rebuilt, a concurrent builder of the same file is waited for).
pub fn obtain_dataset(
    cfg: &RunConfig,
    path: &Path,
    progress: Progress,
) -> Result<(DynamicsDataset, Obtained)> {
    let load = |p: &Path| {
        DynamicsDataset::load(p).with_context(|| format!("loading cached data set {}", p.display()))
    };
    let mut build = || {
        let t = Instant::now();
        eprintln!(
            "dynamics data: {} trajectories x {} steps ({:?} cars)",
            cfg.data.trajectories, cfg.data.steps, cfg.data.cars
        );
        let ds = generate(&cfg.task, &cfg.data, progress)?;
        create_parent(path)?;
        ds.save(path)
            .with_context(|| format!("saving data set {}", path.display()))?;
        eprintln!(
            "dynamics data: {:.1} s -> {}",
            t.elapsed().as_secs_f64(),
            path.display()
        );
        Ok(ds)
    };
    load_or_build_saying_reuse(path, "dynamics data", &load, &mut build)
}

/// Load the cached features of `ds` or compute (and cache) them with `extractor`.
pub fn ensure_features(
    ds: &DynamicsDataset,
    extractor: &mut dyn FeatureExtractor,
    dtype: FeatureDtype,
    path: &Path,
    progress: Progress,
) -> Result<DatasetFeatures> {
    Ok(obtain_features(ds, extractor, dtype, path, progress)?.0)
}

/// [`ensure_features`], saying whether they were computed here (see [`obtain_dataset`]); a
/// cached file with another frame count or kind counts as corrupt.
pub fn obtain_features(
    ds: &DynamicsDataset,
    extractor: &mut dyn FeatureExtractor,
    dtype: FeatureDtype,
    path: &Path,
    progress: Progress,
) -> Result<(DatasetFeatures, Obtained)> {
    let n_frames = ds.n_traj * (ds.horizon + 1);
    let kind = extractor.kind().to_string();
    let load = |p: &Path| {
        let f = DatasetFeatures::load(p)
            .with_context(|| format!("loading cached features {}", p.display()))?;
        if f.n_frames() != n_frames || f.kind != kind {
            bail!(
                "cached features {} hold {} frames of {:?}, the data set has {} frames for {:?}",
                p.display(),
                f.n_frames(),
                f.kind,
                n_frames,
                kind
            );
        }
        Ok(f)
    };
    let mut build = || {
        let t = Instant::now();
        eprintln!("features: {} of {n_frames} frames", extractor.kind());
        let f = dataset_features(ds, extractor, dtype, progress)?;
        create_parent(path)?;
        let provenance = std::collections::BTreeMap::from([
            ("fingerprint".to_string(), extractor.fingerprint()),
            ("n_traj".to_string(), ds.n_traj.to_string()),
            ("horizon".to_string(), ds.horizon.to_string()),
        ]);
        f.save(path, &provenance)
            .with_context(|| format!("saving features {}", path.display()))?;
        eprintln!(
            "features: {:.1} s ({:.2} ms/frame) -> {}",
            t.elapsed().as_secs_f64(),
            1e3 * t.elapsed().as_secs_f64() / n_frames as f64,
            path.display()
        );
        Ok(f)
    };
    load_or_build_saying_reuse(path, "features", &load, &mut build)
}

/// [`cache::load_or_build`], saying on stderr when the cached `what` is reused.
fn load_or_build_saying_reuse<T>(
    path: &Path,
    what: &str,
    load: &dyn Fn(&Path) -> Result<T>,
    build: &mut dyn FnMut() -> Result<T>,
) -> Result<(T, Obtained)> {
    let r = cache::load_or_build(path, what, load, build)?;
    if r.1 == Obtained::Reused {
        eprintln!("{what}: reusing {}", path.display());
    }
    Ok(r)
}

/// Load a cached model file.
pub fn load_model(path: &Path) -> Result<ModelFile> {
    eprintln!("dynamics model: reusing {}", path.display());
    ModelFile::load(path).with_context(|| format!("loading cached model {}", path.display()))
}

/// Train a model on `ds` and save it to `path` (with its digest, see [`cache`]).
pub fn train_model(
    cfg: &RunConfig,
    ds: &DynamicsDataset,
    path: &Path,
) -> Result<(ModelFile, TrainReport)> {
    let r = train_model_checkpointed(cfg, ds, path, None)?;
    cache::write_digest(path)?;
    Ok(r)
}

/// Train a model on `ds` and save it to `path`; with a run directory, resume from its training
/// checkpoint (when it belongs to this model) and write one every
/// `cfg.train_checkpoint_every` iterations, and record the report there before the model
/// enters the cache.
pub(crate) fn train_model_checkpointed(
    cfg: &RunConfig,
    ds: &DynamicsDataset,
    path: &Path,
    run_dir: Option<&RunDir>,
) -> Result<(ModelFile, TrainReport)> {
    // The checkpoint is tagged with the model's cache name, which hashes everything the
    // weights depend on: a checkpoint of other settings is never resumed.
    let tag = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ckpt_path = run_dir.map(|d| d.path(TRAIN_CHECKPOINT));
    let resume =
        ckpt_path
            .as_deref()
            .filter(|p| p.exists())
            .and_then(|p| match TrainCheckpoint::load(p) {
                Ok((c, t)) if t == tag => Some(c),
                Ok((_, t)) => {
                    eprintln!(
                        "dynamics model: ignoring {} (a checkpoint of {t}, not {tag})",
                        p.display()
                    );
                    None
                }
                Err(e) => {
                    eprintln!(
                    "dynamics model: ignoring unreadable checkpoint ({}); training from the start",
                    format!("{e}").replace('\n', " ")
                );
                    None
                }
            });
    match &resume {
        Some(c) => eprintln!(
            "dynamics model: resuming {} at iteration {} of {}",
            cfg.dynamics.as_str(),
            c.iteration,
            cfg.train.iterations
        ),
        None => eprintln!(
            "dynamics model: training {} ({} iterations)",
            cfg.dynamics.as_str(),
            cfg.train.iterations
        ),
    }
    let mut save = |c: &TrainCheckpoint| match &ckpt_path {
        Some(p) => c.save(p, &tag),
        None => Ok(()),
    };
    let ckpt = TrainCheckpoints {
        resume,
        every: if run_dir.is_some() {
            cfg.train_checkpoint_every
        } else {
            0
        },
        save: Some(&mut save),
    };
    let (model, report) =
        train_from_dataset_checkpointed(ds, &cfg.train, cfg.dynamics, cfg.n_f, ckpt)?;
    print_train_report(&report);
    if let Some(d) = run_dir {
        d.save_json(TRAIN_REPORT, &report)?;
    }
    create_parent(path)?;
    model
        .save(path)
        .with_context(|| format!("saving model {}", path.display()))?;
    Ok((model, report))
}

/// One line on how well the dynamics predict, against the no-change baseline.
pub fn print_train_report(r: &TrainReport) {
    match (r.val_loss, r.val_baseline_loss) {
        (Some(v), Some(b)) => eprintln!(
            "dynamics model: {} iterations in {:.1} s; train loss {:.4}; validation loss {:.4} vs no-change baseline {:.4} ({:.1}% of it)",
            r.iterations,
            r.seconds,
            r.final_train_loss,
            v,
            b,
            100.0 * v / b
        ),
        _ => eprintln!(
            "dynamics model: {} iterations in {:.1} s; train loss {:.4} (no validation split)",
            r.iterations, r.seconds, r.final_train_loss
        ),
    }
}

/// The model of `cfg`: cached, or trained from the (cached or generated) data set and
/// features; a training report when it was trained by this run (now or before an
/// interruption, as recorded in the run directory).
pub(crate) fn obtain_model(
    cfg: &RunConfig,
    paths: &CachePaths,
    extractor: &mut dyn FeatureExtractor,
    run_dir: &RunDir,
    progress: Progress,
    stages: &mut Vec<Stage>,
) -> Result<(ModelFile, Option<TrainReport>)> {
    let t = Instant::now();
    let load = |p: &Path| load_model(p);
    let mut built = Vec::new();
    let mut build = || {
        let mut t = Instant::now();
        let mut lap = |name: &str| {
            built.push(Stage::new(name, t));
            t = Instant::now();
        };
        let ds = dataset_with_features(cfg, paths, &mut *extractor, progress, &mut lap)?;
        let model = train_model_checkpointed(cfg, &ds, &paths.model, Some(run_dir))?.0;
        lap("dynamics training");
        Ok(model)
    };
    let (model, _) = cache::load_or_build(&paths.model, "dynamics model", &load, &mut build)?;
    if built.is_empty() {
        stages.push(Stage::new("dynamics model (cached)", t));
    }
    stages.extend(built);
    Ok((model, run_dir.load_json_or_restart(TRAIN_REPORT)))
}

/// The data set of `paths` with its features, each loaded from the cache or built; `lap`
/// is told when each is ready ("dynamics data", "features").
fn dataset_with_features(
    cfg: &RunConfig,
    paths: &CachePaths,
    extractor: &mut dyn FeatureExtractor,
    progress: Progress,
    lap: &mut dyn FnMut(&str),
) -> Result<DynamicsDataset> {
    let mut ds = ensure_dataset(cfg, &paths.data, progress)?;
    lap("dynamics data");
    ds.features = Some(ensure_features(
        &ds,
        extractor,
        cfg.dtype(),
        &paths.features,
        progress,
    )?);
    lap("features");
    Ok(ds)
}

/// How well `model` predicts each (channel, level) on the trajectories its training held out
/// (the data set and features of `paths`, loaded from the cache or built; the split of
/// `cfg.train`): what a model-derived FQI start ([`vs_fqi::fqi::ThetaInit`]) weights by.
pub fn model_fit(
    cfg: &RunConfig,
    paths: &CachePaths,
    model: &ModelFile,
    extractor: &mut dyn FeatureExtractor,
    progress: Progress,
) -> Result<Vec<ChannelFit>> {
    let t = Instant::now();
    let ds = dataset_with_features(cfg, paths, extractor, progress, &mut |_| {})?;
    let set = dataset_transitions(&ds, &cfg.train, model.standardizer.clone())
        .context("the model's held-out transitions")?;
    if set.split.val.is_empty() {
        bail!(
            "fqi.init = {:?} scores the model on its held-out trajectories, and train.val_fraction = {} holds out none",
            cfg.fqi.start.init,
            cfg.train.val_fraction
        );
    }
    let fit = channel_fit(&model.dynamics, &set.data, &set.split.val)
        .context("scoring the model per (channel, level)")?;
    eprintln!(
        "dynamics model: per-term fit on {} held-out transitions ({:.1} s)",
        set.split.val.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(fit)
}

/// How far [`prepare`] builds: up to and including this artifact.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Artifact {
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

/// Build `cfg`'s artifacts up to `upto` in `cache` (what exists is reused).
pub fn prepare(
    cfg: &RunConfig,
    cache: &Path,
    upto: Artifact,
    progress: Progress,
) -> Result<Prepared> {
    let mut built = Vec::new();
    if upto == Artifact::Data {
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
    let need_model = upto == Artifact::Model && !paths.model.exists();
    if paths.features.exists() && !need_model {
        return Ok(Prepared {
            data: paths.data,
            features: Some(paths.features),
            model: (upto == Artifact::Model).then_some(paths.model),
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
        model: (upto == Artifact::Model).then_some(paths.model),
        built,
    })
}
