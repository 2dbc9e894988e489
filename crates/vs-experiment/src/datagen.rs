//! The dynamics data set (SPEC section 1, paper appendix C): trajectories of the hand-coded
//! data policy around cars of a set, as images and normalized actions.

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use vs_dynamics::dataset::{DatasetFeatures, DynamicsDataset, FeatureData, FeatureDtype};
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::features::FeatureMaps;
use vs_sim::cars::car_models;
use vs_sim::policy::{DataPolicy, Policy};
use vs_sim::task::TaskParams;
use vs_sim::vec_env::VecCarFollowing;

use vs_fqi::Progress;

pub use crate::config::DataParams;

/// Roll out the data policy and collect full-length trajectories. An episode that the task
/// ends early (the car left the view or came too close) is discarded and replaced by the
/// next seed, so every trajectory has exactly `steps` actions and `steps + 1` images; the
/// number discarded is recorded in the data set's metadata. Features are not computed here:
/// [`dataset_features`] adds those of any extractor.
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
    let frame_bytes = w * h * 3;
    let n = params.trajectories;
    let mut images = Vec::with_capacity(n * (params.steps + 1) * frame_bytes);
    let mut actions = Vec::with_capacity(n * params.steps * 4);
    let mut models = Vec::with_capacity(n);
    let mut next_seed = params.seed;
    let mut discarded = 0usize;
    let bar = progress.bar(n as u64, "dynamics data");
    while models.len() < n {
        let batch = (n - models.len()).min(env.len());
        let seeds: Vec<u64> = (0..batch).map(|k| next_seed + k as u64).collect();
        next_seed += batch as u64;
        let mut policies = Vec::with_capacity(batch);
        let mut states = Vec::with_capacity(batch);
        for (i, &seed) in seeds.iter().enumerate() {
            let mut pol = DataPolicy::new(params.policy.clone(), task, seed);
            let s0 = env.initial_state(params.cars, seed)?;
            let s0 = pol.start(s0, env.core(i));
            states.push((i, s0));
            policies.push(pol);
        }
        env.reset_at(states)?;
        let mut traj_img: Vec<Vec<u8>> =
            (0..batch).map(|i| env.observation(i).rgb.clone()).collect();
        let mut traj_act: Vec<Vec<f32>> = vec![Vec::with_capacity(params.steps * 4); batch];
        let mut ok = vec![true; batch];
        let mut acts = vec![[0.0f32; 4]; env.len()];
        for t in 0..params.steps {
            if vs_dynamics::cancel::cancelled() {
                return Err(vs_dynamics::DynamicsError::Cancelled.into());
            }
            for i in 0..batch {
                if ok[i] {
                    let state = env.core(i).state().context("task has no state")?.clone();
                    acts[i] = policies[i].act(env.observation(i), &state);
                }
            }
            let steps = env.step(&acts)?.to_vec();
            for i in 0..batch {
                if !ok[i] {
                    continue;
                }
                let s = &steps[i];
                // A trajectory must survive all its steps (the last one may hit the horizon).
                if s.info.done
                    && !(t + 1 == params.steps
                        && s.info.termination.is_some_and(|r| !r.is_failure()))
                {
                    ok[i] = false;
                    continue;
                }
                traj_act[i].extend_from_slice(&s.info.action);
                traj_img[i].extend_from_slice(&env.observation(i).rgb);
            }
        }
        for i in 0..batch {
            if !ok[i] {
                discarded += 1;
                continue;
            }
            if models.len() == n {
                break;
            }
            images.extend_from_slice(&traj_img[i]);
            actions.extend_from_slice(&traj_act[i]);
            models.push(env.core(i).state().context("task has no state")?.car_model as u32);
            bar.inc(1);
        }
        if discarded > 10 * n + 100 {
            bail!("the data policy loses the car too often ({discarded} episodes discarded)");
        }
    }
    bar.finish_and_clear();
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
