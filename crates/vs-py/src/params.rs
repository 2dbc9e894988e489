//! Python keyword dictionaries -> the Rust parameter structs (every struct has a documented
//! `Default` and serde): the defaults, overridden key by key. An unknown key is an error that
//! lists the valid ones, so a typo never passes silently.

use pyo3::prelude::*;
use pyo3::types::PyDict;
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use crate::errors::value_err;

/// A Python object (dict, list, numbers, strings, None) as JSON, through Python's `json`.
pub fn to_json(obj: &Bound<'_, PyAny>) -> PyResult<Value> {
    let py = obj.py();
    let text: String = py
        .import("json")?
        .call_method1("dumps", (obj,))?
        .extract()?;
    serde_json::from_str(&text).map_err(|e| value_err(format!("not JSON-like: {e}")))
}

/// A JSON value as a Python object, through Python's `json`.
pub fn from_json<'py>(py: Python<'py>, v: &impl Serialize) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(v).map_err(|e| value_err(e.to_string()))?;
    py.import("json")?.call_method1("loads", (text,))
}

/// `T::default()` overridden by the entries of `overrides` (nested dicts merge), through
/// the experiment crate's one overlay ([`vs_experiment::config::overlay`]).
pub fn merged<T: Serialize + DeserializeOwned + Default>(
    overrides: Option<&Bound<'_, PyDict>>,
    what: &str,
) -> PyResult<T> {
    let over = match overrides {
        Some(o) => to_json(o.as_any())?,
        None => Value::Object(Default::default()),
    };
    vs_experiment::config::overlay(&T::default(), over)
        .map_err(|e| value_err(format!("{what}: {e}")))
}

/// `parsed`, after passing on what the servo's parsers noted while reading it (an old
/// spelling read as its new one, e.g. box mode "box" as "exact") as a `FutureWarning`.
fn noted<T>(py: Python<'_>, parsed: PyResult<T>) -> PyResult<T> {
    for note in vs_dynamics::servo::take_spelling_notes() {
        let msg = std::ffi::CString::new(note).expect("a note has no NUL");
        let category = py.get_type::<pyo3::exceptions::PyFutureWarning>();
        PyErr::warn(py, category.as_any(), &msg, 1)?;
    }
    parsed
}

/// A Python `servo=` argument as a [`vs_dynamics::ServoSpec`]: None is the base config's
/// servo (the main job's, what every entry point starts from), a str the spec's string form
/// (`"mode=clip,window=0.125,feedforward=0.2"`, `"paper"`), a dict its table form
/// (`{"mode": "clip", "window": 0.125, "feedforward": 0.2}`); both are read by the servo
/// crate's one parser. A bad spec is a ValueError naming what is wrong.
pub fn servo_spec(servo: Option<&Bound<'_, PyAny>>) -> PyResult<vs_dynamics::ServoSpec> {
    let bad = |e: vs_dynamics::ServoError| value_err(e.to_string());
    match servo {
        None => Ok(vs_experiment::config::RunConfig::default().servo),
        Some(s) if s.is_none() => Ok(vs_experiment::config::RunConfig::default().servo),
        Some(s) => {
            if let Ok(text) = s.extract::<String>() {
                noted(s.py(), text.parse().map_err(bad))
            } else if s.cast::<PyDict>().is_ok() {
                let json = to_json(s)?;
                noted(s.py(), vs_dynamics::ServoSpec::from_json(json).map_err(bad))
            } else {
                Err(pyo3::exceptions::PyTypeError::new_err(format!(
                    "servo must be None, a str (\"mode=clip,window=0.125,feedforward=0.2\", \"paper\") or a dict, got {}",
                    s.get_type().name()?
                )))
            }
        }
    }
}

/// A Python `config=` argument as the run config: None is the base config (the main job's),
/// a dict its overrides (the shape of a run directory's config.toml), a str or path a TOML
/// config file (`configs/paper.toml`, a run's `config.toml`) over the base, as `fqi --config`
/// reads it.
pub fn run_config(config: Option<&Bound<'_, PyAny>>) -> PyResult<vs_experiment::config::RunConfig> {
    use vs_experiment::config::RunConfig;
    let Some(c) = config.filter(|c| !c.is_none()) else {
        return Ok(RunConfig::default());
    };
    if let Ok(d) = c.cast::<PyDict>() {
        return noted(c.py(), merged(Some(d), "config"));
    }
    match c.extract::<std::path::PathBuf>() {
        Ok(path) => {
            if !path.exists() {
                return Err(crate::errors::py_err(
                    crate::errors::Kind::NotFound,
                    format!("config file {} does not exist", path.display()),
                ));
            }
            let read = RunConfig::from_file(&path).map_err(|e| value_err(format!("config {e}")));
            noted(c.py(), read)
        }
        Err(_) => Err(pyo3::exceptions::PyTypeError::new_err(format!(
            "config must be None, a dict of overrides or a TOML file's path, got {}",
            c.get_type().name()?
        ))),
    }
}
