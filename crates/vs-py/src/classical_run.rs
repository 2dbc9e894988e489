//! The classical-baselines experiment from Python (what `baselines classical` runs): a dict of
//! `vs_baselines::ClassicalConfig` overrides in, results.json / results.md written, the
//! results back as a dict. Conversion, validation and file writing only; the experiment is
//! `vs_baselines::run_classical`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use serde_json::Value;
use vs_baselines::experiment::validate_config;
use vs_baselines::{classical_markdown, parse_gains, run_classical as run, ClassicalConfig};
use vs_experiment::validate::validate_task;

use crate::errors::{run_long, value_err, PyErrSlot};
use crate::learn::{in_pool, progress, thread_pool};
use crate::params::{from_json, to_json};

/// The ClassicalConfig of the overrides `over` (JSON of a Python dict: ClassicalConfig's
/// keys, `gains` a list or a "lo:hi:step" / "g1,g2,..." string, as `baselines --gains`),
/// validated; the message names what is wrong.
pub fn classical_config(mut over: Value) -> Result<ClassicalConfig, String> {
    if let Some(Value::String(s)) = over.get("gains") {
        let gains = parse_gains(s).map_err(|e| format!("config: {e}"))?;
        over["gains"] = gains.into();
    }
    let cfg: ClassicalConfig = vs_experiment::config::overlay(&ClassicalConfig::default(), over)
        .map_err(|e| format!("config: {e}"))?;
    validate_task(&cfg.task).map_err(|e| format!("config: {e}"))?;
    validate_config(&cfg).map_err(|e| e.to_string())?;
    Ok(cfg)
}

pub fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    vs_dynamics::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// The classical IBVS/PBVS baselines on ground truth (`baselines classical`): per variant,
/// gain selection on the validation trajectories, then the first `n_test` test trajectories
/// with train and novel cars. `config`: overrides of ClassicalConfig's defaults (`variants`,
/// `gains` as a list or a "lo:hi:step" string, `n_test`, `parallel`, `interaction`, `task`);
/// an unknown key or a value out of range is an error before `out` is created. Writes
/// `out/results.json` and `out/results.md`; returns results.json's content as a dict.
/// `threads` (>= 1) sizes the Rust thread pool (None: all cores).
#[pyfunction]
#[pyo3(signature = (config=None, out=PathBuf::from("runs/classical"), progress=true, threads=None))]
pub fn run_classical<'py>(
    py: Python<'py>,
    config: Option<&Bound<'py, PyDict>>,
    out: PathBuf,
    progress: bool,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    let over = match config {
        Some(c) => to_json(c.as_any())?,
        None => Value::Object(Default::default()),
    };
    let cfg = classical_config(over).map_err(value_err)?;
    let pool = thread_pool(threads)?;
    let slot = PyErrSlot::default();
    let r = run_long(py, &slot, || -> anyhow::Result<_> {
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        let res = in_pool(&pool, || run(&cfg, self::progress(progress)))
            .context("classical baselines")?;
        write(
            &out.join("results.json"),
            &serde_json::to_string_pretty(&res)?,
        )?;
        write(&out.join("results.md"), &classical_markdown(&res))?;
        Ok(res)
    })?;
    from_json(py, &r)
}
