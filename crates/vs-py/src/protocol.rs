//! The evaluation protocol's numbers for Python (SPEC 7): its seeds, mean ± standard error
//! and the baselines' gain grid, from the Rust code that the pipeline uses, so the Python
//! baselines restate none of them.

use pyo3::prelude::*;
use pyo3::types::PyDict;
use vs_protocol::{CarSet, EvalStats, Seeds};

use crate::errors::{guard, IntoPy};

/// The protocol's seed ranges: `validation_base`, `n_validation`, `test_base`, `n_test`,
/// `train_base`, `cem_base`, `per_iter`, `aggregate_base`, `trpo_base` (TRPO's training
/// stream) and `data_base` (the data set's default first seed) (vs_protocol::Seeds).
#[pyfunction]
pub fn protocol_seeds(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("validation_base", Seeds::VALIDATION_BASE)?;
    d.set_item("n_validation", Seeds::N_VALIDATION)?;
    d.set_item("test_base", Seeds::TEST_BASE)?;
    d.set_item("n_test", Seeds::N_TEST)?;
    d.set_item("train_base", Seeds::TRAIN_BASE)?;
    d.set_item("cem_base", Seeds::CEM_BASE)?;
    d.set_item("per_iter", Seeds::PER_ITER)?;
    d.set_item("aggregate_base", Seeds::AGGREGATE_BASE)?;
    d.set_item("trpo_base", Seeds::TRPO_BASE)?;
    d.set_item("data_base", Seeds::DATA_BASE)?;
    Ok(d)
}

/// The protocol's car-set names, train first (the order of every results table):
/// `["train", "novel"]` (vs_protocol::CarSet::ALL).
#[pyfunction]
pub fn protocol_car_sets() -> Vec<&'static str> {
    CarSet::ALL.map(CarSet::name).to_vec()
}

/// (mean, standard error) of trajectory costs, as every results table reports them (sample
/// std with n - 1, over sqrt n; 0 for one cost). Empty or non-finite costs raise.
#[pyfunction]
pub fn eval_stats(costs: Vec<f64>) -> PyResult<(f64, f64)> {
    guard(|| {
        let s = EvalStats::from_costs(costs).py()?;
        Ok((s.mean, s.stderr))
    })
}

/// The gains `lo, lo + step, ..., hi` of a gain search (0.05:2.0:0.05 is the protocol's 40).
#[pyfunction]
pub fn gain_grid(lo: f64, hi: f64, step: f64) -> PyResult<Vec<f64>> {
    guard(|| vs_baselines::gain_grid(lo, hi, step).py())
}

/// Gains written as `lo:hi:step` or `g1,g2,...`.
#[pyfunction]
pub fn parse_gains(gains: &str) -> PyResult<Vec<f64>> {
    guard(|| vs_baselines::parse_gains(gains).py())
}

/// The gain search's batch on the protocol's validation episodes: every gain on every
/// episode, gain-major, as `(gain, car_set, seed)` (vs_baselines::gain_search_batch, the
/// batch `baselines classical` rolls out).
#[pyfunction]
pub fn gain_search_batch(gains: Vec<f64>) -> Vec<(f64, &'static str, u64)> {
    vs_baselines::gain_search_batch(&gains, &Seeds::validation())
        .into_iter()
        .map(|(g, e)| (g, e.car_set.name(), e.seed))
        .collect()
}

/// The gain search's outcome from the costs of its batch (one per (gain, episode),
/// gain-major, as `gain_search_batch` lays it out): a dict `{"points": [{"gain",
/// "validation": {"mean", "stderr", "costs"}}], "best"}`, best the lowest mean validation
/// cost (the smallest such gain on ties) (vs_baselines::select_gain_by_costs).
#[pyfunction]
pub fn select_gain<'py>(
    py: Python<'py>,
    gains: Vec<f64>,
    costs: Vec<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let s = guard(|| vs_baselines::select_gain_by_costs(&gains, &costs).py())?;
    crate::params::from_json(py, &s)
}
