//! `fqi stress RUN_DIR` (issue 36): flags to [`StressOptions`]; the suite, ground-truth-box
//! IBVS among its methods, and its resume are vs-experiment's ([`vs_experiment::stress`]).

use std::path::Path;

use anyhow::Result;
use vs_experiment::stress::{run_stress, StressOptions, StressReport};
use vs_protocol::Progress;

/// IBVS's default gain (the one `baselines classical` selected on validation).
pub const IBVS_GAIN: f64 = vs_experiment::stress::IBVS_GAIN;

/// Run the stress suite on `run_dir` with ground-truth IBVS at `gain` beside the run's
/// servos, keeping the cells of an existing stress.json flown on the same `n_test` and gain.
pub fn stress(
    run_dir: &Path,
    n_test: usize,
    only: Vec<String>,
    gain: f64,
    progress: Progress,
) -> Result<StressReport> {
    let opts = StressOptions {
        n_test,
        only,
        ibvs_gain: gain,
        progress,
    };
    run_stress(run_dir, &opts)
}
