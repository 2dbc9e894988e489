//! The classical-baselines experiment from Python (what `baselines classical` runs): a dict of
//! `vs_baselines::ClassicalConfig` overrides in, results.json / results.md written, the
//! results back as a dict. Conversion, validation and file writing only; the experiment is
//! `vs_baselines::run_classical`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use vs_baselines::experiment::validate_config;
use vs_baselines::{classical_markdown, parse_gains, run_classical as run, ClassicalConfig};
use vs_experiment::validate::validate_task;

use crate::errors::{run_long, value_err, IntoPy, PyErrSlot};
use crate::learn::{in_pool, progress, thread_pool};
use crate::params::{from_json, merged};

/// `config` with a `gains` string ("lo:hi:step" or "g1,g2,...", as `baselines --gains`)
/// replaced by its list of gains.
fn with_gain_list<'py>(config: &Bound<'py, PyDict>) -> PyResult<Bound<'py, PyDict>> {
    let c = config.copy()?;
    if let Some(g) = c.get_item("gains")? {
        if let Ok(s) = g.extract::<String>() {
            let gains = parse_gains(&s).map_err(|e| value_err(format!("config: {e}")))?;
            c.set_item("gains", gains)?;
        }
    }
    Ok(c)
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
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
    let over = config.map(with_gain_list).transpose()?;
    let cfg: ClassicalConfig = merged(over.as_ref(), "config")?;
    validate_task(&cfg.task).map_err(|e| value_err(format!("config: {e}")))?;
    validate_config(&cfg).py()?;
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
