//! The dynamics data set (SPEC section 1, paper appendix C): trajectories of the hand-coded
//! data policy around cars of a set, as images and normalized actions.

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use vs_dynamics::dataset::{DatasetFeatures, DynamicsDataset, FeatureData, FeatureDtype};
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::features::FeatureMaps;
use vs_sim::cars::car_models;
use vs_sim::episodes::{self, ActStep, Agent, EpisodeError, RunError, Running, Start, Stepped};
use vs_sim::policy::{DataPolicy, Policy};
use vs_sim::task::{TaskParams, TaskState};
use vs_sim::vec_env::VecCarFollowing;

use vs_protocol::Progress;

pub use crate::config::DataParams;

/// Roll out the data policy and collect full-length trajectories. An episode that the task
/// ends early (the car left the view or came too close) is discarded and replaced by the
/// next seed, so every trajectory has exactly `steps` actions and `steps + 1` images; the
/// number discarded is recorded in the data set's metadata. The trajectories are those of
/// the first `trajectories` seeds from `seed` on that survive, in seed order (whatever the
/// number of parallel tasks). Features are not computed here: [`dataset_features`] adds
/// those of any extractor.
pub fn generate(
    task: &TaskParams,
    params: &DataParams,
    progress: Progress,
) -> Result<DynamicsDataset> {
    params.validate(task)?;
    let mut env =
        VecCarFollowing::new(task.clone(), params.parallel).context("building the simulator")?;
    let (w, h) = (
        env.observation(0).width as usize,
        env.observation(0).height as usize,
    );
    let n = params.trajectories;
    let bar = progress.bar(n as u64, "dynamics data");
    let frame_bytes = w * h * 3;
    let traj_bytes = (params.steps + 1) * frame_bytes;
    let mut agent = DataCollection {
        task,
        params,
        policies: (0..env.len()).map(|_| None).collect(),
        trajectories: Vec::new(),
        // Zeroed by the allocator (pages mapped as they are first written): every kept
        // trajectory's frames are written here once, in the slot it drew.
        images: vec![0u8; n * traj_bytes],
        free: (0..n).rev().collect(),
        traj_bytes,
        running: 0,
        kept: 0,
        discarded: 0,
        ended: &|| bar.inc(1),
    };
    episodes::run(&mut env, &mut agent, Some(params.steps)).map_err(|e| match e {
        RunError::Agent(e) => e,
        RunError::Episode(EpisodeError::Cancelled) => vs_dynamics::DynamicsError::Cancelled.into(),
        RunError::Episode(e) => anyhow::Error::from(e).context("running the data policy"),
    })?;
    bar.finish_and_clear();
    let discarded = agent.discarded;
    let kept: Vec<Trajectory> = agent.trajectories.into_iter().flatten().collect();
    if kept.len() != n {
        bail!("the data policy kept {} of {n} trajectories", kept.len());
    }
    if let Some(t) = kept.iter().find(|t| t.frames != params.steps + 1) {
        bail!(
            "a kept trajectory has {} of its {} frames",
            t.frames,
            params.steps + 1
        );
    }
    // Trajectory j (in seed order) sits in the slot it drew; a slot freed by a discarded
    // episode went to a later seed, so put the slots in seed order (no move without one).
    let mut images = agent.images;
    let slots: Vec<usize> = kept.iter().map(|t| t.slot).collect();
    gather_blocks(&mut images, traj_bytes, &slots);
    let mut actions = Vec::with_capacity(n * params.steps * 4);
    let mut models = Vec::with_capacity(n);
    for t in kept {
        actions.extend_from_slice(&t.actions);
        models.push(t.car_model);
    }
    let mut metadata = BTreeMap::new();
    metadata.insert("generator".into(), "vs-fqi datagen (DataPolicy)".into());
    metadata.insert("seed".into(), params.seed.to_string());
    metadata.insert("cars".into(), format!("{:?}", params.cars).to_lowercase());
    metadata.insert("discarded_episodes".into(), discarded.to_string());
    metadata.insert(
        "car_names".into(),
        car_models()
            .iter()
            .map(|m| m.name)
            .collect::<Vec<_>>()
            .join(","),
    );
    let ds = DynamicsDataset {
        n_traj: n,
        horizon: params.steps,
        height: h,
        width: w,
        images,
        actions,
        car_models: models,
        features: None,
        metadata,
    };
    ds.check().context("generated data set is inconsistent")?;
    Ok(ds)
}

/// One trajectory: its `steps + 1` RGB frames (in its slot of [`DataCollection::images`],
/// `frames` of them written so far), `steps` normalized actions, the car model.
struct Trajectory {
    slot: usize,
    frames: usize,
    actions: Vec<f32>,
    car_model: u32,
}

/// Reorder `data`, blocks of `block` bytes, in place so that block j holds what block
/// `from[j]` held (`from` a permutation of the block indices).
fn gather_blocks(data: &mut [u8], block: usize, from: &[usize]) {
    for j in 0..from.len() {
        // Where the block that belongs at j is now: blocks before j were moved already.
        let mut k = from[j];
        while k < j {
            k = from[k];
        }
        if k != j {
            let (head, tail) = data.split_at_mut(k * block);
            head[j * block..(j + 1) * block].swap_with_slice(&mut tail[..block]);
        }
    }
}

/// The data policy as the agent of vs-sim's episode loop: episode k is seed `seed + k`,
/// started only while the kept and running ones are fewer than the trajectories asked for
/// (so no seed is run that the data set could not use).
struct DataCollection<'a> {
    task: &'a TaskParams,
    params: &'a DataParams,
    /// The running episode's data policy, per task.
    policies: Vec<Option<DataPolicy>>,
    /// Per started episode: its trajectory (`None` once discarded).
    trajectories: Vec<Option<Trajectory>>,
    /// The data set's frames: one slot of `traj_bytes` per kept trajectory.
    images: Vec<u8>,
    /// Slots no running or kept trajectory holds (the lowest last).
    free: Vec<usize>,
    traj_bytes: usize,
    running: usize,
    kept: usize,
    discarded: usize,
    ended: &'a dyn Fn(),
}

impl Trajectory {
    /// Write its next frame into its slot of `images`.
    fn push_frame(&mut self, images: &mut [u8], traj_bytes: usize, rgb: &[u8]) -> Result<()> {
        let at = self.slot * traj_bytes + self.frames * rgb.len();
        let end = at + rgb.len();
        if end > (self.slot + 1) * traj_bytes || end > images.len() {
            bail!(
                "trajectory frame {} of {} bytes past its slot {} ({traj_bytes} bytes)",
                self.frames,
                rgb.len(),
                self.slot
            );
        }
        images[at..end].copy_from_slice(rgb);
        self.frames += 1;
        Ok(())
    }
}

impl Agent for DataCollection<'_> {
    type Error = anyhow::Error;

    fn start(&mut self, at: Start<'_>) -> Result<Option<TaskState>> {
        let Start {
            episode: k,
            slot,
            env,
        } = at;
        if self.kept + self.running >= self.params.trajectories {
            return Ok(None);
        }
        let seed = self.params.seed + k as u64;
        let mut pol = DataPolicy::new(self.params.policy.clone(), self.task, seed);
        let s0 = pol.start(env.initial_state(self.params.cars, seed)?, env.core(slot));
        // kept + running < trajectories: a slot is free.
        let data_slot = self
            .free
            .pop()
            .context("no free slot for a started trajectory")?;
        self.trajectories.push(Some(Trajectory {
            slot: data_slot,
            frames: 0,
            actions: Vec::with_capacity(self.params.steps * 4),
            car_model: s0.car_model as u32,
        }));
        self.policies[slot] = Some(pol);
        self.running += 1;
        Ok(Some(s0))
    }

    fn begin(&mut self, env: &VecCarFollowing, fresh: &[Running]) -> Result<()> {
        for r in fresh {
            if let Some(t) = &mut self.trajectories[r.episode] {
                t.push_frame(
                    &mut self.images,
                    self.traj_bytes,
                    &env.observation(r.slot).rgb,
                )?;
            }
        }
        Ok(())
    }

    fn act(&mut self, step: ActStep<'_>) -> Result<()> {
        let env = step.env;
        for r in step.running {
            let state = env.core(r.slot).state().context("task has no state")?;
            let pol = self.policies[r.slot]
                .as_mut()
                .context("task has no data policy")?;
            step.actions[r.slot] = pol.act(env.observation(r.slot), state);
        }
        Ok(())
    }

    fn stepped(&mut self, env: &VecCarFollowing, steps: &[Stepped]) -> Result<()> {
        for s in steps {
            let (k, info) = (s.run.episode, &s.step.info);
            // A trajectory must survive all its steps (the last one may hit the horizon).
            let survived = !info.done
                || (info.t == self.params.steps
                    && info.termination.is_some_and(|r| !r.is_failure()));
            if !survived {
                if let Some(t) = self.trajectories[k].take() {
                    self.free.push(t.slot);
                }
            }
            if let Some(t) = &mut self.trajectories[k] {
                t.actions.extend_from_slice(&info.action);
                t.push_frame(
                    &mut self.images,
                    self.traj_bytes,
                    &env.observation(s.run.slot).rgb,
                )?;
            }
            if !s.ended {
                continue;
            }
            self.running -= 1;
            self.policies[s.run.slot] = None;
            if self.trajectories[k].is_some() {
                self.kept += 1;
                (self.ended)();
            } else {
                self.discarded += 1;
                let n = self.params.trajectories;
                if self.discarded > 10 * n + 100 {
                    bail!(
                        "the data policy loses the car too often ({} episodes discarded)",
                        self.discarded
                    );
                }
            }
        }
        Ok(())
    }

    fn cancelled(&self) -> bool {
        vs_dynamics::cancel::cancelled()
    }
}

/// Frames per extractor call when featurizing a data set (bounded memory, long batches).
pub const FEATURE_BATCH: usize = 64;

/// Raw (unstandardized) features of every frame of `ds` with `extractor`, in frame order, as
/// the data set stores them next to the images: batches of [`FEATURE_BATCH`] frames, one
/// extractor call each, converted to `dtype` batch by batch (so f16 storage never holds an
/// f32 copy of the whole set).
pub fn dataset_features(
    ds: &DynamicsDataset,
    extractor: &mut dyn FeatureExtractor,
    dtype: FeatureDtype,
    progress: Progress,
) -> Result<DatasetFeatures> {
    ds.check().context("data set to featurize")?;
    let (w, h) = (ds.width, ds.height);
    let (fh, fw) = extractor.map_size(w, h)?;
    let c = extractor.channels();
    let n_frames = ds.n_traj * (ds.horizon + 1);
    let plane = c * fh * fw;
    let mut data32: Vec<f32> = Vec::new();
    let mut data16: Vec<half::f16> = Vec::new();
    match dtype {
        FeatureDtype::F32 => data32.reserve_exact(n_frames * plane),
        FeatureDtype::F16 => data16.reserve_exact(n_frames * plane),
    }
    let mut out = vec![FeatureMaps::zeros(c, fh, fw); FEATURE_BATCH.min(n_frames)];
    let bar = progress.bar(n_frames as u64, "features");
    for (k, chunk) in ds.images.chunks(FEATURE_BATCH * w * h * 3).enumerate() {
        if vs_dynamics::cancel::cancelled() {
            return Err(vs_dynamics::DynamicsError::Cancelled.into());
        }
        let frames: Vec<&[u8]> = chunk.chunks_exact(w * h * 3).collect();
        let out = &mut out[..frames.len()];
        extractor.extract(&frames, w, h, out).with_context(|| {
            format!(
                "{} features of data set frames {}..{}",
                extractor.kind(),
                k * FEATURE_BATCH,
                k * FEATURE_BATCH + frames.len()
            )
        })?;
        for m in out.iter() {
            if m.shape() != (c, fh, fw) {
                bail!(
                    "the {} extractor returned {:?} maps, announced {:?}",
                    extractor.kind(),
                    m.shape(),
                    (c, fh, fw)
                );
            }
            match dtype {
                FeatureDtype::F32 => data32.extend_from_slice(&m.data),
                FeatureDtype::F16 => data16.extend(m.data.iter().map(|&v| half::f16::from_f32(v))),
            }
        }
        bar.inc(frames.len() as u64);
    }
    bar.finish_and_clear();
    Ok(DatasetFeatures {
        kind: extractor.kind().to_string(),
        channels: c,
        height: fh,
        width: fw,
        data: match dtype {
            FeatureDtype::F32 => FeatureData::F32(std::sync::Arc::new(data32)),
            FeatureDtype::F16 => FeatureData::F16(std::sync::Arc::new(data16)),
        },
    })
}
