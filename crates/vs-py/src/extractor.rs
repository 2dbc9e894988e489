//! A Python callable as a [`FeatureExtractor`]: `f(images) -> features` with images a uint8
//! array (N, 128, 128, 3) and features a float32 array (N, C, H, W): 32x32, or the map size
//! of a resolution mode that keeps a layer's own size (`vservo.features.resolution`). This is how torch
//! extractors (`vservo.features`) and any user function plug into data generation, training,
//! FQI and evaluation.

use numpy::ndarray::Array4;
use numpy::IntoPyArray;
use pyo3::prelude::*;
use vs_dynamics::error::{DynamicsError, Result as DynResult};
use vs_dynamics::extractor::{reshape, FeatureExtractor, Frames};
use vs_dynamics::features::FeatureMaps;

use crate::arrays::finite_f32;
use crate::errors::PyErrSlot;

/// A Python feature callable; errors it raises are kept in `slot` and re-raised unchanged.
pub struct PyExtractor {
    func: Py<PyAny>,
    kind: String,
    channels: usize,
    /// (H, W) of its maps for 128x128 frames.
    map: (usize, usize),
    fingerprint: String,
    slot: PyErrSlot,
}

/// The frames a Python feature callable is probed and checked with.
const PROBE: usize = 128;

fn err(what: &str, why: impl Into<String>) -> DynamicsError {
    DynamicsError::Invalid {
        what: format!("feature callable {what}"),
        why: why.into(),
    }
}

impl PyExtractor {
    /// Wrap `func`. Its `kind` attribute (default: "python:<qualified name>") names the
    /// features in models and data sets; `channels` and `map_size` ((H, W), default 32 x 32
    /// when `channels` is given; both probed on one black image when `channels` is missing)
    /// their count and size; `fingerprint`
    /// (optional) identifies its weights.
    pub fn new(func: &Bound<'_, PyAny>, slot: PyErrSlot) -> PyResult<Self> {
        let py = func.py();
        if !func.is_callable() {
            return Err(crate::errors::value_err(format!(
                "features must be a callable (images uint8 (N, 128, 128, 3) -> float32 (N, C, H, W)), got {}",
                func.get_type().name()?
            )));
        }
        let kind: String = match func.getattr("kind") {
            Ok(k) => k.extract()?,
            Err(_) => {
                let name = func
                    .getattr("__qualname__")
                    .or_else(|_| func.get_type().getattr("__qualname__"))?;
                format!("python:{}", name.extract::<String>()?)
            }
        };
        let fingerprint: String = match func.getattr("fingerprint") {
            Ok(f) => f.extract()?,
            Err(_) => String::new(),
        };
        let mut me = Self {
            func: func.clone().unbind(),
            kind,
            channels: 0,
            map: (0, 0),
            fingerprint,
            slot,
        };
        let channels: Option<usize> = match func.getattr("channels") {
            Ok(c) => Some(c.extract()?),
            Err(_) => None,
        };
        let map: Option<(usize, usize)> = match func.getattr("map_size") {
            Ok(m) => Some(m.extract()?),
            Err(_) => None,
        };
        (me.channels, me.map) = match (channels, map) {
            (Some(c), Some(m)) => (c, m),
            // The documented default contract: C x 32 x 32 maps.
            (Some(c), None) => (c, (32, 32)),
            (None, _) => {
                let black = Array4::<u8>::zeros((1, PROBE, PROBE, 3)).into_pyarray(py);
                let out = func.call1((black,))?;
                let a = finite_f32(
                    &out,
                    "features(images)",
                    "(1, C, H, W) float32",
                    &[Some(1), None, map.map(|m| m.0), map.map(|m| m.1)],
                )?;
                (a.shape[1], (a.shape[2], a.shape[3]))
            }
        };
        if me.channels == 0 || me.map.0 == 0 || me.map.1 == 0 {
            return Err(crate::errors::value_err(format!(
                "feature callable reports {} channels of {}x{} maps: each must be positive",
                me.channels, me.map.0, me.map.1
            )));
        }
        Ok(me)
    }
}

impl FeatureExtractor for PyExtractor {
    fn kind(&self) -> &str {
        &self.kind
    }

    fn channels(&self) -> usize {
        self.channels
    }

    fn fingerprint(&self) -> String {
        self.fingerprint.clone()
    }

    /// The callable's maps for 128x128 frames (the size it reported or was probed at).
    fn map_size(&self, width: usize, height: usize) -> DynResult<(usize, usize)> {
        vs_dynamics::extractor::check_image_size(width, height)?;
        if (width, height) != (PROBE, PROBE) && self.map != (32, 32) {
            return Err(err(
                "input",
                format!(
                    "{width}x{height} frames: a callable with {}x{} maps takes {PROBE}x{PROBE}",
                    self.map.0, self.map.1
                ),
            ));
        }
        Ok(self.map)
    }

    fn extract_frames(&mut self, frames: Frames<'_>, out: &mut [FeatureMaps]) -> DynResult<()> {
        let (images, width, height) = (frames.images, frames.width, frames.height);
        let n = images.len();
        let mut flat = Vec::with_capacity(n * height * width * 3);
        for im in images {
            flat.extend_from_slice(im);
        }
        let channels = self.channels;
        let (fh, fw) = self.map_size(width, height)?;
        Python::attach(|py| -> DynResult<()> {
            let batch = Array4::from_shape_vec((n, height, width, 3), flat)
                .map_err(|e| err("input", e.to_string()))?
                .into_pyarray(py);
            let result = self.func.bind(py).call1((batch,));
            let value = match result {
                Ok(v) => v,
                Err(e) => {
                    let msg = e.to_string();
                    self.slot.keep(e);
                    return Err(err("raised", msg));
                }
            };
            let a = match finite_f32(
                &value,
                "features(images)",
                &format!("({n}, {channels}, {fh}, {fw}) float32"),
                &[Some(n), Some(channels), Some(fh), Some(fw)],
            ) {
                Ok(a) => a,
                Err(e) => {
                    let msg = e.to_string();
                    self.slot.keep(e);
                    return Err(err("output", msg));
                }
            };
            let plane = channels * fh * fw;
            for (o, chunk) in out.iter_mut().zip(a.as_slice().chunks_exact(plane)) {
                reshape(o, channels, fh, fw);
                o.data.copy_from_slice(chunk);
            }
            Ok(())
        })
    }
}
