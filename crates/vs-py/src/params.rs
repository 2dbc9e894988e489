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
