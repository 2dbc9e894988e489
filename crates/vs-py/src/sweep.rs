//! The sweep engine's pieces for `vservo.sweep` (Ray schedules the cells; everything else
//! is `vs_experiment::sweep`, the engine `fqi sweep` runs): grid files expanded into cells,
//! the reuse check, the merged tables.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyDict;
use vs_baselines::{finished_classical, merge_classical, merged_csv, merged_markdown};
use vs_experiment::artifacts::cache_keys;
use vs_experiment::config::{overlay, RunConfig};
use vs_experiment::sweep::{finished_run, merge_dir, Grid, GridKind, CELLS};

use crate::classical_run::{classical_config, write};

use crate::errors::value_err;
use crate::params::{from_json, to_json};

/// The grid file at `path` expanded (with `[budgets.<budget>]` over `[base]`): a dict with
/// name, kind, cpus_per_cell, memory_gb and cells (name, label, point as [key, value]
/// pairs, overrides).
#[pyfunction]
#[pyo3(signature = (path, budget=None))]
pub fn sweep_grid<'py>(
    py: Python<'py>,
    path: PathBuf,
    budget: Option<String>,
) -> PyResult<Bound<'py, PyAny>> {
    let text = std::fs::read_to_string(&path)
        .map_err(|e| pyo3::exceptions::PyOSError::new_err(format!("{}: {e}", path.display())))?;
    let name = path
        .file_stem()
        .map_or("sweep".into(), |s| s.to_string_lossy());
    let grid = Grid::from_toml(&text, &name, budget.as_deref())
        .map_err(|e| value_err(format!("{}: {e:#}", path.display())))?;
    from_json(py, &grid)
}

/// Whether `dir` holds a finished run of exactly the cell config `overrides`: for a
/// `"pipeline"` cell a run onto the library default (as `vservo.run_pipeline` runs it), for a
/// `"classical"` one a run of its ClassicalConfig (as `vservo.run_classical` runs it). The
/// sweep reuses it.
#[pyfunction]
#[pyo3(signature = (dir, overrides, kind="pipeline"))]
pub fn sweep_cell_done(dir: PathBuf, overrides: &Bound<'_, PyDict>, kind: &str) -> PyResult<bool> {
    let over = to_json(overrides.as_any())?;
    match kind {
        "pipeline" => Ok(overlay(&RunConfig::default(), over)
            .ok()
            .is_some_and(|cfg| finished_run(&dir, &cfg).is_some())),
        "classical" => Ok(classical_config(over)
            .ok()
            .is_some_and(|cfg| finished_classical(&dir, &cfg).is_some())),
        _ => Err(value_err(format!(
            "kind must be pipeline or classical, got {kind:?}"
        ))),
    }
}

/// Merge the finished cells of `grid` (the dict of `sweep_grid`) in the sweep directory
/// `out` into `out/results.md` and `results.csv` (and, for a pipeline grid, `results.json`);
/// returns the merged results: a pipeline grid's validation picks and runs, a classical
/// grid's rows (one per cell and variant, vs_baselines::merge_classical).
#[pyfunction]
#[pyo3(signature = (out, grid, seconds=0.0, budget_seconds=None))]
pub fn sweep_merge<'py>(
    py: Python<'py>,
    out: PathBuf,
    grid: &Bound<'py, PyDict>,
    seconds: f64,
    budget_seconds: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let grid: Grid = serde_json::from_value(to_json(grid.as_any())?)
        .map_err(|e| value_err(format!("grid: {e}")))?;
    if grid.kind == GridKind::Classical {
        // Cells whose config does not parse failed alone; they have no row.
        let cells = grid.cells.iter().filter_map(|c| {
            let cfg = classical_config(c.overrides.clone()).ok()?;
            Some((c.name.clone(), c.other_axes("variant"), cfg))
        });
        let rows = merge_classical(cells, &out.join(CELLS));
        let written = write(&out.join("results.md"), &merged_markdown(&rows))
            .and_then(|()| write(&out.join("results.csv"), &merged_csv(&rows)));
        written.map_err(|e| value_err(format!("{e:#}")))?;
        return from_json(py, &rows);
    }
    let res = merge_dir(&grid, &RunConfig::default(), &out, budget_seconds, seconds)
        .map_err(|e| value_err(format!("{e:#}")))?;
    from_json(py, &res)
}

/// Which shared artifact of `stage` ("data", "features", "model") the cell config `overrides`
/// needs: the cache's own content key (`vs_experiment::pipeline::cache_keys`), with the
/// weights file standing in for the extractor's fingerprint. Cells with one key share one
/// build. A config that does not parse gets a key of its own (its cell fails alone).
#[pyfunction]
pub fn sweep_artifact_key(overrides: &Bound<'_, PyDict>, stage: &str) -> PyResult<String> {
    let k = match stage {
        "data" => 0,
        "features" => 1,
        "model" => 2,
        _ => {
            return Err(value_err(format!(
                "stage must be data, features or model, got {stage:?}"
            )))
        }
    };
    let over = to_json(overrides.as_any())?;
    let Ok(cfg) = overlay(&RunConfig::default(), over.clone()) else {
        return Ok(format!("unparsed:{over}"));
    };
    let weights = format!("{:?}", cfg.feature_weights);
    let keys = cache_keys(&cfg, &weights).map_err(|e| value_err(format!("{e:#}")))?;
    Ok(keys[k].clone())
}
