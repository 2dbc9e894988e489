//! `fqi stress RUN_DIR` (issue 36): the stress suite of vs-experiment
//! ([`vs_experiment::stress`]) with ground-truth-box IBVS beside the run's servos.
//!
//! The classical baselines are vs-baselines', and vs-experiment may not depend on
//! vs-baselines (tests/architecture.rs: the two sit side by side under the binaries), so
//! this crate, which sits on both, composes them: IBVS joins the suite as a
//! [`StressMethod`], run by vs-baselines' own [`ClassicalRunner`] (the project's one
//! episode loop).

use std::path::Path;

use anyhow::{anyhow, Result};
use vs_baselines::law::InteractionAt;
use vs_baselines::runner::ClassicalRunner;
use vs_baselines::sources::{Controller, Variant};
use vs_experiment::stress::{run_stress, Outcome, StressMethod, StressOptions, StressReport};
use vs_protocol::{Episode, Progress};
use vs_sim::task::{TaskParams, Termination};

/// IBVS on the corners of the ground-truth box, the gain `baselines classical` selected on
/// validation (docs/results.md: 1.30), interaction matrix at the mean of current and goal.
pub const IBVS_GAIN: f64 = 1.30;

/// Ground-truth-box IBVS as a stress method.
pub struct GroundTruthIbvs {
    pub controller: Controller,
    pub parallel: usize,
    pub progress: Progress,
    /// The runner of the last task flown (reused while the task stays the same).
    runner: Option<(TaskParams, ClassicalRunner)>,
}

impl GroundTruthIbvs {
    pub fn new(gain: f64, parallel: usize, progress: Progress) -> Self {
        Self {
            controller: Controller {
                variant: Variant::IbvsBbox,
                gain,
                interaction: InteractionAt::Mean,
            },
            parallel,
            progress,
            runner: None,
        }
    }
}

impl StressMethod for GroundTruthIbvs {
    fn name(&self) -> String {
        "ibvs-gt-box".into()
    }

    fn run(&mut self, task: &TaskParams, episodes: &[Episode]) -> Result<Vec<Outcome>> {
        if self.runner.as_ref().is_none_or(|(t, _)| t != task) {
            let mut r = ClassicalRunner::new(task.clone(), self.parallel)
                .map_err(|e| anyhow!("IBVS: {e}"))?;
            r.set_progress(self.progress);
            self.runner = Some((task.clone(), r));
        }
        let (_, runner) = self.runner.as_mut().expect("just set");
        let (_, rollouts, _) = runner
            .evaluate(&self.controller, episodes, "IBVS")
            .map_err(|e| anyhow!("IBVS: {e}"))?;
        Ok(rollouts
            .iter()
            .map(|r| Outcome {
                cost: r.total_cost,
                steps: r.steps,
                kept: r.termination == Some(Termination::Horizon),
            })
            .collect())
    }
}

/// Run the stress suite on `run_dir` with ground-truth IBVS at `gain` beside the run's servos.
pub fn stress(
    run_dir: &Path,
    n_test: usize,
    only: Vec<String>,
    gain: f64,
    progress: Progress,
) -> Result<StressReport> {
    let cfg = vs_experiment::config::RunConfig::from_file(&run_dir.join("config.toml"))?;
    let mut ibvs = GroundTruthIbvs::new(gain, cfg.parallel, progress);
    let opts = StressOptions {
        n_test,
        only,
        progress,
    };
    run_stress(run_dir, &opts, &mut [&mut ibvs])
}
