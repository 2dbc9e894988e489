//! The trained-model file: what an onboard controller loads (SPEC section 4).
//!
//! A safetensors file (readable from Python with `safetensors.numpy.load_file`):
//!
//! | tensor | dtype | shape |
//! | --- | --- | --- |
//! | `level{l}.w` | F32 | locally connected (C, H, 5, n_f, n_f, W); fully connected (C, HW, 5, HW) |
//! | `level{l}.b` | F32 | locally connected (C, H, 5, W); fully connected (C, HW, 5) |
//! | `standardizer.mean`, `standardizer.std` | F32 | (C) — only when standardization is on |
//!
//! Axis "5" is the term t: 0 = drift (W_c0, B_c0), t = j + 1 for action component j
//! (see [`crate::bilinear`]). `__metadata__` holds `format` = `vservo.dynamics_model`,
//! `format_version`, and `header`, a JSON [`ModelHeader`] (feature kind, levels, n_f,
//! variant, channels, standardization, layouts).

use std::collections::HashMap;
use std::path::Path;

use crate::bilinear::{BilinearDynamics, LevelModel, Variant, N_TERMS};
use crate::error::{DynamicsError, Result};
use crate::features::Standardizer;
use crate::io::{read_file, write, Tensor};

/// Value of `__metadata__["format"]` in model files.
pub const MODEL_FORMAT: &str = "vservo.dynamics_model";
/// The model-file format version this build writes and reads.
pub const MODEL_FORMAT_VERSION: u32 = 1;

/// The JSON header stored in `__metadata__["header"]`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelHeader {
    /// Format version ([`MODEL_FORMAT_VERSION`]).
    pub format_version: u32,
    /// Feature extractor, e.g. "pixels" or "vgg16_conv4_3".
    pub feature_kind: String,
    /// Channels C.
    pub channels: usize,
    /// (H, W) per pyramid level, finest first.
    pub levels: Vec<(usize, usize)>,
    /// Neighbourhood size (0 for fully connected).
    pub n_f: usize,
    /// "locally_connected" or "fully_connected".
    pub variant: String,
    /// Whether `standardizer.*` tensors are present.
    pub standardization: bool,
    /// Axis names of `level{l}.w`.
    pub w_layout: String,
    /// Axis names of `level{l}.b`.
    pub b_layout: String,
}

/// A trained model with everything needed to turn raw features into servo actions.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelFile {
    /// Feature extractor this model was trained on ("pixels", ...).
    pub feature_kind: String,
    /// The bilinear dynamics.
    pub dynamics: BilinearDynamics,
    /// Per-channel standardization of raw features (None: features arrive standardized).
    pub standardizer: Option<Standardizer>,
}

fn layouts(v: Variant) -> (&'static str, &'static str) {
    match v {
        Variant::LocallyConnected => ("C,H,T,DY,DX,W", "C,H,T,W"),
        Variant::FullyConnected => ("C,P,T,Q", "C,P,T"),
    }
}

fn shapes(v: Variant, c: usize, (h, w): (usize, usize), nf: usize) -> (Vec<usize>, Vec<usize>) {
    match v {
        Variant::LocallyConnected => (vec![c, h, N_TERMS, nf, nf, w], vec![c, h, N_TERMS, w]),
        Variant::FullyConnected => (vec![c, h * w, N_TERMS, h * w], vec![c, h * w, N_TERMS]),
    }
}

impl ModelFile {
    /// The header that [`ModelFile::save`] writes.
    pub fn header(&self) -> ModelHeader {
        let (w_layout, b_layout) = layouts(self.dynamics.variant);
        ModelHeader {
            format_version: MODEL_FORMAT_VERSION,
            feature_kind: self.feature_kind.clone(),
            channels: self.dynamics.channels,
            levels: self.dynamics.level_sizes(),
            n_f: self.dynamics.n_f,
            variant: self.dynamics.variant.as_str().to_string(),
            standardization: self.standardizer.is_some(),
            w_layout: w_layout.to_string(),
            b_layout: b_layout.to_string(),
        }
    }

    /// Check that the parts agree (channel counts, buffer sizes, finite standardizer).
    pub fn check(&self) -> Result<()> {
        self.dynamics.check()?;
        if let Some(s) = &self.standardizer {
            s.check_for(
                self.dynamics.channels,
                "standardizer channels (= model channels)",
            )?;
        }
        Ok(())
    }

    /// Write the model to `path` atomically (temporary file in the same directory + rename).
    /// A model that fails [`ModelFile::check`] is refused before anything is written.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        self.check()?;
        self.write_unchecked(path)
    }

    /// The file format of [`ModelFile::save`], without the checks (tests make bad files).
    fn write_unchecked(&self, path: &Path) -> Result<()> {
        let d = &self.dynamics;
        let mut tensors = Vec::new();
        for (l, lvl) in d.levels.iter().enumerate() {
            let (ws, bs) = shapes(d.variant, d.channels, (lvl.height, lvl.width), d.n_f);
            tensors.push((format!("level{l}.w"), Tensor::f32(ws, &lvl.w)));
            tensors.push((format!("level{l}.b"), Tensor::f32(bs, &lvl.b)));
        }
        if let Some(s) = &self.standardizer {
            tensors.push((
                "standardizer.mean".into(),
                Tensor::f32(vec![s.channels()], &s.mean),
            ));
            tensors.push((
                "standardizer.std".into(),
                Tensor::f32(vec![s.channels()], &s.std),
            ));
        }
        let header = serde_json::to_string(&self.header()).map_err(|e| DynamicsError::Header {
            path: path.to_path_buf(),
            why: format!("cannot encode header: {e}"),
        })?;
        let meta = HashMap::from([
            ("format".to_string(), MODEL_FORMAT.to_string()),
            (
                "format_version".to_string(),
                MODEL_FORMAT_VERSION.to_string(),
            ),
            ("header".to_string(), header),
        ]);
        write(path, tensors, meta)
    }

    /// Read a model written by [`ModelFile::save`]. Every problem names the file and, where it
    /// applies, the tensor and the expected vs found shape.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        read_file(path, MODEL_FORMAT, MODEL_FORMAT_VERSION, |r| {
            let version = MODEL_FORMAT_VERSION;
            let h: ModelHeader = serde_json::from_str(r.meta("header")?)
                .map_err(|e| r.header_err(format!("header is not valid JSON: {e}")))?;
            if h.format_version != version {
                return Err(r.header_err(format!(
                    "header version {} differs from format_version {version}",
                    h.format_version
                )));
            }
            let variant = Variant::parse(&h.variant).map_err(|e| r.header_err(e.to_string()))?;
            // The whole layout (a pyramid, n_f, sizes without overflow) is checked before any
            // tensor is read, and each tensor must then have exactly the shape the header implies,
            // so a corrupt header can neither index out of bounds later nor ask for a huge buffer.
            let (n_f, _) = BilinearDynamics::check_layout(h.channels, &h.levels, variant, h.n_f)
                .map_err(|e| r.header_err(format!("levels {:?}: {e}", h.levels)))?;
            let mut levels = Vec::with_capacity(h.levels.len());
            for (l, &(height, width)) in h.levels.iter().enumerate() {
                let (ws, bs) = shapes(variant, h.channels, (height, width), n_f);
                levels.push(LevelModel {
                    height,
                    width,
                    w: r.f32_finite(&format!("level{l}.w"), &ws)?,
                    b: r.f32_finite(&format!("level{l}.b"), &bs)?,
                });
            }
            let dynamics = BilinearDynamics {
                variant,
                n_f,
                channels: h.channels,
                levels,
            };
            let standardizer = if h.standardization {
                let s = Standardizer {
                    mean: r.f32_finite("standardizer.mean", &[h.channels])?,
                    std: r.f32_finite("standardizer.std", &[h.channels])?,
                };
                s.check().map_err(|e| r.header_err(e.to_string()))?;
                Some(s)
            } else {
                None
            };
            let m = Self {
                feature_kind: h.feature_kind,
                dynamics,
                standardizer,
            };
            m.check().map_err(|e| r.header_err(e.to_string()))?;
            Ok(m)
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn model(v: Variant) -> ModelFile {
        let mut rng = ChaCha8Rng::seed_from_u64(30);
        let mut d = BilinearDynamics::glorot(3, &[(8, 8), (4, 4), (2, 2)], v, 5, &mut rng).unwrap();
        for l in &mut d.levels {
            for b in &mut l.b {
                *b = rng.random();
            }
        }
        ModelFile {
            feature_kind: "pixels".into(),
            dynamics: d,
            standardizer: Some(Standardizer {
                mean: vec![100.5, 90.25, 80.125],
                std: vec![50.0, 40.0, 1.0e-3],
            }),
        }
    }

    /// `m` saves (to the temporary file `name`) and loads back equal.
    fn assert_round_trips(m: &ModelFile, name: &str) {
        let p = tmp(name);
        m.save(&p).unwrap();
        assert_eq!(&ModelFile::load(&p).unwrap(), m);
    }

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("vs-dynamics-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    #[test]
    fn save_load_round_trips_bitwise() {
        for v in [Variant::LocallyConnected, Variant::FullyConnected] {
            let m = model(v);
            // A directory of its own, so other tests' temporary files cannot show up in it.
            let dir = std::env::temp_dir().join(format!(
                "vs-dynamics-roundtrip-{}-{}",
                std::process::id(),
                v.as_str()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            let p = dir.join("model.safetensors");
            m.save(&p).unwrap();
            let back = ModelFile::load(&p).unwrap();
            assert_eq!(back, m);
            let bits = |m: &ModelFile| -> Vec<u32> {
                m.dynamics
                    .levels
                    .iter()
                    .flat_map(|l| l.w.iter().chain(&l.b))
                    .map(|x| x.to_bits())
                    .collect()
            };
            assert_eq!(bits(&back), bits(&m));
            // Saving again over the same path works (atomic replace) and still loads the same.
            back.save(&p).unwrap();
            assert_eq!(ModelFile::load(&p).unwrap(), m);
            // No temporary files are left next to the model.
            let n = std::fs::read_dir(p.parent().unwrap())
                .unwrap()
                .filter(|e| {
                    e.as_ref()
                        .unwrap()
                        .path()
                        .to_string_lossy()
                        .contains(".tmp")
                })
                .count();
            assert_eq!(n, 0);
        }
        let mut m = model(Variant::LocallyConnected);
        m.standardizer = None;
        assert_round_trips(&m, "model-nostd.safetensors");
    }

    #[test]
    fn truncated_corrupt_and_wrong_files_are_clear_errors() {
        let m = model(Variant::LocallyConnected);
        let p = tmp("model-ok.safetensors");
        m.save(&p).unwrap();
        let bytes = std::fs::read(&p).unwrap();

        let t = tmp("model-truncated.safetensors");
        std::fs::write(&t, &bytes[..bytes.len() - 100]).unwrap();
        let e = ModelFile::load(&t).unwrap_err();
        assert!(matches!(e, DynamicsError::Corrupt { .. }), "{e}");
        assert!(e.to_string().contains("model-truncated.safetensors"), "{e}");

        std::fs::write(&t, &bytes[..5]).unwrap();
        assert!(matches!(
            ModelFile::load(&t).unwrap_err(),
            DynamicsError::Corrupt { .. }
        ));

        let missing = tmp("does-not-exist.safetensors");
        assert!(matches!(
            ModelFile::load(&missing).unwrap_err(),
            DynamicsError::Io { .. }
        ));

        // A file whose header claims a different layout than its tensors: wrong shape.
        let mut other = m.clone();
        other.dynamics =
            BilinearDynamics::zeros(3, &[(8, 8), (4, 4), (2, 2)], Variant::LocallyConnected, 3)
                .unwrap();
        let q = tmp("model-nf3.safetensors");
        other.save(&q).unwrap();
        let hdr = serde_json::to_string(&m.header()).unwrap();
        let patched = patch_header(&std::fs::read(&q).unwrap(), |meta| {
            meta.insert("header".into(), hdr.clone().into());
        });
        std::fs::write(&q, patched).unwrap();
        let e = ModelFile::load(&q).unwrap_err();
        match &e {
            DynamicsError::TensorShape {
                tensor,
                expected,
                found,
                ..
            } => {
                assert_eq!(tensor, "level0.w");
                assert_eq!(expected, &vec![3, 8, 5, 5, 5, 8]);
                assert_eq!(found, &vec![3, 8, 5, 3, 3, 8]);
            }
            other => panic!("expected a shape error, got {other}"),
        }
        assert!(e.to_string().contains("level0.w"));

        // Wrong version.
        let v = tmp("model-v99.safetensors");
        std::fs::write(
            &v,
            patch_header(&bytes, |meta| {
                meta.insert("format_version".into(), "99".into());
            }),
        )
        .unwrap();
        assert!(matches!(
            ModelFile::load(&v).unwrap_err(),
            DynamicsError::Version {
                found: 99,
                supported: 1,
                ..
            }
        ));

        // Missing tensor.
        let mut no_std = m.clone();
        no_std.standardizer = None;
        let s = tmp("model-missing.safetensors");
        no_std.save(&s).unwrap();
        let with_std_hdr = serde_json::to_string(&m.header()).unwrap();
        std::fs::write(
            &s,
            patch_header(&std::fs::read(&s).unwrap(), |meta| {
                meta.insert("header".into(), with_std_hdr.clone().into());
            }),
        )
        .unwrap();
        let e = ModelFile::load(&s).unwrap_err();
        assert!(
            matches!(&e, DynamicsError::MissingTensor { tensor, .. } if tensor == "standardizer.mean"),
            "{e}"
        );
    }

    /// A model that skips the layout checks of `BilinearDynamics::zeros`.
    fn raw_model(sizes: &[(usize, usize)], nf: usize) -> ModelFile {
        let levels = sizes
            .iter()
            .map(|&(h, w)| LevelModel {
                height: h,
                width: w,
                w: vec![0.01; 3 * h * N_TERMS * nf * nf * w],
                b: vec![0.0; 3 * h * w * N_TERMS],
            })
            .collect();
        ModelFile {
            feature_kind: "pixels".into(),
            dynamics: BilinearDynamics {
                variant: Variant::LocallyConnected,
                n_f: nf,
                channels: 3,
                levels,
            },
            standardizer: Some(Standardizer::identity(3)),
        }
    }

    #[test]
    fn load_rejects_level_sizes_that_are_not_a_pyramid() {
        // Tensors consistent with their header, but the levels are not halvings: the servo's
        // pyramid pooling would index out of bounds on such a "loadable" file.
        for sizes in [
            vec![(32, 32), (32, 32)],
            vec![(32, 32), (16, 8)],
            vec![(8, 8), (4, 4), (1, 1)],
            vec![(9, 9), (4, 4)],
        ] {
            let m = raw_model(&sizes, 1);
            let p = tmp(&format!(
                "model-levels-{}x{}.safetensors",
                sizes[1].0, sizes[1].1
            ));
            m.write_unchecked(&p).unwrap();
            let e = ModelFile::load(&p).unwrap_err();
            assert!(matches!(e, DynamicsError::Header { .. }), "{sizes:?}: {e}");
            let msg = e.to_string();
            assert!(
                msg.contains("half") && msg.contains(&p.display().to_string()),
                "{msg}"
            );
            // and such a model cannot be saved either
            assert!(m.save(tmp("model-levels-refused.safetensors")).is_err());
            assert!(!tmp("model-levels-refused.safetensors").exists());
        }
        // The valid pyramid of the same kind loads.
        let ok = raw_model(&[(32, 32), (16, 16), (8, 8)], 1);
        assert_round_trips(&ok, "model-levels-ok.safetensors");
    }

    #[test]
    fn load_rejects_non_finite_values_naming_tensor_and_index() {
        let base = model(Variant::LocallyConnected);
        let cases: [(&str, usize, f32); 4] = [
            ("level0.w", 17, f32::NAN),
            ("level1.b", 5, f32::INFINITY),
            ("standardizer.mean", 2, f32::NEG_INFINITY),
            ("standardizer.std", 0, f32::NAN),
        ];
        for (tensor, index, value) in cases {
            let mut m = base.clone();
            let s = m.standardizer.as_mut().unwrap();
            match tensor {
                "level0.w" => m.dynamics.levels[0].w[index] = value,
                "level1.b" => m.dynamics.levels[1].b[index] = value,
                "standardizer.mean" => s.mean[index] = value,
                _ => s.std[index] = value,
            }
            assert!(m.save(tmp("model-nan-refused.safetensors")).is_err());
            let p = tmp(&format!("model-nan-{tensor}.safetensors"));
            m.write_unchecked(&p).unwrap();
            match ModelFile::load(&p).unwrap_err() {
                DynamicsError::NonFinite {
                    tensor: t,
                    index: i,
                    path,
                    ..
                } => {
                    assert_eq!((t.as_str(), i), (tensor, index));
                    assert_eq!(path, p);
                }
                other => panic!("{tensor}: expected a non-finite error, got {other}"),
            }
        }
        assert!(!tmp("model-nan-refused.safetensors").exists());
    }

    /// Rewrite the `__metadata__` of a safetensors byte string (for making bad files).
    /// `bytes` (a safetensors file) with its `__metadata__` edited by `f`.
    pub(crate) fn patch_header(
        bytes: &[u8],
        f: impl Fn(&mut serde_json::Map<String, serde_json::Value>),
    ) -> Vec<u8> {
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut h: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        f(h["__metadata__"].as_object_mut().unwrap());
        let mut hb = serde_json::to_vec(&h).unwrap();
        while hb.len() % 8 != 0 {
            hb.push(b' ');
        }
        let mut out = (hb.len() as u64).to_le_bytes().to_vec();
        out.extend(hb);
        out.extend(&bytes[8 + n..]);
        out
    }
}
