//! A servo bundle: what a run directory records so that the servo it learned can be loaded
//! from it alone ([`crate::ServoPolicy::load`], `vservo.load_servo`, `onboard --run DIR`).
//!
//! `servo.json` names the model file the run used (the cached model, by a path relative to
//! the run directory, so that a run directory moved together with its cache still loads;
//! bundles of runs before 2026-12-24 hold an absolute path, which loads while the file stays
//! there), the feature spec and the extractor's weights fingerprint the model was trained
//! on, each learned method's theta file, the method it serves by default (the paper's method
//! when it ran) and each method's [`ServoSpec`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{invalid, DynamicsError, Result};
use crate::model::ModelFile;
use crate::servo::Theta;
use crate::spec::ServoSpec;

/// The bundle's file name in a run directory.
pub const SERVO_BUNDLE: &str = "servo.json";
/// The bundle format's name and version (`format`, `version` in the file).
pub const BUNDLE_FORMAT: &str = "vservo-servo-bundle";
pub const BUNDLE_VERSION: u32 = 1;

/// One method's servo: its theta file (None: theta = 1, every weight and lambda 1) and the
/// spec it was evaluated under (its keys `mode`, `window` and `feedforward` beside `theta`;
/// a key absent in the file is the paper's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BundledServo {
    /// The theta file, relative to the run directory.
    pub theta: Option<PathBuf>,
    #[serde(flatten)]
    pub servo: ServoSpec,
}

/// One bundled servo, resolved: its theta (loaded) and spec (checked).
#[derive(Clone, Debug, PartialEq)]
pub struct ResolvedServo {
    pub theta: Theta,
    pub servo: ServoSpec,
}

/// The contents of `servo.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ServoBundle {
    pub format: String,
    pub version: u32,
    /// The dynamics model file (absolute, or relative to the run directory).
    pub model: PathBuf,
    /// The feature spec of the model (`pixels`, `efficientnet-lite0:block7`, ...).
    pub features: String,
    /// The feature extractor's weights fingerprint the model was trained with.
    pub fingerprint: String,
    /// The method [`crate::ServoPolicy::load`] serves.
    pub serve: String,
    /// Every servo the run evaluated, by method name (`unweighted`, `fqi`, ...).
    pub servos: BTreeMap<String, BundledServo>,
}

impl ServoBundle {
    /// A bundle for `model`; `serve` must be one of `servos`.
    pub fn new(
        model: PathBuf,
        features: impl Into<String>,
        fingerprint: impl Into<String>,
        serve: impl Into<String>,
        servos: BTreeMap<String, BundledServo>,
    ) -> Result<Self> {
        let b = Self {
            format: BUNDLE_FORMAT.into(),
            version: BUNDLE_VERSION,
            model,
            features: features.into(),
            fingerprint: fingerprint.into(),
            serve: serve.into(),
            servos,
        };
        b.check(Path::new(SERVO_BUNDLE))?;
        Ok(b)
    }

    fn check(&self, path: &Path) -> Result<()> {
        let header = |why: String| DynamicsError::Header {
            path: path.to_path_buf(),
            why,
        };
        if self.format != BUNDLE_FORMAT {
            return Err(header(format!(
                "format {:?} is not {BUNDLE_FORMAT:?}",
                self.format
            )));
        }
        if self.version != BUNDLE_VERSION {
            return Err(DynamicsError::Version {
                path: path.to_path_buf(),
                found: self.version,
                supported: BUNDLE_VERSION,
            });
        }
        if !self.servos.contains_key(&self.serve) {
            return Err(header(format!(
                "serves {:?}, which is not among its servos {:?}",
                self.serve,
                self.servos.keys().collect::<Vec<_>>()
            )));
        }
        Ok(())
    }

    /// The bundle of run directory `dir` (`dir/servo.json`), checked.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        let path = dir.as_ref().join(SERVO_BUNDLE);
        let text = std::fs::read_to_string(&path).map_err(|source| DynamicsError::Io {
            path: path.clone(),
            source,
        })?;
        let b: Self = serde_json::from_str(&text).map_err(|e| DynamicsError::Header {
            path: path.clone(),
            why: e.to_string(),
        })?;
        b.check(&path)?;
        Ok(b)
    }

    /// Write `dir/servo.json` (atomically).
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let path = dir.as_ref().join(SERVO_BUNDLE);
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| invalid("servo bundle", e.to_string()))?;
        crate::io::write_atomic(&path, text.as_bytes())
    }

    /// The model file's path, resolved against run directory `dir`.
    pub fn model_path(&self, dir: impl AsRef<Path>) -> PathBuf {
        dir.as_ref().join(&self.model)
    }

    /// The servo of `method` (None: the one the bundle serves): its theta (loaded from the
    /// run directory `dir`, or theta = 1 for `n_cl` weights), box mode, window and feedforward.
    pub fn servo(
        &self,
        dir: impl AsRef<Path>,
        method: Option<&str>,
        n_cl: usize,
    ) -> Result<ResolvedServo> {
        let name = method.unwrap_or(&self.serve);
        let s = self.servos.get(name).ok_or_else(|| {
            invalid(
                format!(
                    "servo {name:?} of {}",
                    dir.as_ref().join(SERVO_BUNDLE).display()
                ),
                format!(
                    "the run evaluated {:?}",
                    self.servos.keys().collect::<Vec<_>>()
                ),
            )
        })?;
        let theta = match &s.theta {
            Some(t) => Theta::load(dir.as_ref().join(t))?,
            None => Theta::ones(n_cl),
        };
        s.servo.validate().map_err(|e| {
            invalid(
                format!(
                    "servo {name:?} of {}",
                    dir.as_ref().join(SERVO_BUNDLE).display()
                ),
                e.to_string(),
            )
        })?;
        Ok(ResolvedServo {
            theta,
            servo: s.servo,
        })
    }
}

/// A bundle's servo, loaded: what [`crate::ServoPolicy::load`] builds from.
#[derive(Clone, Debug)]
pub struct BundleServo {
    pub bundle: ServoBundle,
    pub model: ModelFile,
    pub theta: Theta,
    pub servo: ServoSpec,
}

impl BundleServo {
    /// Load run directory `dir`'s bundle, its model file (whose feature spec must be the
    /// bundle's) and the theta and box mode of `method` (None: the one it serves).
    pub fn open(dir: impl AsRef<Path>, method: Option<&str>) -> Result<Self> {
        let dir = dir.as_ref();
        let bundle = ServoBundle::load(dir)?;
        let path = bundle.model_path(dir);
        let model = ModelFile::load(&path)?;
        if model.feature_kind != bundle.features {
            return Err(invalid(
                format!("model {}", path.display()),
                format!(
                    "it was trained on {:?} features, but {} records {:?}",
                    model.feature_kind,
                    dir.join(SERVO_BUNDLE).display(),
                    bundle.features
                ),
            ));
        }
        let s = bundle.servo(dir, method, model.dynamics.n_cl())?;
        Ok(Self {
            bundle,
            model,
            theta: s.theta,
            servo: s.servo,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::servo::{BoxMode, Feedforward, Window};

    fn bundle() -> ServoBundle {
        let mut servos = BTreeMap::new();
        servos.insert(
            "unweighted".to_string(),
            BundledServo {
                theta: None,
                servo: ServoSpec::paper(),
            },
        );
        servos.insert(
            "fqi".to_string(),
            BundledServo {
                theta: Some("theta-fqi.json".into()),
                servo: fqi_spec(),
            },
        );
        ServoBundle::new("model.safetensors".into(), "pixels", "fp", "fqi", servos).unwrap()
    }

    fn fqi_spec() -> ServoSpec {
        ServoSpec {
            mode: BoxMode::Exact,
            window: Some(Window::centered(0.2).unwrap()),
            feedforward: Feedforward::from_rate(0.1).unwrap(),
        }
    }

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("vs-bundle-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_bundle_round_trips_and_resolves_its_servos() {
        let d = scratch("roundtrip");
        let b = bundle();
        b.save(&d).unwrap();
        let back = ServoBundle::load(&d).unwrap();
        assert_eq!(back, b);
        assert_eq!(back.model_path(&d), d.join("model.safetensors"));
        let theta = Theta {
            w: vec![0.5, 2.0, 0.0],
            lambda: [1.0, 0.5, 0.25, 2.0],
        };
        theta.save(d.join("theta-fqi.json")).unwrap();
        let got = back.servo(&d, None, 3).unwrap();
        assert_eq!(
            got,
            ResolvedServo {
                theta,
                servo: fqi_spec(),
            }
        );
        let got = back.servo(&d, Some("unweighted"), 3).unwrap();
        assert_eq!(
            got,
            ResolvedServo {
                theta: Theta::ones(3),
                servo: ServoSpec::paper(),
            }
        );
        // Each servo writes its spec in the short form, 0 for none.
        let text = std::fs::read_to_string(d.join(SERVO_BUNDLE)).unwrap();
        assert!(
            text.contains("\"window\": 0.2") && text.contains("\"window\": 0.0"),
            "{text}"
        );
        assert!(text.contains("\"mode\": \"exact\""), "{text}");
        // A bundle of an earlier run (box modes "Clip" / "Exact", a full window, no key for
        // none) loads to the same servos.
        let old = text
            .replace("\"mode\": \"exact\"", "\"mode\": \"Exact\"")
            .replace("\"mode\": \"clip\"", "\"mode\": \"Clip\"")
            .replace(
                "\"window\": 0.2",
                "\"window\": {\"sigma\": 0.2, \"center\": [0.5, 0.5]}",
            )
            .replace(",\n      \"window\": 0.0,\n      \"feedforward\": 0.0", "");
        assert!(!old.contains("0.0"), "{old}");
        std::fs::write(d.join(SERVO_BUNDLE), &old).unwrap();
        assert_eq!(ServoBundle::load(&d).unwrap(), b);
        std::fs::write(d.join(SERVO_BUNDLE), &text).unwrap();
        // The error of the default servo of the file with `from` replaced by `to`.
        let servo_err = |from: &str, to: &str| {
            let bad = text.replace(from, to);
            assert_ne!(bad, text);
            std::fs::write(d.join(SERVO_BUNDLE), bad).unwrap();
            ServoBundle::load(&d)
                .unwrap()
                .servo(&d, None, 3)
                .unwrap_err()
                .to_string()
        };
        // A feedforward out of range in the file is an error naming the servo.
        let e = servo_err("\"feedforward\": 0.1", "\"feedforward\": 2.0");
        assert!(e.contains("fqi") && e.contains("rate"), "{e}");
        // A window out of range in the file is an error naming the servo.
        let e = servo_err("\"window\": 0.2", "\"window\": -1.0");
        assert!(e.contains("fqi") && e.contains("sigma"), "{e}");
        let e = back.servo(&d, Some("cem"), 3).unwrap_err().to_string();
        assert!(e.contains("cem") && e.contains("fqi"), "{e}");
        std::fs::remove_dir_all(d).ok();
    }

    #[test]
    fn bad_bundles_are_errors_naming_the_file() {
        let d = scratch("bad");
        let e = ServoBundle::load(&d).unwrap_err().to_string();
        assert!(e.contains(SERVO_BUNDLE), "{e}");
        let mut b = bundle();
        b.version = 7;
        std::fs::write(d.join(SERVO_BUNDLE), serde_json::to_string(&b).unwrap()).unwrap();
        let e = ServoBundle::load(&d).unwrap_err().to_string();
        assert!(e.contains("version 7"), "{e}");
        let mut b = bundle();
        b.serve = "cem".into();
        std::fs::write(d.join(SERVO_BUNDLE), serde_json::to_string(&b).unwrap()).unwrap();
        let e = ServoBundle::load(&d).unwrap_err().to_string();
        assert!(e.contains("cem") && e.contains(SERVO_BUNDLE), "{e}");
        std::fs::write(d.join(SERVO_BUNDLE), "{\"format\": 3").unwrap();
        assert!(ServoBundle::load(&d).is_err());
        std::fs::remove_dir_all(d).ok();
    }
}
