//! The servo as one value: how a [`crate::ServoPolicy`] acts besides its model and theta.
//!
//! A [`ServoSpec`] holds the box mode, the spatial window and the feedforward of the
//! prediction residual. Its `Default` is the paper's servo (clip, no window, no
//! feedforward). The same value is the run config's `[servo]` table, each servo of a run's
//! `servo.json`, Python's `servo=` argument and `onboard --servo`, and it is read by one
//! parser whatever the form:
//!
//! * a table / JSON object: `{ mode = "clip", window = 0.125, feedforward = 0.2 }`;
//! * a string: `"mode=clip,window=0.125,feedforward=0.2"`, or `"paper"` for the default.
//!
//! `window` is the std of a window centred on the image, in fractions of the image width, and
//! `feedforward` the rate of the residuals' exponential mean (gain 1); 0 is none for both.
//! Either may also be given in full (`window = { sigma = 0.1, center = [0.5, 0.4], growth = 2 }`,
//! growth 1 if left out,
//! `feedforward = { rate = 0.2, gain = 0.5 }`). A spec is written back in the short form
//! where it has one, with 0 for none, so that a written config applied onto any base gives
//! the same servo.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::servo::{BoxMode, Feedforward, ServoError, Window};

/// How a servo acts besides its model and theta (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ServoSpec {
    /// How the action meets the box [-1, 1]^4.
    pub mode: BoxMode,
    /// The spatial window on the feature errors (None: every position weighs 1).
    #[serde(with = "window_form")]
    pub window: Option<Window>,
    /// The feedforward of the prediction residual (None: the one-step servo).
    #[serde(with = "feedforward_form")]
    pub feedforward: Option<Feedforward>,
}

impl ServoSpec {
    /// The spec's keys, in the order they are written.
    pub const KEYS: [&'static str; 3] = ["mode", "window", "feedforward"];

    /// The paper's servo (the `Default`): clip, no window, no feedforward.
    pub fn paper() -> Self {
        Self::default()
    }

    /// Check the window and the feedforward (each against its own ranges).
    pub fn validate(&self) -> Result<(), ServoError> {
        if let Some(w) = &self.window {
            w.validate()?;
        }
        if let Some(f) = &self.feedforward {
            f.validate()?;
        }
        Ok(())
    }

    /// The spec of a JSON object (a Python dict, a parsed string): unknown keys and values of
    /// the wrong form are errors naming them; the result is validated. Keys left out keep the
    /// paper's values.
    pub fn from_json(value: serde_json::Value) -> Result<Self, ServoError> {
        let Some(obj) = value.as_object() else {
            return Err(ServoError::Spec(format!(
                "{value} is not a table of {}",
                Self::KEYS.join(", ")
            )));
        };
        if let Some(k) = obj.keys().find(|k| !Self::KEYS.contains(&k.as_str())) {
            return Err(ServoError::Spec(format!(
                "unknown key {k:?}; valid: {}",
                Self::KEYS.join(", ")
            )));
        }
        let spec: Self =
            serde_json::from_value(value).map_err(|e| ServoError::Spec(e.to_string()))?;
        spec.validate()?;
        Ok(spec)
    }
}

impl From<BoxMode> for ServoSpec {
    /// The paper's servo in box mode `mode`.
    fn from(mode: BoxMode) -> Self {
        Self {
            mode,
            ..Self::default()
        }
    }
}

impl std::str::FromStr for ServoSpec {
    type Err = ServoError;

    /// `"paper"` (or an empty string) is the paper's servo, a JSON object its table form;
    /// otherwise comma-separated `key=value` pairs of [`ServoSpec::KEYS`] (numbers for
    /// `window` and `feedforward`), read by [`ServoSpec::from_json`].
    fn from_str(s: &str) -> Result<Self, ServoError> {
        let s = s.trim();
        if s.is_empty() || s == "paper" {
            return Ok(Self::paper());
        }
        if s.starts_with('{') {
            let v = serde_json::from_str(s).map_err(|e| ServoError::Spec(e.to_string()))?;
            return Self::from_json(v);
        }
        let mut obj = serde_json::Map::new();
        for part in s.split(',') {
            let (k, v) = part.split_once('=').ok_or_else(|| {
                ServoError::Spec(format!(
                    "{part:?} is not key=value (e.g. \"mode=clip,window=0.125,feedforward=0.2\", or \"paper\")"
                ))
            })?;
            let (k, v) = (k.trim(), v.trim());
            let value = match v.parse::<f64>() {
                Ok(x) if k != "mode" => serde_json::json!(x),
                _ => serde_json::json!(v),
            };
            if obj.insert(k.to_string(), value).is_some() {
                return Err(ServoError::Spec(format!("{k:?} given twice")));
            }
        }
        Self::from_json(serde_json::Value::Object(obj))
    }
}

impl std::fmt::Display for ServoSpec {
    /// The string form [`ServoSpec::from_str`] reads back: `mode=..,window=..,feedforward=..`,
    /// or the JSON object where the window or the feedforward has no short form.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = serde_json::to_value(self).map_err(|_| std::fmt::Error)?;
        if v["window"].is_number() && v["feedforward"].is_number() {
            write!(
                f,
                "mode={},window={},feedforward={}",
                self.mode.key(),
                v["window"],
                v["feedforward"]
            )
        } else {
            write!(f, "{v}")
        }
    }
}

/// A number (a sigma; 0 none) or a full [`Window`].
mod window_form {
    use super::*;

    pub fn serialize<S: Serializer>(w: &Option<Window>, s: S) -> Result<S::Ok, S::Error> {
        match w {
            None => s.serialize_f64(0.0),
            Some(w) if w.center == Window::CENTER && w.growth == 1.0 => s.serialize_f64(w.sigma),
            Some(w) => w.serialize(s),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Window>, D::Error> {
        use serde::de::Error;
        match serde_json::Value::deserialize(d)? {
            serde_json::Value::Number(n) => {
                let sigma = n.as_f64().ok_or_else(|| D::Error::custom("window: not a number"))?;
                Ok((sigma != 0.0).then_some(Window {
                    sigma,
                    center: Window::CENTER,
                    growth: 1.0,
                }))
            }
            v @ serde_json::Value::Object(_) => {
                serde_json::from_value(v).map(Some).map_err(D::Error::custom)
            }
            v => Err(D::Error::custom(format!(
                "window = {v}: a sigma (fraction of the image width, 0 for none) or {{ sigma, center, growth }}"
            ))),
        }
    }
}

/// A number (a rate, gain 1; 0 none) or a full [`Feedforward`].
mod feedforward_form {
    use super::*;

    pub fn serialize<S: Serializer>(f: &Option<Feedforward>, s: S) -> Result<S::Ok, S::Error> {
        match f {
            None => s.serialize_f64(0.0),
            Some(f) if f.gain == 1.0 => s.serialize_f64(f.rate),
            Some(f) => f.serialize(s),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Feedforward>, D::Error> {
        use serde::de::Error;
        match serde_json::Value::deserialize(d)? {
            serde_json::Value::Number(n) => {
                let rate = n
                    .as_f64()
                    .ok_or_else(|| D::Error::custom("feedforward: not a number"))?;
                Ok((rate != 0.0).then_some(Feedforward { rate, gain: 1.0 }))
            }
            v @ serde_json::Value::Object(_) => serde_json::from_value(v)
                .map(Some)
                .map_err(D::Error::custom),
            v => Err(D::Error::custom(format!(
                "feedforward = {v}: a rate (0 for none) or {{ rate, gain }}"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn main_job() -> ServoSpec {
        ServoSpec {
            mode: BoxMode::Clip,
            window: Some(Window::centered(0.125).unwrap()),
            feedforward: Feedforward::from_rate(0.2).unwrap(),
        }
    }

    #[test]
    fn every_form_reads_to_the_same_spec() {
        let want = main_job();
        let from_str: ServoSpec = "mode=clip,window=0.125,feedforward=0.2".parse().unwrap();
        let from_json = ServoSpec::from_json(serde_json::json!({
            "mode": "clip", "window": 0.125, "feedforward": 0.2
        }))
        .unwrap();
        let full = ServoSpec::from_json(serde_json::json!({
            "window": {"sigma": 0.125, "center": [0.5, 0.5]},
            "feedforward": {"rate": 0.2, "gain": 1.0}
        }))
        .unwrap();
        assert_eq!((from_str, from_json, full), (want, want, want));
        // Display and serde write what they read.
        assert_eq!(want.to_string().parse::<ServoSpec>().unwrap(), want);
        let v = serde_json::to_value(want).unwrap();
        assert_eq!(
            v,
            serde_json::json!({"mode": "clip", "window": 0.125, "feedforward": 0.2})
        );
        assert_eq!(ServoSpec::from_json(v).unwrap(), want);
        // 0 is none; "paper" and "" are the default; keys left out keep the paper's values.
        for s in ["paper", "", "window=0,feedforward=0", "mode=clip"] {
            assert_eq!(s.parse::<ServoSpec>().unwrap(), ServoSpec::paper(), "{s:?}");
        }
        assert_eq!(
            serde_json::to_value(ServoSpec::paper()).unwrap(),
            serde_json::json!({"mode": "clip", "window": 0.0, "feedforward": 0.0})
        );
        // A window off the centre and a feedforward of another gain keep their full form.
        let odd = ServoSpec {
            mode: BoxMode::Exact,
            window: Some(Window {
                sigma: 0.1,
                center: [0.5, 0.4],
                growth: 1.0,
            }),
            feedforward: Some(Feedforward {
                rate: 0.3,
                gain: 0.5,
            }),
        };
        assert_eq!(odd.to_string().parse::<ServoSpec>().unwrap(), odd);
        let v = serde_json::to_value(odd).unwrap();
        assert_eq!(
            v["window"],
            serde_json::json!({"sigma": 0.1, "center": [0.5, 0.4]})
        );
        assert_eq!(ServoSpec::from_json(v).unwrap(), odd);
        // A window that grows level by level keeps its full form; growth 1 is the short one,
        // and a key the window does not have is an error naming it.
        let grown: ServoSpec =
            "{\"window\": {\"sigma\": 0.0625, \"center\": [0.5, 0.5], \"growth\": 2}}"
                .parse()
                .unwrap();
        assert_eq!(grown.window.unwrap().growth, 2.0);
        assert_eq!(grown.to_string().parse::<ServoSpec>().unwrap(), grown);
        let v = serde_json::to_value(grown).unwrap();
        assert_eq!(v["window"]["growth"], serde_json::json!(2.0));
        let one = ServoSpec::from_json(
            serde_json::json!({"window": {"sigma": 0.125, "center": [0.5, 0.5], "growth": 1}}),
        )
        .unwrap();
        assert_eq!(
            serde_json::to_value(one).unwrap()["window"],
            serde_json::json!(0.125)
        );
        let typo = ServoSpec::from_json(serde_json::json!({"window": {"sigma": 0.1, "grwth": 2}}))
            .unwrap_err()
            .to_string();
        assert!(typo.contains("grwth"), "{typo}");
        let far = ServoSpec::from_json(
            serde_json::json!({"window": {"sigma": 0.1, "center": [0.5, 0.5], "growth": 9}}),
        )
        .unwrap_err()
        .to_string();
        assert!(far.contains("growth"), "{far}");
        // Bundles written before the spec existed ("Clip", full tables) read too.
        let old: ServoSpec = serde_json::from_value(serde_json::json!({
            "mode": "Exact", "window": {"sigma": 0.125, "center": [0.5, 0.5]}
        }))
        .unwrap();
        assert_eq!(old.mode, BoxMode::Exact);
        assert_eq!(old.window, want.window);
        assert_eq!(old.feedforward, None);
    }

    #[test]
    fn the_old_box_spelling_reads_as_exact_and_says_so() {
        use crate::servo::{take_spelling_notes, BOX_SPELLING_NOTE};
        let _ = take_spelling_notes();
        let s: ServoSpec = "mode=box,window=0.125".parse().unwrap();
        assert_eq!(s.mode, BoxMode::Exact);
        assert_eq!(take_spelling_notes(), vec![BOX_SPELLING_NOTE]);
        // The table form and serde (configs, bundles) read it alike; the note is left once.
        let t = ServoSpec::from_json(serde_json::json!({"mode": "box"})).unwrap();
        let u: ServoSpec = serde_json::from_str(r#"{"mode": "box"}"#).unwrap();
        assert_eq!((t.mode, u.mode), (BoxMode::Exact, BoxMode::Exact));
        assert_eq!(take_spelling_notes(), vec![BOX_SPELLING_NOTE]);
        assert!(take_spelling_notes().is_empty());
        // The new spelling leaves no note, and the written form is "exact".
        let e: ServoSpec = "mode=exact".parse().unwrap();
        assert!(take_spelling_notes().is_empty());
        assert_eq!(e, ServoSpec { window: None, ..s });
        assert!(serde_json::to_string(&t).unwrap().contains("\"exact\""));
    }

    #[test]
    fn bad_specs_are_errors_that_say_what_is_wrong() {
        let cases = [
            ("mode=fast", "\"fast\""),
            ("windw=0.1", "unknown key \"windw\""),
            ("window", "key=value"),
            ("window=0.1,window=0.2", "twice"),
            ("window=5", "sigma"),
            ("window=-0.1", "sigma"),
            ("feedforward=2", "rate"),
            ("window=wide", "window = \"wide\""),
        ];
        for (s, want) in cases {
            let e = s.parse::<ServoSpec>().unwrap_err().to_string();
            assert!(e.contains(want), "{s:?}: {e}");
        }
        let e =
            ServoSpec::from_json(serde_json::json!({"feedforward": {"rate": 0.2, "gain": 9.0}}))
                .unwrap_err()
                .to_string();
        assert!(e.contains("gain"), "{e}");
        assert!(ServoSpec::from_json(serde_json::json!(0.125)).is_err());
    }
}
