//! Sweeps: a grid of runs, its cells, their reuse and the merged results. This is the one
//! sweep engine of the project; it has two schedulers, which share everything here:
//! `fqi sweep` runs the cells one after another in this process ([`run_grid`]), and
//! `python -m vservo.sweep` runs them as Ray tasks (through the bindings: `sweep_grid`
//! expands the grid file, `sweep_cell_done` decides reuse, `sweep_merge` writes the
//! tables). Both lay a sweep directory out the same way, `OUT/cells/<cell>/` (a run
//! directory each) beside the merged `OUT/results.md`, `OUT/results.csv` and
//! `OUT/results.json`, so either can resume a sweep the other began.
//!
//! A grid file (see `sweeps/*.toml`):
//!
//! ```toml
//! [sweep]
//! name = "table1"
//! kind = "pipeline"            # or "classical" (the IBVS/PBVS baselines; Ray only)
//! cpus_per_cell = 2            # each cell's threads (and torch threads); Ray's num_cpus
//! memory_gb = 4                # Ray's memory of a cell (or {default = 4, "<features>" = 12})
//!
//! [base]                       # overrides shared by every cell (config.toml's shape)
//! methods = ["unweighted", "fqi"]
//!
//! [grid]                       # axes: their cartesian product gives the cells
//! features = ["pixels", "efficientnet-lite0:block3"]
//! seed = [0, 1, 2]
//!
//! [budgets.small]              # overrides chosen with --budget small (merged over [base])
//! n_test = 20
//! ```
//!
//! An axis is a config key (`features`, `n_f`, `methods`), a dotted key (`train.iterations`),
//! `seed` (every seed of a pipeline run, as `fqi --seed` sets them) or, for a classical grid,
//! `variant` (that cell's one variant).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::config::{merge, overlay, seed_overrides, Method, RunConfig};
use crate::pipeline::{result_rows, resume, run, write, RunResults};
use crate::report::{results_markdown, ResultRow};
use crate::resume::{RunState, CHECKPOINTS, RUN_STATE};
use vs_protocol::Progress;

/// The sub-directory of a sweep directory that holds one run directory per cell.
pub const CELLS: &str = "cells";

/// What a grid's cells run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GridKind {
    /// The learning pipeline (a [`RunConfig`] each).
    Pipeline,
    /// The classical IBVS/PBVS baselines (vs-baselines' `ClassicalConfig` each).
    Classical,
}

/// One run of a sweep: its directory name, its point of the grid and the overrides it
/// applies onto the scheduler's base config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Directory name under `OUT/cells/` (the point, made safe, plus a digest).
    pub name: String,
    /// How tables name it: the values of the point (e.g. `efficientnet-lite0:block6@os8`,
    /// or `features=pixels, seed=1` for a grid of several axes).
    pub label: String,
    /// Axis -> value, in the grid's (sorted) axis order.
    pub point: Vec<(String, Value)>,
    /// The config overrides of this cell: [base], the budget's, then the point's.
    pub overrides: Value,
}

/// A grid file, expanded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    pub name: String,
    pub kind: GridKind,
    /// Threads of one cell (Ray's `num_cpus`; a pipeline cell's torch threads).
    pub cpus_per_cell: usize,
    /// Ray's memory per cell in GB: `default`, and per `features` value.
    pub memory_gb: BTreeMap<String, f64>,
    pub cells: Vec<Cell>,
}

fn text_of(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        Value::Array(a) => a.iter().map(text_of).collect::<Vec<_>>().join("-"),
        other => other.to_string(),
    }
}

/// Set `key` (dotted, or a grid's special axis) of `cfg` to `value`.
fn set(cfg: &mut Value, key: &str, value: Value, kind: GridKind) -> Result<()> {
    if kind == GridKind::Classical && key == "variant" {
        cfg["variants"] = json!([value]);
        return Ok(());
    }
    if kind == GridKind::Pipeline && key == "seed" {
        let seed = value
            .as_u64()
            .with_context(|| format!("grid axis seed: {value} is not a seed (an integer >= 0)"))?;
        merge(cfg, seed_overrides(seed));
        return Ok(());
    }
    let mut d = cfg;
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().unwrap_or(key);
    for p in parts {
        if !d.get(p).is_some_and(Value::is_object) {
            d[p] = json!({});
        }
        d = &mut d[p];
    }
    if !d.is_object() {
        bail!("grid axis {key}: its parent is not a table");
    }
    d[last] = value;
    Ok(())
}

impl Grid {
    /// Expand a grid file's text (`default_name` when `[sweep]` has no name), with the
    /// overrides of `[budgets.<budget>]` merged over `[base]` when asked for.
    pub fn from_toml(text: &str, default_name: &str, budget: Option<&str>) -> Result<Self> {
        let file: toml::Table = toml::from_str(text).context("parsing the grid file")?;
        let file = serde_json::to_value(file)?;
        let known = ["sweep", "base", "grid", "budgets"];
        if let Some(k) = file
            .as_object()
            .and_then(|o| o.keys().find(|k| !known.contains(&k.as_str())))
        {
            bail!("unknown table [{k}] (a grid file has {})", known.join(", "));
        }
        let meta = file.get("sweep").cloned().unwrap_or(json!({}));
        let kind: GridKind = match meta.get("kind") {
            None => GridKind::Pipeline,
            Some(k) => serde_json::from_value(k.clone()).map_err(|_| {
                anyhow::anyhow!("[sweep] kind must be 'pipeline' or 'classical', got {k}")
            })?,
        };
        let name = match meta.get("name") {
            None => default_name.to_string(),
            Some(Value::String(s)) => s.clone(),
            Some(v) => bail!("[sweep] name must be a string, got {v}"),
        };
        let cpus_per_cell = match meta.get("cpus_per_cell") {
            None => 1,
            Some(v) => v.as_u64().filter(|&c| c >= 1).with_context(|| {
                format!("[sweep] cpus_per_cell must be an integer >= 1, got {v}")
            })? as usize,
        };
        let mut memory_gb = BTreeMap::new();
        match meta.get("memory_gb") {
            None => {}
            Some(Value::Object(o)) => {
                for (k, v) in o {
                    let gb = v
                        .as_f64()
                        .with_context(|| format!("[sweep] memory_gb.{k} must be a number"))?;
                    memory_gb.insert(k.clone(), gb);
                }
            }
            Some(v) => {
                let gb = v
                    .as_f64()
                    .context("[sweep] memory_gb must be a number or a table")?;
                memory_gb.insert("default".into(), gb);
            }
        }
        memory_gb.entry("default".into()).or_insert(4.0);
        let mut base = file.get("base").cloned().unwrap_or(json!({}));
        if let Some(b) = budget {
            let budgets = file.get("budgets").and_then(Value::as_object);
            let Some(over) = budgets.and_then(|t| t.get(b)) else {
                let have: Vec<&str> = budgets
                    .map(|t| t.keys().map(String::as_str).collect())
                    .unwrap_or_default();
                bail!(
                    "no [budgets.{b}] (have: {})",
                    if have.is_empty() {
                        "none".into()
                    } else {
                        have.join(", ")
                    }
                );
            };
            merge(&mut base, over.clone());
        }
        if kind == GridKind::Pipeline && base.get("torch_threads").is_none() {
            base["torch_threads"] = json!(cpus_per_cell);
        }
        let axes = file
            .get("grid")
            .and_then(Value::as_object)
            .filter(|a| !a.is_empty())
            .context("[grid] needs at least one axis")?;
        let mut list = Vec::new();
        for (k, v) in axes {
            match v.as_array() {
                Some(vals) if !vals.is_empty() => list.push((k.clone(), vals.clone())),
                _ => bail!("grid axis {k:?} must be a non-empty list"),
            }
        }
        Self::expand(name, kind, cpus_per_cell, memory_gb, base, list)
    }

    /// A pipeline grid of one axis (e.g. `features` for `fqi sweep --layers`), no base.
    pub fn axis(name: &str, key: &str, values: &[Value]) -> Result<Self> {
        if values.is_empty() {
            bail!("a sweep needs at least one value of {key}");
        }
        let memory = BTreeMap::from([("default".to_string(), 4.0)]);
        let axes = vec![(key.to_string(), values.to_vec())];
        Self::expand(name.into(), GridKind::Pipeline, 1, memory, json!({}), axes)
    }

    fn expand(
        name: String,
        kind: GridKind,
        cpus_per_cell: usize,
        memory_gb: BTreeMap<String, f64>,
        base: Value,
        axes: Vec<(String, Vec<Value>)>,
    ) -> Result<Self> {
        let mut points: Vec<Vec<(String, Value)>> = vec![Vec::new()];
        for (k, vals) in &axes {
            points = points
                .into_iter()
                .flat_map(|p| {
                    vals.iter().map(move |v| {
                        let mut p = p.clone();
                        p.push((k.clone(), v.clone()));
                        p
                    })
                })
                .collect();
        }
        let mut cells = Vec::with_capacity(points.len());
        for point in points {
            let mut overrides = base.clone();
            for (k, v) in &point {
                set(&mut overrides, k, v.clone(), kind)?;
            }
            let parts: Vec<String> = point
                .iter()
                .map(|(k, v)| format!("{}={}", k.rsplit('.').next().unwrap_or(k), text_of(v)))
                .collect();
            let text = parts.join("_");
            let safe: String = text
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || "=-_.".contains(c) {
                        c
                    } else {
                        '-'
                    }
                })
                .take(80)
                .collect();
            let digest = hex(&Sha256::digest(text.as_bytes()))[..6].to_string();
            let label = if point.len() == 1 {
                text_of(&point[0].1)
            } else {
                parts.join(", ")
            };
            cells.push(Cell {
                name: format!("{safe}_{digest}"),
                label,
                point,
                overrides,
            });
        }
        let mut seen = std::collections::HashSet::new();
        if let Some(c) = cells.iter().find(|c| !seen.insert(c.name.clone())) {
            bail!("two cells of the grid are the same point ({})", c.label);
        }
        Ok(Self {
            name,
            kind,
            cpus_per_cell,
            memory_gb,
            cells,
        })
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

impl Cell {
    /// The cell's point but for the axis `shown` (which a table shows in a column of its
    /// own), as `key=value, ...` with dotted keys by their last part ("" when none).
    pub fn other_axes(&self, shown: &str) -> String {
        self.point
            .iter()
            .filter(|(k, _)| k != shown)
            .map(|(k, v)| format!("{}={}", k.rsplit('.').next().unwrap_or(k), text_of(v)))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The cell's whole run config: its overrides applied onto `base` (the scheduler's),
    /// validated (errors name the key path).
    pub fn config(&self, base: &RunConfig) -> Result<RunConfig> {
        let cfg: RunConfig = overlay(base, self.overrides.clone())
            .with_context(|| format!("cell {}", self.label))?;
        cfg.validate()
            .with_context(|| format!("cell {}", self.label))?;
        Ok(cfg)
    }
}

/// Whether two configs make the same run (they may differ in what is only shown: whether
/// training prints its progress).
fn same_run(a: &RunConfig, b: &RunConfig) -> bool {
    let quiet = |c: &RunConfig| {
        let mut c = c.clone();
        c.train.quiet = false;
        c
    };
    quiet(a) == quiet(b)
}

/// A finished run in `dir` of exactly `cfg` (a sweep reuses it), if there is one.
pub fn finished_run(dir: &Path, cfg: &RunConfig) -> Option<RunResults> {
    std::fs::read_to_string(dir.join("results.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<RunResults>(&t).ok())
        .filter(|r| same_run(&r.config, cfg))
}

/// The sweep's merged results: each finished cell's run and validation's picks.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SweepResults {
    /// Each finished cell's label, in grid order.
    #[serde(default)]
    pub cells: Vec<String>,
    /// Each finished cell's run, in the order of `cells`.
    pub runs: Vec<RunResults>,
    /// The cell whose FQI theta had the lowest validation cost (validation's pick), with
    /// that cost; None when no run had FQI.
    pub validation_pick: Option<(String, f64)>,
    /// The budget of a whole run, in seconds (None: no budget).
    #[serde(default)]
    pub budget_seconds: Option<f64>,
    /// Each run's whole-run time as a fresh run would take it: its wall time with the shared
    /// data set's build time in place of its own (a run that reused the images counts the
    /// run that rendered them), in the order of `runs`.
    #[serde(default)]
    pub fresh_seconds: Vec<f64>,
    /// Validation's pick among the runs whose `fresh_seconds` fit the budget.
    #[serde(default)]
    pub budget_pick: Option<(String, f64)>,
    pub seconds: f64,
}

/// Lowest FQI validation cost of a run (its curve's best point), if it ran FQI.
fn fqi_validation(r: &RunResults) -> Option<f64> {
    let fqi = r.results.iter().find(|m| m.method == Method::Fqi)?;
    let best = fqi
        .curve
        .iter()
        .map(|p| p.mean)
        .fold(f64::INFINITY, f64::min);
    best.is_finite().then_some(best)
}

/// Seconds of the stage `name` of a run (0 when absent).
fn stage_seconds(r: &RunResults, name: &str) -> f64 {
    r.stages
        .iter()
        .filter(|s| s.name == name)
        .map(|s| s.seconds)
        .sum()
}

/// Validation's picks over finished runs `(label, run)`: overall, and among the runs whose
/// fresh whole-run time fits `budget_seconds`.
pub fn merge_runs(
    runs: Vec<(String, RunResults)>,
    budget_seconds: Option<f64>,
    seconds: f64,
) -> SweepResults {
    let (cells, runs): (Vec<String>, Vec<RunResults>) = runs.into_iter().unzip();
    let pick = |within: &dyn Fn(usize) -> bool| {
        runs.iter()
            .enumerate()
            .filter(|(i, _)| within(*i))
            .filter_map(|(i, r)| Some((cells[i].clone(), fqi_validation(r)?)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    };
    let validation_pick = pick(&|_| true);
    const DATA: &str = "dynamics data";
    let data_build = runs
        .iter()
        .map(|r| stage_seconds(r, DATA))
        .fold(0.0, f64::max);
    let fresh_seconds: Vec<f64> = runs
        .iter()
        .map(|r| r.seconds - stage_seconds(r, DATA) + data_build)
        .collect();
    let budget_pick = budget_seconds.and_then(|b| pick(&|i| fresh_seconds[i] <= b));
    SweepResults {
        cells,
        runs,
        validation_pick,
        budget_seconds,
        fresh_seconds,
        budget_pick,
        seconds,
    }
}

/// The merged table's rows: one per (cell, method); the feature column names the cell's
/// other axes when the grid has more than `features`.
fn merged_rows(res: &SweepResults, labels_extra: &[String]) -> Vec<ResultRow> {
    res.runs
        .iter()
        .zip(labels_extra)
        .flat_map(|(r, extra)| {
            let mut rows = result_rows(&r.config, &r.results);
            if !extra.is_empty() {
                for row in &mut rows {
                    row.features = format!("{} ({extra})", row.features);
                }
            }
            rows
        })
        .collect()
}

/// Write `OUT/results.md` (the main table's shape), `OUT/results.csv` (one row per cell and
/// method) and `OUT/results.json` (everything, [`SweepResults`]).
pub fn write_merged(out: &Path, grid: &Grid, res: &SweepResults) -> Result<()> {
    let extra: Vec<String> = res
        .cells
        .iter()
        .map(|label| {
            let cell = grid.cells.iter().find(|c| &c.label == label);
            cell.map(|c| c.other_axes("features")).unwrap_or_default()
        })
        .collect();
    let rows = merged_rows(res, &extra);
    write(&out.join("results.md"), &results_markdown(&rows))?;
    let mut csv = String::from(
        "cell,features,method,trajectories,selection_trajectories,train_mean,train_se,train_n,\
         novel_mean,novel_se,novel_n\n",
    );
    let mut k = 0;
    for (label, r) in res.cells.iter().zip(&res.runs) {
        for row in rows.iter().skip(k).take(r.results.len()) {
            let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
            csv.push_str(&format!(
                "{},{},{},{},{},{},{}\n",
                q(label),
                q(&row.features),
                q(&row.method),
                row.training_trajectories,
                row.selection_trajectories,
                row.train_cars.csv_fields(),
                row.novel_cars.csv_fields(),
            ));
        }
        k += r.results.len();
    }
    write(&out.join("results.csv"), &csv)?;
    write(
        &out.join("results.json"),
        &serde_json::to_string_pretty(res)?,
    )
}

/// The finished cells of `grid` in `out` (a cell counts when its results.json holds its
/// config on `base`), merged and written ([`write_merged`]).
pub fn merge_dir(
    grid: &Grid,
    base: &RunConfig,
    out: &Path,
    budget_seconds: Option<f64>,
    seconds: f64,
) -> Result<SweepResults> {
    let mut runs = Vec::new();
    for c in &grid.cells {
        let Ok(cfg) = c.config(base) else { continue };
        if let Some(r) = finished_run(&out.join(CELLS).join(&c.name), &cfg) {
            runs.push((c.label.clone(), r));
        }
    }
    let res = merge_runs(runs, budget_seconds, seconds);
    write_merged(out, grid, &res)?;
    Ok(res)
}

/// Run every cell of the pipeline grid `grid` (overrides onto `base`) one after another,
/// sharing the cache (the data set's images are rendered once), each into
/// `out/cells/<cell>`; a cell whose results.json already holds its config is reused and an
/// interrupted one continues from its checkpoints, so an interrupted sweep resumes where it
/// stopped. Writes the merged tables after every cell and prints validation's picks,
/// overall and among the runs that fit `budget_seconds` as fresh runs.
pub fn run_grid(
    grid: &Grid,
    base: &RunConfig,
    out: &Path,
    cache: &Path,
    budget_seconds: Option<f64>,
    progress: Progress,
) -> Result<SweepResults> {
    let t0 = Instant::now();
    if grid.kind != GridKind::Pipeline {
        bail!(
            "grid {}: a classical grid runs with `python -m vservo.sweep` (or `baselines classical` per config)",
            grid.name
        );
    }
    // Every cell's whole config must validate before any work starts.
    let configs = grid
        .cells
        .iter()
        .map(|c| c.config(base))
        .collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(out.join(CELLS))
        .with_context(|| format!("creating {}", out.join(CELLS).display()))?;
    let mut runs = Vec::new();
    for (c, cfg) in grid.cells.iter().zip(&configs) {
        let dir = out.join(CELLS).join(&c.name);
        let r = match finished_run(&dir, cfg) {
            Some(r) => {
                eprintln!("sweep: {}: reusing {}", c.label, dir.display());
                r
            }
            None => {
                // An interrupted run of this very config continues from its checkpoints.
                let interrupted = std::fs::read(dir.join(CHECKPOINTS).join(RUN_STATE))
                    .ok()
                    .and_then(|b| serde_json::from_slice::<RunState>(&b).ok())
                    .is_some_and(|s| same_run(&s.requested, cfg));
                if interrupted {
                    eprintln!("sweep: {}: resuming {}", c.label, dir.display());
                    resume(&dir, Some(cache), progress)?
                } else {
                    eprintln!("sweep: {} -> {}", c.label, dir.display());
                    run(cfg, &dir, cache, progress)?
                }
            }
        };
        runs.push((c.label.clone(), r));
        // The merged table so far, so a long sweep shows its progress on disk.
        let so_far = merge_runs(runs.clone(), budget_seconds, t0.elapsed().as_secs_f64());
        write_merged(out, grid, &so_far)?;
    }
    let res = merge_runs(runs, budget_seconds, t0.elapsed().as_secs_f64());
    if let Some((f, v)) = &res.validation_pick {
        eprintln!("sweep: validation picks {f} (FQI validation cost {v:.3})");
    }
    if let Some(b) = budget_seconds {
        match &res.budget_pick {
            Some((f, v)) => eprintln!(
                "sweep: within the budget of {b:.0} s a run, validation picks {f} (FQI \
                 validation cost {v:.3})"
            ),
            None => eprintln!("sweep: no run with FQI fits the budget of {b:.0} s"),
        }
    }
    write_merged(out, grid, &res)?;
    Ok(res)
}
