//! The stress suite for Python (`vservo.stress`, `python -m vservo.baselines stress`):
//! conversion only. The suite, its conditions, its resume and its one report writer are
//! `vs_experiment::stress`'s (what `fqi stress` runs).

use std::path::{Path, PathBuf};

use pyo3::prelude::*;
use serde_json::Value;
use vs_experiment::config::RunConfig;
use vs_experiment::stress::{self as suite, FlownCell, StressOptions};
use vs_sim::task::TaskParams;

use crate::errors::{py_err, run_long, value_err, IntoPy, Kind, PyErrSlot};
use crate::learn::{in_pool, progress, thread_pool};
use crate::params::{from_json, to_json};

fn run_dir_checked(run_dir: &Path) -> PyResult<()> {
    if run_dir.join("config.toml").is_file() {
        Ok(())
    } else {
        Err(py_err(
            Kind::NotFound,
            format!(
                "{} is not a finished fqi run directory (no config.toml there)",
                run_dir.display()
            ),
        ))
    }
}

/// The stress conditions, in report order, as (name, what, task): the task is `run_dir`'s
/// (its config.toml) or, without it, the default task, with the condition's edit applied,
/// as a dict in the shape `VecTask(n, task)` takes.
#[pyfunction]
#[pyo3(signature = (run_dir=None))]
pub fn stress_conditions<'py>(
    py: Python<'py>,
    run_dir: Option<PathBuf>,
) -> PyResult<Vec<(String, String, Bound<'py, PyAny>)>> {
    let base = match &run_dir {
        Some(d) => {
            run_dir_checked(d)?;
            RunConfig::from_file(&d.join("config.toml")).py()?.task
        }
        None => TaskParams::default(),
    };
    suite::conditions()
        .into_iter()
        .map(|c| {
            let t = c.task_of(&base).py()?;
            Ok((c.name.to_string(), c.what.to_string(), from_json(py, &t)?))
        })
        .collect()
}

/// Fly the run in `run_dir` (served, paper, zero, ibvs-gt-box) on the stress conditions
/// (`conditions`: names, None: all), keeping the cells of an existing stress.json flown on
/// the same `n_test` and gain; writes stress.md / stress.json and returns the report.
#[pyfunction]
#[pyo3(signature = (run_dir, n_test=100, conditions=None, ibvs_gain=suite::IBVS_GAIN, progress=true, threads=None))]
pub fn stress<'py>(
    py: Python<'py>,
    run_dir: PathBuf,
    n_test: usize,
    conditions: Option<Vec<String>>,
    ibvs_gain: f64,
    progress: bool,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    run_dir_checked(&run_dir)?;
    let only = conditions.unwrap_or_default();
    suite::select_conditions(&only).map_err(|e| value_err(format!("{e:#}")))?;
    let opts = StressOptions {
        n_test,
        only,
        ibvs_gain,
        progress: self::progress(progress),
    };
    let pool = thread_pool(threads)?;
    let slot = PyErrSlot::default();
    let r = run_long(py, &slot, || {
        in_pool(&pool, || suite::run_stress(&run_dir, &opts))
    })?;
    from_json(py, &r)
}

/// What a method flown in Python needs to join the run's stress report: the conditions (each
/// with its `task` dict and `todo`, the car sets whose cell of `method` at `n_test` and
/// `gain` is not yet in stress.json), `episodes` ([{car_set, seed}], the first n_test test
/// episodes per car set, the cells' episodes) and the horizon.
#[pyfunction]
#[pyo3(signature = (run_dir, method, n_test, gain=None, conditions=None))]
pub fn stress_plan<'py>(
    py: Python<'py>,
    run_dir: PathBuf,
    method: &str,
    n_test: usize,
    gain: Option<f64>,
    conditions: Option<Vec<String>>,
) -> PyResult<Bound<'py, PyAny>> {
    run_dir_checked(&run_dir)?;
    let only = conditions.unwrap_or_default();
    suite::select_conditions(&only).map_err(|e| value_err(format!("{e:#}")))?;
    let plan = suite::plan(&run_dir, method, n_test, gain, &only).py()?;
    from_json(py, &plan)
}

/// Merge cells flown in Python into the run's stress.json (created when missing) and
/// re-write stress.md; `cells`: [{condition, cars, method, gain, outcomes: [{cost, steps,
/// kept}] in episode order}]. The statistics are computed in Rust. Returns the report.
#[pyfunction]
pub fn stress_add_cells<'py>(
    py: Python<'py>,
    run_dir: PathBuf,
    cells: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    run_dir_checked(&run_dir)?;
    let cells: Vec<FlownCell> =
        serde_json::from_value(to_json(cells)?).map_err(|e| value_err(format!("cells: {e}")))?;
    let r = suite::add_cells(&run_dir, cells).py()?;
    from_json(py, &r)
}

/// The report of `run_dir/stress.json`, or None when there is none.
#[pyfunction]
pub fn stress_report(py: Python<'_>, run_dir: PathBuf) -> PyResult<Bound<'_, PyAny>> {
    match suite::read_report(&run_dir).py()? {
        Some(r) => from_json(py, &r),
        None => from_json(py, &Value::Null),
    }
}
