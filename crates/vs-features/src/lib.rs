//! vs-features: the feature extractors that are not plain pixels, behind vs-dynamics'
//! [`FeatureExtractor`] seam (CONVENTIONS, "Features are one seam").
//!
//! * [`FeatureSpec`]: the names users write (`pixels`, `efficientnet-lite0:block3`,
//!   `vgg16:conv4_3`), parsed once.
//! * [`sidecar::TorchSidecar`]: the torch extractors of the Python package, served by a small
//!   sidecar process (`python -m vservo.features.serve`) over a binary pipe protocol, one
//!   batched call per step.
//! * [`onnx::OnnxFeatures`]: a feature function exported by `python -m vservo.export` run
//!   natively (tract or ONNX Runtime), with no Python: `onnx:FILE.onnx`.
//! * [`open`]: a spec to a boxed extractor; the pipeline knows nothing else.
//! * [`check_model`]: an extractor against a dynamics model (kind, channels), at load time.

pub mod onnx;
pub mod sidecar;

use std::path::{Path, PathBuf};

pub use onnx::{find_onnxruntime, Backend, InputLayout, OnnxFeatures, OnnxMeta, OnnxOptions};
pub use sidecar::{SidecarOptions, TorchSidecar};
use vs_dynamics::extractor::{FeatureExtractor, PixelFeatures, PIXELS};
use vs_dynamics::model::ModelFile;

/// Everything that can go wrong opening or running an extractor; each says what to do.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// The spec string names no known extractor or layer.
    #[error("unknown features {spec:?}: {why}")]
    Spec { spec: String, why: String },
    /// No Python interpreter could be started.
    #[error("cannot start Python ({python}) for the {spec} feature sidecar: {source}. {hint}")]
    NoPython {
        python: String,
        spec: String,
        hint: String,
        #[source]
        source: std::io::Error,
    },
    /// The sidecar refused to start (torch missing, weights missing, bad layer...).
    #[error("the {spec} feature sidecar ({python}) failed to start: {message}")]
    Startup {
        python: String,
        spec: String,
        message: String,
    },
    /// The sidecar answered with an error or broke the protocol.
    #[error("the {spec} feature sidecar: {message}")]
    Protocol { spec: String, message: String },
    /// An exported ONNX feature model that cannot be used (missing, truncated, wrong shape,
    /// no backend...).
    #[error("ONNX features {path}: {message}")]
    Onnx { path: String, message: String },
    /// An extractor that does not compute the features a dynamics model was trained on.
    #[error("features for the model {model}: {why}")]
    ModelMismatch { model: String, why: String },
}

/// A parsed `--features` value.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FeatureSpec {
    /// RGB block means (SPEC section 2), computed in Rust.
    Pixels,
    /// A torch extractor of `vservo.features`: `efficientnet-lite0:<layer>[@<mode>]` or
    /// `vgg16:<layer>[@<mode>]` (modes: [`RESOLUTION_MODES`]), with an optional weights file.
    Torch {
        spec: String,
        weights: Option<PathBuf>,
    },
    /// `onnx:FILE.onnx`: an export of `python -m vservo.export`, run natively; `kind` is the
    /// feature kind its JSON sidecar records (read when parsing, so that a missing export
    /// fails before any other work).
    Onnx { path: PathBuf, kind: String },
}

/// EfficientNet-Lite0 layers the Python package offers.
pub const EFFICIENTNET_LAYERS: [&str; 7] = [
    "block1", "block2", "block3", "block4", "block5", "block6", "block7",
];
/// VGG16 layers the Python package offers.
pub const VGG16_LAYERS: [&str; 5] = ["conv1_2", "conv2_2", "conv3_3", "conv4_3", "conv5_3"];
/// The resolution knob of the deep extractors, written after `@` (`vservo.features.resolution`
/// spells the same): `dilate` (the default, written as nothing: 32x32 by dilation after output
/// stride 4), `os8` (dilation after stride 8: 16x16 maps for the deeper layers), `native` (the
/// plain network: EfficientNet-Lite0 block7 at 4x4), `os8-32` / `native-32` (those resized to
/// 32x32), `upsample` (EfficientNet-Lite0 only: the plain network on an upsampled image).
/// Without `-32` the pyramid starts at the layer's own size.
pub const RESOLUTION_MODES: [&str; 6] =
    ["dilate", "os8", "native", "os8-32", "native-32", "upsample"];

impl FeatureSpec {
    /// Parse `pixels`, `efficientnet-lite0:<layer>[@<mode>]` or `vgg16:<layer>[@<mode>]`
    /// (modes: [`RESOLUTION_MODES`]; `@dilate` is the default and normalizes to no suffix, so
    /// both spellings name one kind and one cache entry); `weights`
    /// is a weights file for the torch extractors (required in practice for VGG16, whose
    /// ImageNet weights no package ships).
    pub fn parse(spec: &str, weights: Option<PathBuf>) -> Result<Self, FeatureError> {
        let err = |why: String| FeatureError::Spec {
            spec: spec.to_string(),
            why,
        };
        if let Some(file) = spec.strip_prefix("onnx:") {
            if weights.is_some() {
                return Err(err(
                    "an ONNX export holds its weights: give no weights file".into(),
                ));
            }
            if file.is_empty() {
                return Err(err("expected onnx:FILE.onnx".into()));
            }
            let path = PathBuf::from(file);
            let meta = OnnxMeta::load(&path)?;
            return Ok(Self::Onnx {
                path,
                kind: meta.kind,
            });
        }
        if spec == PIXELS {
            if weights.is_some() {
                return Err(err("pixel features take no weights file".into()));
            }
            return Ok(Self::Pixels);
        }
        let (name, layer) = spec.split_once(':').ok_or_else(|| {
            err(
                "expected pixels, efficientnet-lite0:<layer>, vgg16:<layer> or onnx:FILE.onnx"
                    .into(),
            )
        })?;
        let (layer, mode) = layer.split_once('@').unwrap_or((layer, ""));
        let layers: &[&str] = match name {
            "efficientnet-lite0" => &EFFICIENTNET_LAYERS,
            "vgg16" => &VGG16_LAYERS,
            _ => {
                return Err(err(format!(
                    "unknown extractor {name:?} (efficientnet-lite0, vgg16)"
                )))
            }
        };
        if !layers.contains(&layer) {
            return Err(err(format!(
                "{name} offers layers {} (each optionally @<mode>)",
                layers.join(", ")
            )));
        }
        let modes: Vec<&str> = RESOLUTION_MODES
            .into_iter()
            .filter(|m| *m != "upsample" || name == "efficientnet-lite0")
            .collect();
        if !mode.is_empty() && !modes.contains(&mode) {
            return Err(err(format!(
                "{name} offers the resolution modes {} (after @; dilate is the default)",
                modes.join(", ")
            )));
        }
        let spec = if mode == "dilate" {
            format!("{name}:{layer}")
        } else {
            spec.to_string()
        };
        Ok(Self::Torch { spec, weights })
    }

    /// The feature kind models trained on these features record.
    pub fn kind(&self) -> &str {
        match self {
            Self::Pixels => PIXELS,
            Self::Torch { spec, .. } => spec,
            Self::Onnx { kind, .. } => kind,
        }
    }
}

/// Open the extractor of `spec` (starting the sidecar for torch extractors; loading ONNX
/// exports in-process with the default backend, or `$VSERVO_ONNX_BACKEND`, and
/// `options.threads` intra-op threads).
pub fn open(
    spec: &FeatureSpec,
    options: &SidecarOptions,
) -> Result<Box<dyn FeatureExtractor>, FeatureError> {
    Ok(match spec {
        FeatureSpec::Pixels => Box::new(PixelFeatures),
        FeatureSpec::Torch { spec, weights } => {
            Box::new(TorchSidecar::start(spec, weights.as_deref(), options)?)
        }
        FeatureSpec::Onnx { path, .. } => Box::new(OnnxFeatures::open(
            path,
            &OnnxOptions {
                threads: options.threads,
                ..OnnxOptions::default()
            },
        )?),
    })
}

/// Error unless `extractor` computes the features `model` (loaded from `path`, for the
/// message) was trained on: the same kind and channel count, maps of the model's pyramid base
/// for `image` (width, height) frames (a model of one resolution refuses features of another,
/// naming both), and a standardizer to apply. Call it when loading, before the first frame.
pub fn check_model(
    extractor: &dyn FeatureExtractor,
    model: &ModelFile,
    path: &Path,
    image: (usize, usize),
) -> Result<(), FeatureError> {
    check_features(extractor, model, path, image, true)
}

/// [`check_model`]'s feature checks (kind, channels, map size), and its standardizer check
/// only with `needs_standardizer` (a servo fed raw features may run without one).
pub fn check_features(
    extractor: &dyn FeatureExtractor,
    model: &ModelFile,
    path: &Path,
    image: (usize, usize),
    needs_standardizer: bool,
) -> Result<(), FeatureError> {
    let (kind, channels) = (extractor.kind(), extractor.channels());
    let trained = &model.feature_kind;
    let why = match extractor.map_size(image.0, image.1) {
        Err(e) => Some(format!(
            "the extractor {kind:?} refuses {}x{} frames: {e}",
            image.0, image.1
        )),
        Ok(_) if model.dynamics.channels != channels => Some(format!(
            "it was trained on {trained:?} features with {} channels; the extractor computes \
             {kind:?} with {channels}",
            model.dynamics.channels
        )),
        Ok((fh, fw)) => match model.dynamics.level_sizes().first() {
            Some(&(mh, mw)) if (mh, mw) != (fh, fw) => Some(format!(
                "its pyramid starts at {mh}x{mw} ({trained:?} features); the extractor {kind:?} \
                 gives {fh}x{fw} maps for {}x{} frames: use the resolution mode the model was \
                 trained at",
                image.0, image.1
            )),
            _ if trained != kind => Some(format!(
                "it was trained on {trained:?} features; the extractor computes {kind:?} (same \
                 channel count and map size, other features: use the extractor the model names)"
            )),
            _ if needs_standardizer && model.standardizer.is_none() => {
                Some("it has no standardizer for its features".to_string())
            }
            _ => None,
        },
    };
    match why {
        Some(why) => Err(FeatureError::ModelMismatch {
            model: path.display().to_string(),
            why,
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_bad_ones_name_the_choices() {
        assert_eq!(
            FeatureSpec::parse("pixels", None).unwrap(),
            FeatureSpec::Pixels
        );
        let s = FeatureSpec::parse("efficientnet-lite0:block3", None).unwrap();
        assert_eq!(s.kind(), "efficientnet-lite0:block3");
        assert!(FeatureSpec::parse("efficientnet-lite0:block4@upsample", None).is_ok());
        assert!(FeatureSpec::parse("vgg16:conv4_3", Some("w.pth".into())).is_ok());
        // The resolution modes: one spelling, `@dilate` the default (normalized away).
        for mode in RESOLUTION_MODES {
            let s = FeatureSpec::parse(&format!("efficientnet-lite0:block7@{mode}"), None).unwrap();
            let want = if mode == "dilate" {
                "efficientnet-lite0:block7".to_string()
            } else {
                format!("efficientnet-lite0:block7@{mode}")
            };
            assert_eq!(s.kind(), want);
            let vgg = FeatureSpec::parse(&format!("vgg16:conv5_3@{mode}"), None);
            assert_eq!(vgg.is_ok(), mode != "upsample", "{mode}");
        }
        let e = FeatureSpec::parse("efficientnet-lite0:block7@native-16", None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("native-16") && e.contains("os8-32"), "{e}");
        for bad in [
            "vgg16:conv9_9",
            "resnet:layer1",
            "efficientnet-lite0:block3@zoom",
            "vgg16:conv4_3@upsample",
            "efficientnet-lite0",
        ] {
            let e = FeatureSpec::parse(bad, None).unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
        let e = FeatureSpec::parse("vgg16:conv9_9", None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("conv4_3"), "{e}");
        assert!(FeatureSpec::parse("pixels", Some("w".into())).is_err());
    }
}
