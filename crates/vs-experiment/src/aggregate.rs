//! One round of data aggregation ([`AggregateParams`], issue 22 "dynamics where the servo
//! flies"): the data policy's trajectories are not where the servo flies, so the servo of the
//! first model gathers more dynamics data itself, and the model is trained again on both.
//!
//! The round: the unweighted servo (theta = 1) acts through the first model, with exploration
//! noise, on the protocol's aggregation episodes ([`Seeds::aggregate`], train cars); every
//! episode that lasts the data set's `steps` steps without a failure gives a trajectory (its
//! first `steps` actions and `steps + 1` frames, the data set's shape); their features are
//! extracted, they are appended to the data set, and the model is trained on the whole with
//! the run's training settings. The aggregated model is a cache artifact of its own, keyed by
//! the first model's key and the round's settings.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use vs_dynamics::dataset::DynamicsDataset;
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::model::ModelFile;
use vs_dynamics::servo::Theta;
use vs_dynamics::train::TrainReport;
use vs_fqi::rollout::PolicySpec;
use vs_protocol::{Progress, Seeds};
use vs_sim::cars::CarSet;

use crate::artifacts::{
    ensure_dataset, ensure_features, load_model, train_model_checkpointed, CachePaths, Stage,
};
use crate::cache;
use crate::config::{AggregateParams, RunConfig};
use crate::datagen::dataset_features;
use crate::resume::RunDir;
use crate::sim_source::SimSource;

/// The aggregated model's cache file: beside the first model, named by the hash of its key
/// and the round's settings (and the box mode the servo acts in).
pub fn aggregated_model_path(cfg: &RunConfig, first_model: &Path) -> Result<PathBuf> {
    let name = first_model
        .file_stem()
        .and_then(|s| s.to_str())
        .context("the model path has no file name")?;
    // The mode as its Debug name ("Clip"), which is how it was serialized when these keys
    // were made: cached aggregated models keep their keys.
    let mode = format!("{:?}", cfg.servo.mode);
    let key = crate::artifacts::hash_of(&[&name, &cfg.aggregate, &mode])?;
    Ok(first_model.with_file_name(format!("model-agg-{key}.safetensors")))
}

/// The servo's own trajectories: the unweighted servo of `model` on the aggregation
/// episodes, as a data set (no features yet) of the episodes that lasted `steps` steps
/// without a failure; its metadata `seeds` lists each kept trajectory's episode seed (train
/// cars). Returns the extractor back with it.
pub fn servo_dataset(
    cfg: &RunConfig,
    model: &ModelFile,
    extractor: Box<dyn FeatureExtractor>,
    progress: Progress,
) -> Result<(DynamicsDataset, Box<dyn FeatureExtractor>)> {
    let a: &AggregateParams = &cfg.aggregate;
    let steps = cfg.data.steps;
    let episodes = Seeds::aggregate(a.trajectories)?;
    let mut src = SimSource::new(cfg.task.clone(), cfg.parallel, model, extractor)?;
    src.set_progress(progress);
    let policy = PolicySpec::Servo {
        theta: Theta::ones(model.dynamics.n_cl()),
        mode: cfg.servo.mode,
    };
    let runs = src.rollouts_captured(&policy, a.noise_std, a.noise_seed, &episodes)?;
    let (w, h) = {
        let o = src.env().observation(0);
        (o.width as usize, o.height as usize)
    };
    let mut ds = DynamicsDataset {
        n_traj: 0,
        horizon: steps,
        height: h,
        width: w,
        images: Vec::new(),
        actions: Vec::new(),
        car_models: Vec::new(),
        features: None,
        metadata: Default::default(),
    };
    let frame = w * h * 3;
    let mut discarded = 0usize;
    let mut seeds = Vec::new();
    for (ep, (_, c)) in episodes.iter().zip(runs) {
        // Lasted `steps` steps, and not by failing at the last of them.
        if c.actions.len() < steps || (c.failed && c.actions.len() == steps) {
            discarded += 1;
            continue;
        }
        for f in &c.frames[..=steps] {
            if f.len() != frame {
                bail!("a captured frame has {} bytes, not {frame}", f.len());
            }
            ds.images.extend_from_slice(f);
        }
        for u in &c.actions[..steps] {
            ds.actions.extend_from_slice(u);
        }
        let s0 = src.env().initial_state(CarSet::Train, ep.seed)?;
        ds.car_models.push(s0.car_model as u32);
        ds.n_traj += 1;
        seeds.push(ep.seed.to_string());
    }
    if ds.n_traj == 0 {
        bail!(
            "data aggregation: none of the {} servo episodes lasted {steps} steps without a failure",
            episodes.len()
        );
    }
    eprintln!(
        "data aggregation: {} servo trajectories kept, {discarded} of {} episodes ended early",
        ds.n_traj,
        episodes.len()
    );
    ds.metadata.insert(
        "generator".into(),
        "vs-experiment aggregate (unweighted servo)".into(),
    );
    ds.metadata
        .insert("discarded_episodes".into(), discarded.to_string());
    // The episode seed of each kept trajectory, in order (train cars).
    ds.metadata.insert("seeds".into(), seeds.join(","));
    ds.check().context("the servo's data set is inconsistent")?;
    Ok((ds, src.into_extractor()))
}

/// What [`obtain_aggregated_model`] gives the run.
pub(crate) struct Aggregated {
    /// The model trained on the data set and the servo's trajectories.
    pub model: ModelFile,
    /// Its cache file.
    pub path: PathBuf,
    /// The extractor, back from the servo's rollouts.
    pub extractor: Box<dyn FeatureExtractor>,
    /// Its training report, when this call trained it.
    pub report: Option<TrainReport>,
}

/// The run's model after the aggregation round (cached at [`aggregated_model_path`]), its
/// path, the extractor back and, when this call trained it, its training report. `first` is
/// the model of the run's data set.
pub(crate) fn obtain_aggregated_model(
    cfg: &RunConfig,
    paths: &CachePaths,
    first: ModelFile,
    extractor: Box<dyn FeatureExtractor>,
    run_dir: &RunDir,
    progress: Progress,
    stages: &mut Vec<Stage>,
) -> Result<Aggregated> {
    let path = aggregated_model_path(cfg, &paths.model)?;
    let t = Instant::now();
    let mut extractor = Some(extractor);
    let mut built = Vec::new();
    let mut report = None;
    let load = |p: &Path| load_model(p);
    let mut build = || -> Result<ModelFile> {
        let mut t = Instant::now();
        let mut lap = |name: &str| {
            built.push(Stage::new(name, t));
            t = Instant::now();
        };
        let ex = extractor.take().context("the extractor was used up")?;
        let (mut servo, ex) = servo_dataset(cfg, &first, ex, progress)?;
        let ex = extractor.insert(ex);
        lap("aggregation: servo rollouts");
        servo.features = Some(dataset_features(
            &servo,
            ex.as_mut(),
            cfg.dtype(),
            progress,
        )?);
        let mut ds = ensure_dataset(cfg, &paths.data, progress)?;
        ds.features = Some(ensure_features(
            &ds,
            ex.as_mut(),
            cfg.dtype(),
            &paths.features,
            progress,
        )?);
        ds.append(&servo)
            .context("appending the servo's trajectories to the data set")?;
        drop(servo);
        lap("aggregation: features");
        let (model, r) = train_model_checkpointed(cfg, &ds, &path, Some(run_dir))?;
        report = Some(r);
        lap("aggregation: dynamics training");
        Ok(model)
    };
    let (model, _) = cache::load_or_build(&path, "aggregated dynamics model", &load, &mut build)?;
    if built.is_empty() {
        stages.push(Stage::new("aggregated model (cached)", t));
    }
    stages.extend(built);
    let extractor = extractor.context("the extractor was used up")?;
    Ok(Aggregated {
        model,
        path,
        extractor,
        report,
    })
}
