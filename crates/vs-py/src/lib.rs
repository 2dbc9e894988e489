//! vs-py: the pyo3 bindings, Python module `vservo._core`. Only type conversion and error
//! mapping live here (CONVENTIONS: the polars / tokenizers shape); the work is done by
//! vs-sim, vs-dynamics, vs-features, vs-fqi, vs-baselines and vs-experiment. Users import `vservo`, which re-exports this module with
//! docstrings, type stubs and the gymnasium environments.

mod arrays;
mod classical;
mod classical_run;
mod env;
mod errors;
mod extractor;
mod files;
mod learn;
mod params;
mod protocol;
mod stress;
mod sweep;
mod terms;

use pyo3::prelude::*;

/// Raise a panic inside Rust (tests check that it arrives as `VservoError`, never a crash).
#[pyfunction]
fn _panic_for_tests() -> PyResult<()> {
    errors::guard(|| panic!("deliberate test panic"))
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<env::PyVecTask>()?;
    m.add_class::<env::PyEpisodeQueue>()?;
    m.add_function(wrap_pyfunction!(env::car_model_names, m)?)?;
    m.add_class::<learn::PyDataset>()?;
    m.add_class::<learn::PyStandardizer>()?;
    m.add_class::<learn::PyModel>()?;
    m.add_class::<learn::PyTheta>()?;
    m.add_class::<learn::PyServo>()?;
    m.add_function(wrap_pyfunction!(learn::generate_dynamics_data, m)?)?;
    m.add_function(wrap_pyfunction!(learn::train_dynamics, m)?)?;
    m.add_function(wrap_pyfunction!(learn::fqi, m)?)?;
    m.add_function(wrap_pyfunction!(learn::cem, m)?)?;
    m.add_function(wrap_pyfunction!(learn::imitate, m)?)?;
    m.add_function(wrap_pyfunction!(learn::lambda_search, m)?)?;
    m.add_function(wrap_pyfunction!(learn::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(learn::run_pipeline, m)?)?;
    m.add_function(wrap_pyfunction!(learn::load_servo, m)?)?;
    m.add_function(wrap_pyfunction!(learn::read_servo_bundle, m)?)?;
    m.add_function(wrap_pyfunction!(learn::diagnose, m)?)?;
    m.add_function(wrap_pyfunction!(learn::prepare_artifacts, m)?)?;
    m.add_function(wrap_pyfunction!(learn::default_params, m)?)?;
    m.add_class::<classical::PyQuadKinematics>()?;
    m.add_function(wrap_pyfunction!(classical_run::run_classical, m)?)?;
    m.add_function(wrap_pyfunction!(terms::servo_terms, m)?)?;
    m.add_class::<terms::PyServoTermsBatch>()?;
    m.add_function(wrap_pyfunction!(protocol::protocol_seeds, m)?)?;
    m.add_function(wrap_pyfunction!(protocol::protocol_car_sets, m)?)?;
    m.add_function(wrap_pyfunction!(protocol::eval_stats, m)?)?;
    m.add_function(wrap_pyfunction!(protocol::gain_grid, m)?)?;
    m.add_function(wrap_pyfunction!(protocol::parse_gains, m)?)?;
    m.add_function(wrap_pyfunction!(protocol::gain_search_batch, m)?)?;
    m.add_function(wrap_pyfunction!(protocol::select_gain, m)?)?;
    m.add_function(wrap_pyfunction!(files::block_means, m)?)?;
    m.add_function(wrap_pyfunction!(files::file_sha256, m)?)?;
    m.add_function(wrap_pyfunction!(sweep::sweep_grid, m)?)?;
    m.add_function(wrap_pyfunction!(sweep::sweep_cell_done, m)?)?;
    m.add_function(wrap_pyfunction!(sweep::sweep_merge, m)?)?;
    m.add_function(wrap_pyfunction!(sweep::sweep_artifact_key, m)?)?;
    m.add_function(wrap_pyfunction!(stress::stress, m)?)?;
    m.add_function(wrap_pyfunction!(stress::stress_conditions, m)?)?;
    m.add_function(wrap_pyfunction!(stress::stress_plan, m)?)?;
    m.add_function(wrap_pyfunction!(stress::stress_add_cells, m)?)?;
    m.add_function(wrap_pyfunction!(stress::stress_report, m)?)?;
    m.add_function(wrap_pyfunction!(_panic_for_tests, m)?)?;
    Ok(())
}
