//! A Python callable as a [`FeatureExtractor`]: `f(images) -> features` with images a uint8
//! array (N, H, W, 3) and features a float32 array (N, C, 32, 32). This is how torch
//! extractors (`vservo.features`) and any user function plug into data generation, training,
//! FQI and evaluation.

use numpy::ndarray::Array4;
use numpy::IntoPyArray;
use pyo3::prelude::*;
use vs_dynamics::error::{DynamicsError, Result as DynResult};
use vs_dynamics::extractor::{check_batch, reshape, FeatureExtractor};
use vs_dynamics::features::{FeatureMaps, FEATURE_SIZE};

use crate::arrays::finite_f32;
use crate::errors::PyErrSlot;

/// A Python feature callable; errors it raises are kept in `slot` and re-raised unchanged.
pub struct PyExtractor {
    func: Py<PyAny>,
    kind: String,
    channels: usize,
    fingerprint: String,
    slot: PyErrSlot,
}

fn err(what: &str, why: impl Into<String>) -> DynamicsError {
    DynamicsError::Invalid {
        what: format!("feature callable {what}"),
        why: why.into(),
    }
}

impl PyExtractor {
    /// Wrap `func`. Its `kind` attribute (default: "python:<qualified name>") names the
    /// features in models and data sets; `channels` (default: probed on one black image)
    /// their count; `fingerprint` (optional) identifies its weights.
    pub fn new(func: &Bound<'_, PyAny>, slot: PyErrSlot) -> PyResult<Self> {
        let py = func.py();
        if !func.is_callable() {
            return Err(crate::errors::value_err(format!(
                "features must be a callable (images uint8 (N, 128, 128, 3) -> float32 (N, C, 32, 32)), got {}",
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
            fingerprint,
            slot,
        };
        me.channels = match func.getattr("channels") {
            Ok(c) => c.extract()?,
            Err(_) => {
                let black = Array4::<u8>::zeros((1, 128, 128, 3)).into_pyarray(py);
                let out = func.call1((black,))?;
                let a = finite_f32(
                    &out,
                    "features(images)",
                    "(1, C, 32, 32) float32",
                    &[Some(1), None, Some(FEATURE_SIZE), Some(FEATURE_SIZE)],
                )?;
                a.shape[1]
            }
        };
        if me.channels == 0 {
            return Err(crate::errors::value_err(
                "feature callable reports 0 channels",
            ));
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

    fn extract(
        &mut self,
        images: &[&[u8]],
        width: usize,
        height: usize,
        out: &mut [FeatureMaps],
    ) -> DynResult<()> {
        check_batch(images, width, height, out)?;
        if images.is_empty() {
            return Ok(());
        }
        let n = images.len();
        let mut flat = Vec::with_capacity(n * height * width * 3);
        for im in images {
            flat.extend_from_slice(im);
        }
        let channels = self.channels;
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
                &format!("({n}, {channels}, 32, 32) float32"),
                &[
                    Some(n),
                    Some(channels),
                    Some(FEATURE_SIZE),
                    Some(FEATURE_SIZE),
                ],
            ) {
                Ok(a) => a,
                Err(e) => {
                    let msg = e.to_string();
                    self.slot.keep(e);
                    return Err(err("output", msg));
                }
            };
            let plane = channels * FEATURE_SIZE * FEATURE_SIZE;
            for (o, chunk) in out.iter_mut().zip(a.as_slice().chunks_exact(plane)) {
                reshape(o, channels, FEATURE_SIZE, FEATURE_SIZE);
                o.data.copy_from_slice(chunk);
            }
            Ok(())
        })
    }
}
