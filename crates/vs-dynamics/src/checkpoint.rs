//! The state of an interrupted dynamics training run ([`crate::train::train_checkpointed`]):
//! everything the next Adam iteration needs, so that a resumed run ends with bitwise the
//! weights, Adam moments and loss history of an uninterrupted one.
//!
//! File format (safetensors, written atomically): per level `l` the 1-D f32 tensors
//! `level{l}.w`, `level{l}.b` (the parameters), `level{l}.m_w`, `level{l}.m_b`,
//! `level{l}.v_w`, `level{l}.v_b` (Adam's moments, laid out like the parameters), and the
//! metadata `format`, `format_version`, `tag` (who wrote it: the caller checks it before
//! resuming), `iteration`, `rng_word_pos` (decimal), `levels` (JSON `[[h, w, n_w, n_b], ...]`)
//! and `history` (JSON `[[iteration, loss], ...]`).

use std::collections::HashMap;
use std::path::Path;

use crate::bilinear::LevelModel;
use crate::error::{DynamicsError, Result};
use crate::io::{read_file, write, Tensor};

/// `format` of a training checkpoint file.
pub const TRAIN_CHECKPOINT_FORMAT: &str = "vservo-train-checkpoint";
/// `format_version` this build writes and reads.
pub const TRAIN_CHECKPOINT_VERSION: u32 = 1;

/// Training state after `iteration` Adam steps.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainCheckpoint {
    /// Adam iterations completed.
    pub iteration: usize,
    /// Position (in 32-bit words) of the mini-batch ChaCha8 stream seeded with
    /// `TrainParams::seed`.
    pub rng_word_pos: u128,
    /// The model's parameters, one entry per level.
    pub weights: Vec<LevelModel>,
    /// Adam's first moments, laid out like `weights`.
    pub adam_m: Vec<LevelModel>,
    /// Adam's second moments, laid out like `weights`.
    pub adam_v: Vec<LevelModel>,
    /// The loss history so far (see `TrainReport::history`).
    pub history: Vec<(usize, f64)>,
}

impl TrainCheckpoint {
    /// Write to `path` atomically (a temporary file renamed over `path`), with `tag`.
    pub fn save(&self, path: impl AsRef<Path>, tag: &str) -> Result<()> {
        let path = path.as_ref();
        let header_err = |why: String| DynamicsError::Header {
            path: path.to_path_buf(),
            why,
        };
        if self.adam_m.len() != self.weights.len() || self.adam_v.len() != self.weights.len() {
            return Err(header_err(
                "Adam moments and weights differ in levels".into(),
            ));
        }
        let mut levels = Vec::with_capacity(self.weights.len());
        let mut tensors = Vec::new();
        for (l, ((w, m), v)) in self
            .weights
            .iter()
            .zip(&self.adam_m)
            .zip(&self.adam_v)
            .enumerate()
        {
            let (nw, nb) = (w.w.len(), w.b.len());
            for x in [m, v] {
                if (x.height, x.width, x.w.len(), x.b.len()) != (w.height, w.width, nw, nb) {
                    return Err(header_err(format!(
                        "level {l}: Adam moments laid out unlike the weights"
                    )));
                }
            }
            levels.push([w.height, w.width, nw, nb]);
            for (name, data) in [
                ("w", &w.w),
                ("b", &w.b),
                ("m_w", &m.w),
                ("m_b", &m.b),
                ("v_w", &v.w),
                ("v_b", &v.b),
            ] {
                tensors.push((
                    format!("level{l}.{name}"),
                    Tensor::f32(vec![data.len()], data),
                ));
            }
        }
        let json = |v: &dyn erased_json::Json| v.json().map_err(header_err);
        let meta = HashMap::from([
            ("format".to_string(), TRAIN_CHECKPOINT_FORMAT.to_string()),
            (
                "format_version".to_string(),
                TRAIN_CHECKPOINT_VERSION.to_string(),
            ),
            ("tag".to_string(), tag.to_string()),
            ("iteration".to_string(), self.iteration.to_string()),
            ("rng_word_pos".to_string(), self.rng_word_pos.to_string()),
            ("levels".to_string(), json(&levels)?),
            ("history".to_string(), json(&self.history)?),
        ]);
        write(path, tensors, meta)
    }

    /// Read a checkpoint written by [`TrainCheckpoint::save`] and its tag. Every value must be
    /// finite; shapes must agree with the `levels` header (the caller then checks them against
    /// its model).
    pub fn load(path: impl AsRef<Path>) -> Result<(Self, String)> {
        let path = path.as_ref();
        read_file(
            path,
            TRAIN_CHECKPOINT_FORMAT,
            TRAIN_CHECKPOINT_VERSION,
            |r| {
                let iteration: usize = r
                    .meta("iteration")?
                    .parse()
                    .map_err(|e| r.header_err(format!("iteration is not an integer: {e}")))?;
                let rng_word_pos: u128 = r
                    .meta("rng_word_pos")?
                    .parse()
                    .map_err(|e| r.header_err(format!("rng_word_pos is not an integer: {e}")))?;
                let levels: Vec<[usize; 4]> = serde_json::from_str(r.meta("levels")?)
                    .map_err(|e| r.header_err(format!("levels is not valid JSON: {e}")))?;
                let history: Vec<(usize, f64)> = serde_json::from_str(r.meta("history")?)
                    .map_err(|e| r.header_err(format!("history is not valid JSON: {e}")))?;
                if let Some(&(i, loss)) = history.iter().find(|(_, loss)| !loss.is_finite()) {
                    return Err(r.header_err(format!("history loss at iteration {i} is {loss}")));
                }
                let mut parts: [Vec<LevelModel>; 3] = Default::default();
                for (l, &[height, width, nw, nb]) in levels.iter().enumerate() {
                    for (k, (wn, bn)) in [("w", "b"), ("m_w", "m_b"), ("v_w", "v_b")]
                        .into_iter()
                        .enumerate()
                    {
                        parts[k].push(LevelModel {
                            height,
                            width,
                            w: r.f32_finite(&format!("level{l}.{wn}"), &[nw])?,
                            b: r.f32_finite(&format!("level{l}.{bn}"), &[nb])?,
                        });
                    }
                }
                let [weights, adam_m, adam_v] = parts;
                let tag = r.meta("tag")?.to_string();
                Ok((
                    Self {
                        iteration,
                        rng_word_pos,
                        weights,
                        adam_m,
                        adam_v,
                        history,
                    },
                    tag,
                ))
            },
        )
    }
}

mod erased_json {
    /// Serialize metadata values without naming their types.
    pub trait Json {
        fn json(&self) -> Result<String, String>;
    }
    impl<T: serde::Serialize> Json for T {
        fn json(&self) -> Result<String, String> {
            serde_json::to_string(self).map_err(|e| e.to_string())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn level(h: usize, w: usize, seed: f32) -> LevelModel {
        LevelModel {
            height: h,
            width: w,
            w: (0..h * w * 3).map(|i| seed + i as f32 * 0.1).collect(),
            b: (0..h * w).map(|i| -seed - i as f32).collect(),
        }
    }

    fn checkpoint() -> TrainCheckpoint {
        TrainCheckpoint {
            iteration: 250,
            rng_word_pos: (1u128 << 70) + 12345,
            weights: vec![level(4, 4, 0.5), level(2, 2, 0.25)],
            adam_m: vec![level(4, 4, 1e-3), level(2, 2, 2e-3)],
            adam_v: vec![level(4, 4, 1e-6), level(2, 2, 3e-7)],
            history: vec![(0, 1.0 / 3.0), (100, 0.1 + 0.2), (200, 1e-300)],
        }
    }

    #[test]
    fn round_trips_bitwise_with_its_tag() {
        let dir = std::env::temp_dir().join(format!("vs-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("train.safetensors");
        let c = checkpoint();
        c.save(&p, "model-abc").unwrap();
        let (back, tag) = TrainCheckpoint::load(&p).unwrap();
        assert_eq!(back, c);
        assert_eq!(tag, "model-abc");
        // A truncated file is an error naming it, not a panic.
        let bytes = std::fs::read(&p).unwrap();
        for cut in [0, 7, bytes.len() / 2, bytes.len() - 1] {
            std::fs::write(&p, &bytes[..cut]).unwrap();
            let e = TrainCheckpoint::load(&p).unwrap_err().to_string();
            assert!(e.contains("train.safetensors"), "{e}");
        }
        // Moments laid out unlike the weights are refused on save.
        let mut bad = checkpoint();
        bad.adam_v[1].b.pop();
        assert!(bad.save(&p, "x").is_err());
        let mut nan = checkpoint();
        nan.adam_m[0].w[3] = f32::NAN;
        nan.save(&p, "x").unwrap();
        assert!(matches!(
            TrainCheckpoint::load(&p),
            Err(DynamicsError::NonFinite { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
