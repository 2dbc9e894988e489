//! Feature maps at every resolution the deep extractors offer (issue 21: 32x32, 16x16, 8x8,
//! 4x4 pyramid bases): a data set's features, the model trained on them and a servo on them
//! round-trip through their files; the pyramid's base size is a property of the data set and
//! the model, and one of one resolution refuses the other.

mod common;

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vs_dynamics::dataset::{DatasetFeatures, FeatureData, FeatureDtype};
use vs_dynamics::features::{FeatureMaps, FeaturePyramid};
use vs_dynamics::train::{mean_loss, TransitionSet};
use vs_dynamics::{
    train_from_dataset, BoxMode, DynamicsDataset, ModelFile, ServoPolicy, Theta, TrainParams,
    Variant,
};

const SIZE: usize = 128;

fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("vs-resolution-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small data set of moving colour blobs: 4 trajectories of 6 steps.
fn dataset(rng: &mut ChaCha8Rng) -> DynamicsDataset {
    let (n_traj, horizon) = (4, 6);
    let mut images = Vec::new();
    let mut actions = Vec::new();
    for _ in 0..n_traj {
        let (mut cx, mut cy) = (rng.random_range(40.0..88.0), rng.random_range(40.0..88.0));
        for t in 0..=horizon {
            for y in 0..SIZE {
                for x in 0..SIZE {
                    let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                    let v = 40.0 + 200.0 * (-d2 / 400.0).exp();
                    images.extend_from_slice(&[v as u8, (v * 0.5) as u8, (255.0 - v) as u8]);
                }
            }
            if t < horizon {
                let u: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                cx += 4.0 * u[0] as f64;
                cy += 4.0 * u[1] as f64;
                actions.extend_from_slice(&u);
            }
        }
    }
    common::frames_dataset(n_traj, horizon, images, actions)
}

/// RGB block means at `base` x `base`: a stand-in extractor of that resolution.
fn block_means(img: &[u8], base: usize) -> FeatureMaps {
    let k = SIZE / base;
    let mut m = FeatureMaps::zeros(3, base, base);
    for y in 0..SIZE {
        for x in 0..SIZE {
            for c in 0..3 {
                m.data[(c * base + y / k) * base + x / k] +=
                    img[(y * SIZE + x) * 3 + c] as f32 / (k * k) as f32;
            }
        }
    }
    m
}

fn features_at(ds: &DynamicsDataset, base: usize) -> DatasetFeatures {
    let frames = ds.n_traj * (ds.horizon + 1);
    let data = (0..frames)
        .flat_map(|i| block_means(ds.image(i / (ds.horizon + 1), i % (ds.horizon + 1)), base).data)
        .collect();
    DatasetFeatures {
        kind: format!("test:blocks@{base}"),
        channels: 3,
        height: base,
        width: base,
        data: FeatureData::from_f32(data, FeatureDtype::F16),
    }
}

#[test]
fn data_model_and_servo_round_trip_at_every_pyramid_base() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut ds = dataset(&mut rng);
    let dir = scratch("bases");
    let params = TrainParams {
        iterations: 30,
        batch_size: 8,
        ..TrainParams::default()
    };
    let mut models = Vec::new();
    for base in [32, 16, 8, 4] {
        let feats = features_at(&ds, base);
        // The features file keeps its map size.
        let fp = dir.join(format!("features-{base}.safetensors"));
        feats.save(&fp, &BTreeMap::new()).unwrap();
        let back = DatasetFeatures::load(&fp).unwrap();
        assert_eq!(back, feats, "base {base}");
        assert_eq!((back.height, back.width), (base, base));
        ds.features = Some(back);
        // The model's pyramid starts at the data set's base: base, base/2, base/4.
        let (model, report) =
            train_from_dataset(&ds, &params, Variant::LocallyConnected, 3).unwrap();
        assert!(report.final_train_loss.is_finite());
        let want = vec![(base, base), (base / 2, base / 2), (base / 4, base / 4)];
        assert_eq!(model.dynamics.level_sizes(), want, "base {base}");
        let mp = dir.join(format!("model-{base}.safetensors"));
        model.save(&mp).unwrap();
        let loaded = ModelFile::load(&mp).unwrap();
        assert_eq!(loaded.dynamics.level_sizes(), want);
        assert_eq!(loaded.feature_kind, feats.kind);
        // A servo on that pyramid acts, and acts the same from the loaded file.
        let std = loaded.standardizer.clone().unwrap();
        let goal = FeaturePyramid::build(&feats.frame(0), &std, 3).unwrap();
        let y = FeaturePyramid::build(&feats.frame(3), &std, 3).unwrap();
        let mut a =
            ServoPolicy::from_model_file(&model, Theta::ones(model.dynamics.n_cl()), BoxMode::Clip)
                .unwrap();
        let mut b = ServoPolicy::from_model_file(&loaded, Theta::ones(9), BoxMode::Clip).unwrap();
        a.set_goal(&goal).unwrap();
        b.set_goal(&goal).unwrap();
        let (ua, ub) = (a.act(&y).unwrap(), b.act(&y).unwrap());
        assert_eq!(ua, ub, "base {base}");
        assert!(ua.iter().all(|v| v.is_finite() && v.abs() <= 1.0));
        models.push((base, loaded, y));
    }
    // A model of one resolution refuses a pyramid of another, naming both sizes.
    let (_, m16, _) = &models[1];
    let (_, _, y8) = &models[2];
    let mut s = ServoPolicy::from_model_file(m16, Theta::ones(9), BoxMode::Clip).unwrap();
    let e = s.set_goal(y8).unwrap_err().to_string();
    assert!(e.contains("16") && e.contains('8'), "{e}");
    // ... and so do the training and validation losses on transitions of another resolution.
    let data =
        TransitionSet::from_trajectories(vec![(vec![y8.clone(), y8.clone()], vec![[0.0; 4]])])
            .unwrap();
    let e = mean_loss(&m16.dynamics, &data, &[0], false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("16") && e.contains('8'), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
