//! The dynamics data set of SPEC section 1 (paper appendix C): trajectories of images and
//! normalized actions, optionally with precomputed features, as one safetensors file.
//!
//! | tensor | dtype | shape |
//! | --- | --- | --- |
//! | `images` | U8 | (N_traj, T+1, H, W, 3), RGB |
//! | `actions` | F32 | (N_traj, T, 4), normalized u in [-1, 1] |
//! | `car_models` | U32 | (N_traj), index of the car model of each trajectory |
//! | `features` | F32 or F16 | (N_traj, T+1, C, h, w), raw (unstandardized) features, optional |
//!
//! `__metadata__`: `format` = `vservo.dynamics_dataset`, `format_version`, `feature_kind`
//! (only with features), and every entry of [`DynamicsDataset::metadata`] under its own key
//! prefixed with `user.` (seed, car names, generator settings...).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use half::f16;
use safetensors::Dtype;

use crate::error::{invalid, shape_err, Result};
use crate::features::FeatureMaps;
use crate::io::{read_file, write, Reader, Tensor};
use crate::servo::ACTION_DIM;

/// Value of `__metadata__["format"]` in data-set files.
pub const DATASET_FORMAT: &str = "vservo.dynamics_dataset";
/// The data-set format version this build writes and reads.
pub const DATASET_FORMAT_VERSION: u32 = 1;

/// How raw feature values are stored in memory and on disk.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum FeatureDtype {
    /// 32-bit floats: exact (pixel block means are multiples of 1/16).
    #[default]
    F32,
    /// 16-bit floats: half the memory and disk, 11 significant bits (relative error <= 2^-11),
    /// what lets 512 deep channels x 10,000 frames train in 24 GB.
    F16,
}

/// Raw feature values, shared (cloning is cheap: training reads the data set's own buffer).
#[derive(Clone, Debug, PartialEq)]
pub enum FeatureData {
    F32(Arc<Vec<f32>>),
    F16(Arc<Vec<f16>>),
}

impl FeatureData {
    /// `values` stored as `dtype` (rounded to nearest when F16).
    pub fn from_f32(values: Vec<f32>, dtype: FeatureDtype) -> Self {
        match dtype {
            FeatureDtype::F32 => Self::F32(Arc::new(values)),
            FeatureDtype::F16 => {
                Self::F16(Arc::new(values.iter().map(|&v| f16::from_f32(v)).collect()))
            }
        }
    }

    /// The storage type.
    pub fn dtype(&self) -> FeatureDtype {
        match self {
            Self::F32(_) => FeatureDtype::F32,
            Self::F16(_) => FeatureDtype::F16,
        }
    }

    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::F16(v) => v.len(),
        }
    }

    /// True when there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Values `start..start + out.len()` as f32 into `out`.
    pub fn read_into(&self, start: usize, out: &mut [f32]) {
        match self {
            Self::F32(v) => out.copy_from_slice(&v[start..start + out.len()]),
            Self::F16(v) => {
                use half::slice::HalfFloatSliceExt;
                // Vectorized (F16C) when the CPU has it.
                v[start..start + out.len()].convert_to_f32_slice(out);
            }
        }
    }

    /// All values as f32.
    pub fn to_f32_vec(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.len()];
        self.read_into(0, &mut out);
        out
    }

    /// Index of the first non-finite value, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        match self {
            Self::F32(v) => v.iter().position(|x| !x.is_finite()),
            Self::F16(v) => v.iter().position(|x| !x.is_finite()),
        }
    }

    fn tensor(&self, shape: Vec<usize>) -> Tensor<'_> {
        match self {
            Self::F32(v) => Tensor::f32(shape, v),
            Self::F16(v) => Tensor::f16(shape, v),
        }
    }

    fn read(r: &Reader<'_>, name: &str, shape: &[usize]) -> Result<Self> {
        Ok(match r.dtype(name) {
            Some(Dtype::F16) => Self::F16(Arc::new(r.f16(name, shape)?)),
            _ => Self::F32(Arc::new(r.f32(name, shape)?)),
        })
    }
}

/// Precomputed raw features of every frame.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetFeatures {
    /// Extractor name, e.g. "efficientnet-lite0:block3".
    pub kind: String,
    /// Channels C.
    pub channels: usize,
    /// Map height h.
    pub height: usize,
    /// Map width w.
    pub width: usize,
    /// (N_traj, T+1, C, h, w) values, frame after frame.
    pub data: FeatureData,
}

/// Value of `__metadata__["format"]` in feature files (a data set's features, cached apart
/// from its images so that one set of images serves every extractor).
pub const FEATURES_FORMAT: &str = "vservo.dataset_features";

impl DatasetFeatures {
    /// Number of frames these features cover.
    pub fn n_frames(&self) -> usize {
        self.data
            .len()
            .checked_div(self.channels * self.height * self.width)
            .unwrap_or(0)
    }

    /// Raw features of frame `i` (frames in data-set order).
    pub fn frame(&self, i: usize) -> FeatureMaps {
        let plane = self.channels * self.height * self.width;
        let mut data = vec![0.0; plane];
        self.data.read_into(i * plane, &mut data);
        FeatureMaps {
            channels: self.channels,
            height: self.height,
            width: self.width,
            data,
        }
    }

    fn check(&self) -> Result<()> {
        let plane = self.channels * self.height * self.width;
        if let Some(i) = self.data.first_non_finite() {
            return Err(invalid(
                format!("{} features", self.kind),
                format!("value #{i} is not finite"),
            ));
        }
        if plane == 0 || self.data.is_empty() || self.data.len() % plane != 0 {
            return Err(shape_err(
                format!(
                    "dataset features ({} x {} x {} per frame)",
                    self.channels, self.height, self.width
                ),
                format!("a positive multiple of {plane}"),
                self.data.len(),
            ));
        }
        Ok(())
    }

    /// Write to `path` atomically: tensor `features` (frames, C, h, w) plus `feature_kind` and
    /// the free-form `provenance` entries as `user.<key>` metadata.
    pub fn save(
        &self,
        path: impl AsRef<Path>,
        provenance: &BTreeMap<String, String>,
    ) -> Result<()> {
        self.check()?;
        let mut meta = HashMap::from([
            ("format".to_string(), FEATURES_FORMAT.to_string()),
            (
                "format_version".to_string(),
                DATASET_FORMAT_VERSION.to_string(),
            ),
            ("feature_kind".to_string(), self.kind.clone()),
        ]);
        for (k, v) in provenance {
            meta.insert(format!("user.{k}"), v.clone());
        }
        let shape = vec![self.n_frames(), self.channels, self.height, self.width];
        write(
            path.as_ref(),
            vec![("features".to_string(), self.data.tensor(shape))],
            meta,
        )
    }

    /// Read a file written by [`DatasetFeatures::save`].
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        read_file(path, FEATURES_FORMAT, DATASET_FORMAT_VERSION, |r| {
            let shape = r.required_shape("features")?;
            if shape.len() != 4 || shape.contains(&0) {
                return Err(r.shape_err("features", vec![0, 0, 32, 32], shape));
            }
            let f = Self {
                kind: r.meta("feature_kind")?.to_string(),
                channels: shape[1],
                height: shape[2],
                width: shape[3],
                data: FeatureData::read(r, "features", &shape)?,
            };
            f.check().map_err(|e| r.header_err(e.to_string()))?;
            Ok(f)
        })
    }
}

/// Trajectories of (image, action) for learning the dynamics.
#[derive(Clone, Debug, PartialEq)]
pub struct DynamicsDataset {
    /// Number of trajectories N.
    pub n_traj: usize,
    /// Steps per trajectory T (each has T+1 frames).
    pub horizon: usize,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
    /// RGB frames, (N, T+1, H, W, 3).
    pub images: Vec<u8>,
    /// Normalized actions, (N, T, 4).
    pub actions: Vec<f32>,
    /// Car model index per trajectory, (N).
    pub car_models: Vec<u32>,
    /// Optional precomputed raw features.
    pub features: Option<DatasetFeatures>,
    /// Free-form provenance (seed, car names, ...), stored as `user.<key>` metadata.
    pub metadata: BTreeMap<String, String>,
}

impl DynamicsDataset {
    /// Check every buffer length against (N, T, H, W) and that actions are finite.
    pub fn check(&self) -> Result<()> {
        let (n, t, h, w) = (self.n_traj, self.horizon, self.height, self.width);
        if n == 0 || t == 0 || h == 0 || w == 0 {
            return Err(invalid(
                "dataset",
                format!("sizes N={n}, T={t}, H={h}, W={w} must be positive"),
            ));
        }
        if self.images.len() != n * (t + 1) * h * w * 3 {
            return Err(shape_err(
                format!("dataset images (N={n}, T+1={}, {h}x{w}x3)", t + 1),
                n * (t + 1) * h * w * 3,
                self.images.len(),
            ));
        }
        if self.actions.len() != n * t * ACTION_DIM {
            return Err(shape_err(
                format!("dataset actions (N={n}, T={t}, 4)"),
                n * t * ACTION_DIM,
                self.actions.len(),
            ));
        }
        if let Some(i) = self.actions.iter().position(|a| !a.is_finite()) {
            return Err(invalid(
                "dataset actions",
                format!("value #{i} is {}", self.actions[i]),
            ));
        }
        if self.car_models.len() != n {
            return Err(shape_err(
                "dataset car_models (one per trajectory)",
                n,
                self.car_models.len(),
            ));
        }
        if let Some(f) = &self.features {
            if let Some(i) = f.data.first_non_finite() {
                return Err(invalid(
                    "dataset features",
                    format!("value #{i} is not finite"),
                ));
            }
            let want = n * (t + 1) * f.channels * f.height * f.width;
            if f.channels == 0 || f.height == 0 || f.width == 0 || f.data.len() != want {
                return Err(shape_err(
                    format!(
                        "dataset features (N={n}, T+1={}, C={}, {}x{})",
                        t + 1,
                        f.channels,
                        f.height,
                        f.width
                    ),
                    want,
                    f.data.len(),
                ));
            }
        }
        Ok(())
    }

    /// Append `other`'s trajectories after this set's (a round of data aggregation): the
    /// frame size and steps per trajectory must agree, and so must the features (both
    /// absent, or of the same extractor, map size and storage type). The metadata is this
    /// set's.
    pub fn append(&mut self, other: &DynamicsDataset) -> Result<()> {
        self.check()?;
        other.check()?;
        let shape = |d: &DynamicsDataset| (d.horizon, d.height, d.width);
        if shape(self) != shape(other) {
            return Err(invalid(
                "appended data set",
                format!(
                    "T={}, {}x{} images, this set's are T={}, {}x{}",
                    other.horizon, other.height, other.width, self.horizon, self.height, self.width
                ),
            ));
        }
        match (&self.features, &other.features) {
            (None, None) => {}
            (Some(a), Some(b)) => {
                let key = |f: &DatasetFeatures| {
                    (
                        f.kind.clone(),
                        f.channels,
                        f.height,
                        f.width,
                        f.data.dtype(),
                    )
                };
                if key(a) != key(b) {
                    return Err(invalid(
                        "appended data set's features",
                        format!(
                            "{:?} ({} channels, {}x{}, {:?}), this set's are {:?} ({} channels, {}x{}, {:?})",
                            b.kind, b.channels, b.height, b.width, b.data.dtype(),
                            a.kind, a.channels, a.height, a.width, a.data.dtype()
                        ),
                    ));
                }
            }
            _ => {
                return Err(invalid(
                    "appended data set's features",
                    "one set has features and the other not",
                ))
            }
        }
        // Checked: nothing below fails. The features grow in place unless shared.
        if let (Some(a), Some(b)) = (&mut self.features, &other.features) {
            match (&mut a.data, &b.data) {
                (FeatureData::F32(x), FeatureData::F32(y)) => Arc::make_mut(x).extend_from_slice(y),
                (FeatureData::F16(x), FeatureData::F16(y)) => Arc::make_mut(x).extend_from_slice(y),
                _ => unreachable!("the storage types were compared above"),
            }
        }
        self.n_traj += other.n_traj;
        self.images.extend_from_slice(&other.images);
        self.actions.extend_from_slice(&other.actions);
        self.car_models.extend_from_slice(&other.car_models);
        self.check()
    }

    /// Frame `t` (0..=T) of trajectory `n`, H x W x 3 bytes.
    pub fn image(&self, n: usize, t: usize) -> &[u8] {
        let sz = self.height * self.width * 3;
        let i = n * (self.horizon + 1) + t;
        &self.images[i * sz..(i + 1) * sz]
    }

    /// Action `t` (0..T) of trajectory `n`.
    pub fn action(&self, n: usize, t: usize) -> [f32; ACTION_DIM] {
        let i = (n * self.horizon + t) * ACTION_DIM;
        std::array::from_fn(|j| self.actions[i + j])
    }

    /// Raw features of frame `t` of trajectory `n`, if the data set has them.
    pub fn feature_maps(&self, n: usize, t: usize) -> Option<FeatureMaps> {
        let f = self.features.as_ref()?;
        Some(f.frame(n * (self.horizon + 1) + t))
    }

    /// Write to `path` atomically.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        self.check()?;
        let (n, t, h, w) = (self.n_traj, self.horizon, self.height, self.width);
        let mut tensors = vec![
            (
                "images".to_string(),
                Tensor::u8(vec![n, t + 1, h, w, 3], &self.images),
            ),
            (
                "actions".to_string(),
                Tensor::f32(vec![n, t, ACTION_DIM], &self.actions),
            ),
            (
                "car_models".to_string(),
                Tensor::u32(vec![n], &self.car_models),
            ),
        ];
        let mut meta = HashMap::from([
            ("format".to_string(), DATASET_FORMAT.to_string()),
            (
                "format_version".to_string(),
                DATASET_FORMAT_VERSION.to_string(),
            ),
        ]);
        if let Some(f) = &self.features {
            tensors.push((
                "features".to_string(),
                f.data.tensor(vec![n, t + 1, f.channels, f.height, f.width]),
            ));
            meta.insert("feature_kind".into(), f.kind.clone());
        }
        for (k, v) in &self.metadata {
            meta.insert(format!("user.{k}"), v.clone());
        }
        write(path, tensors, meta)
    }

    /// Read a data set written by [`DynamicsDataset::save`] (or by Python with the same layout).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        read_file(path, DATASET_FORMAT, DATASET_FORMAT_VERSION, |r| {
            let shape = r.required_shape("images")?;
            if shape.len() != 5 || shape[1] < 2 || shape[4] != 3 {
                return Err(r.shape_err(
                    "images",
                    vec![shape.first().copied().unwrap_or(0), 0, 0, 0, 3],
                    shape,
                ));
            }
            let (n, t, h, w) = (shape[0], shape[1] - 1, shape[2], shape[3]);
            let images = r.u8("images", &shape)?;
            let actions = r.f32("actions", &[n, t, ACTION_DIM])?;
            let car_models = r.u32("car_models", &[n])?;
            let features = if r.has("features") {
                let fs = r.shape("features").unwrap_or_default();
                if fs.len() != 5 || fs[0] != n || fs[1] != t + 1 {
                    return Err(r.shape_err(
                        "features",
                        vec![n, t + 1, fs.get(2).copied().unwrap_or(0), 32, 32],
                        fs,
                    ));
                }
                let kind = r.meta("feature_kind")?.to_string();
                Some(DatasetFeatures {
                    kind,
                    channels: fs[2],
                    height: fs[3],
                    width: fs[4],
                    data: FeatureData::read(r, "features", &fs)?,
                })
            } else {
                None
            };
            let metadata = r
                .metadata
                .iter()
                .filter_map(|(k, v)| k.strip_prefix("user.").map(|k| (k.to_string(), v.clone())))
                .collect();
            let d = Self {
                n_traj: n,
                horizon: t,
                height: h,
                width: w,
                images,
                actions,
                car_models,
                features,
                metadata,
            };
            d.check().map_err(|e| r.header_err(e.to_string()))?;
            Ok(d)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::DynamicsError;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn small(with_features: bool) -> DynamicsDataset {
        let mut rng = ChaCha8Rng::seed_from_u64(40);
        let (n, t, h, w) = (3, 4, 64, 32);
        DynamicsDataset {
            n_traj: n,
            horizon: t,
            height: h,
            width: w,
            images: (0..n * (t + 1) * h * w * 3).map(|_| rng.random()).collect(),
            actions: (0..n * t * 4)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            car_models: vec![0, 4, 2],
            features: with_features.then(|| DatasetFeatures {
                kind: "test_kind".into(),
                channels: 2,
                height: 8,
                width: 8,
                data: FeatureData::from_f32(
                    (0..n * (t + 1) * 2 * 64).map(|_| rng.random()).collect(),
                    FeatureDtype::F32,
                ),
            }),
            metadata: BTreeMap::from([("seed".to_string(), "7".to_string())]),
        }
    }

    /// Appending puts the other set's trajectories after this one's, frames, actions, car
    /// models and features alike, and refuses sets of another shape or other features.
    #[test]
    fn append_concatenates_trajectories_and_refuses_other_shapes_and_features() {
        let (a, b) = (small(true), {
            let mut b = small(true);
            b.images.iter_mut().for_each(|x| *x = x.wrapping_add(1));
            b.car_models = vec![1, 1, 3];
            b
        });
        let mut ab = a.clone();
        ab.append(&b).unwrap();
        assert_eq!(ab.n_traj, 6);
        for n in 0..3 {
            for t in 0..=a.horizon {
                assert_eq!(ab.image(n, t), a.image(n, t));
                assert_eq!(ab.image(3 + n, t), b.image(n, t));
            }
            for t in 0..a.horizon {
                assert_eq!(ab.action(3 + n, t), b.action(n, t));
            }
        }
        assert_eq!(ab.car_models, vec![0, 4, 2, 1, 1, 3]);
        let (fa, fb, fab) = (
            a.features.as_ref().unwrap().data.to_f32_vec(),
            b.features.as_ref().unwrap().data.to_f32_vec(),
            ab.features.as_ref().unwrap().data.to_f32_vec(),
        );
        assert_eq!(fab, [fa, fb].concat());
        assert_eq!(ab.metadata, a.metadata);

        let refused = |b: DynamicsDataset, what: &str| {
            let mut x = a.clone();
            let e = x.append(&b).expect_err(what).to_string();
            assert_eq!(x, a, "{what}: a refused append changed the set");
            e
        };
        let mut longer = small(false);
        longer.horizon = 2;
        longer.images.truncate(3 * 3 * 64 * 32 * 3);
        longer.actions.truncate(3 * 2 * 4);
        refused(longer, "another T");
        assert!(refused(small(false), "no features").contains("features"));
        let mut other = small(true);
        other.features.as_mut().unwrap().kind = "other".into();
        let e = refused(other, "other features");
        assert!(e.contains("other") && e.contains("test_kind"), "{e}");
        let mut f16 = small(true);
        let f = f16.features.as_mut().unwrap();
        f.data = FeatureData::from_f32(f.data.to_f32_vec(), FeatureDtype::F16);
        refused(f16, "f16 features");
    }

    #[test]
    fn dataset_round_trips_and_rejects_bad_files() {
        let dir = std::env::temp_dir().join(format!("vs-dynamics-ds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for feats in [false, true] {
            let d = small(feats);
            let p = dir.join(format!("ds-{feats}.safetensors"));
            d.save(&p).unwrap();
            let back = DynamicsDataset::load(&p).unwrap();
            assert_eq!(back, d);
            assert_eq!(back.action(2, 3), d.action(2, 3));
            assert_eq!(back.image(1, 4)[..10], d.image(1, 4)[..10]);
            let bytes = std::fs::read(&p).unwrap();
            let t = dir.join("ds-trunc.safetensors");
            std::fs::write(&t, &bytes[..bytes.len() / 2]).unwrap();
            let e = DynamicsDataset::load(&t).unwrap_err();
            assert!(matches!(e, DynamicsError::Corrupt { .. }), "{e}");
        }
        // A feature cache of another format version is refused, not misread.
        let f = small(true).features.unwrap();
        let fp = dir.join("features.safetensors");
        f.save(&fp, &BTreeMap::new()).unwrap();
        assert_eq!(DatasetFeatures::load(&fp).unwrap(), f);
        let v99 = dir.join("features-v99.safetensors");
        let patched = crate::model::tests::patch_header(&std::fs::read(&fp).unwrap(), |meta| {
            meta.insert("format_version".into(), "99".into());
        });
        std::fs::write(&v99, patched).unwrap();
        assert!(matches!(
            DatasetFeatures::load(&v99).unwrap_err(),
            DynamicsError::Version { found: 99, .. }
        ));
        let mut bad = small(false);
        bad.actions.pop();
        assert!(bad.save(dir.join("bad.safetensors")).is_err());
        // A model file is not a data set.
        let m = crate::model::ModelFile {
            feature_kind: "pixels".into(),
            dynamics: crate::bilinear::BilinearDynamics::zeros(
                1,
                &[(2, 2)],
                crate::bilinear::Variant::LocallyConnected,
                1,
            )
            .unwrap(),
            standardizer: None,
        };
        let mp = dir.join("model.safetensors");
        m.save(&mp).unwrap();
        assert!(matches!(
            DynamicsDataset::load(&mp).unwrap_err(),
            DynamicsError::Header { .. }
        ));
    }
}
