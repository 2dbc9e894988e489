//! The learners and the evaluation on a model the caller already holds, outside a run: no
//! data set, no run directory, no cache. What Python's `vservo.fqi`, `vservo.cem` and
//! `vservo.evaluate` run (vs-py only converts their arguments and results). Every call
//! builds the simulator adapter the same way ([`OnModel::source`]): the task, the tasks
//! stepped together, the servo's spec and the progress bars.

use anyhow::Result;
use vs_dynamics::extractor::FeatureExtractor;
use vs_dynamics::model::ModelFile;
use vs_dynamics::servo::Theta;
use vs_dynamics::ServoSpec;
use vs_fqi::cem::{Cem, CemParams, CemResult, CemSpace};
use vs_fqi::fqi::{Fqi, FqiParams, FqiResult};
use vs_fqi::rollout::{evaluate, PolicySpec};
use vs_protocol::{CarSet, Episode, EvalStats, Progress, Seeds};
use vs_sim::task::TaskParams;

use crate::sim_source::SimSource;
use crate::validate::ConfigError;

/// A model and how its servo flies: the task, the tasks stepped together, the servo's spec.
pub struct OnModel<'a> {
    pub model: &'a ModelFile,
    pub task: TaskParams,
    /// Tasks stepped and rendered together (None: the base config's).
    pub parallel: Option<usize>,
    pub servo: ServoSpec,
    pub progress: Progress,
}

fn bad(key: &str, value: impl std::fmt::Display, valid: impl Into<String>) -> anyhow::Error {
    ConfigError {
        key: key.into(),
        value: value.to_string(),
        valid: valid.into(),
    }
    .into()
}

impl OnModel<'_> {
    /// The simulator adapter every call flies on, with `extractor`'s features.
    fn source(&self, extractor: Box<dyn FeatureExtractor>) -> Result<SimSource> {
        let parallel = self
            .parallel
            .unwrap_or_else(|| crate::config::RunConfig::default().parallel);
        if parallel == 0 {
            return Err(bad("parallel", 0, ">= 1"));
        }
        self.servo
            .validate()
            .map_err(|e| bad("servo", self.servo, e.to_string()))?;
        let mut src = SimSource::new(self.task.clone(), parallel, self.model, extractor)?;
        src.set_progress(self.progress);
        src.set_servo(self.servo)?;
        Ok(src)
    }

    /// [`Self::source`] and the start both learners take, theta = 1.
    fn source_and_ones(&self, extractor: Box<dyn FeatureExtractor>) -> Result<(SimSource, Theta)> {
        let src = self.source(extractor)?;
        Ok((src, Theta::ones(self.model.dynamics.n_cl())))
    }

    /// FQI on the project's fixed seeds from theta = 1 (its `mode` is the servo's). A start
    /// the model alone cannot give (`init` scored on a data set, `fixed_support`) is an
    /// error saying to run the pipeline instead.
    pub fn fqi(
        &self,
        extractor: Box<dyn FeatureExtractor>,
        mut params: FqiParams,
    ) -> Result<FqiResult> {
        if params.start.init.needs_fit() {
            return Err(bad(
                "fqi.init",
                format!("{:?}", params.start.init),
                "Ones here: the start is scored on a data set's held-out trajectories, which a model alone does not carry (run it through run_pipeline, config {\"fqi\": {\"init\": ...}})",
            ));
        }
        if params.start.fixed_support {
            return Err(bad(
                "fqi.fixed_support",
                true,
                "false here: FQI starts from theta = 1 (every term); use run_pipeline with {\"fqi\": {\"init\": \"LowAction\", \"fixed_support\": true}}",
            ));
        }
        params.mode = self.servo.mode;
        let (mut src, theta0) = self.source_and_ones(extractor)?;
        Ok(Fqi::run_protocol(
            &mut src,
            &params,
            &theta0,
            self.progress,
        )?)
    }

    /// CEM on the project's fixed seeds in `space`, from theta = 1 (its `mode` the servo's).
    pub fn cem(
        &self,
        extractor: Box<dyn FeatureExtractor>,
        mut params: CemParams,
        space: CemSpace,
    ) -> Result<CemResult> {
        (params.mode, params.space) = (self.servo.mode, space);
        let (mut src, theta0) = self.source_and_ones(extractor)?;
        Ok(Cem::run_protocol(
            &mut src,
            &params,
            &theta0,
            self.progress,
        )?)
    }

    /// The action-weight search (issue 35) from theta = 1 (its `mode` the servo's).
    pub fn lambda_search(
        &self,
        extractor: Box<dyn FeatureExtractor>,
        mut params: vs_fqi::search::LambdaSearchParams,
    ) -> Result<vs_fqi::search::LambdaSearchResult> {
        params.mode = self.servo.mode;
        let (mut src, theta0) = self.source_and_ones(extractor)?;
        Ok(vs_fqi::search::lambda_search(
            &mut src,
            &params,
            &theta0,
            self.progress,
        )?)
    }

    /// `imitate` (issue 35): DAgger on the ground-truth teacher of `cfg`, from theta = 1
    /// (its `mode` the servo's), with the held-out residual.
    pub fn imitate(
        &self,
        extractor: Box<dyn FeatureExtractor>,
        cfg: crate::imitate::ImitateConfig,
    ) -> Result<crate::imitate::ImitationRecord> {
        let mut src = self.source(extractor)?;
        Ok(crate::imitate::imitate(
            &mut src,
            &cfg,
            self.servo.mode,
            self.progress,
        )?)
    }

    /// Mean ± standard error of the trajectory cost of the servo with `theta` (None: the
    /// zero action) on `episodes`.
    pub fn evaluate(
        &self,
        extractor: Box<dyn FeatureExtractor>,
        theta: Option<Theta>,
        episodes: &[Episode],
    ) -> Result<EvalStats> {
        if episodes.is_empty() {
            return Err(bad("episodes", 0, "at least one"));
        }
        let policy = match theta {
            Some(theta) => PolicySpec::Servo {
                theta,
                mode: self.servo.mode,
            },
            None => PolicySpec::Zero,
        };
        let mut src = self.source(extractor)?;
        Ok(evaluate(&mut src, &policy, episodes)?)
    }
}

/// CEM's search space by its name: `"unweighted"` (one shared w plus lambda) or `"full"`.
pub fn cem_space(name: &str) -> Result<CemSpace> {
    match name {
        "unweighted" => Ok(CemSpace::Unweighted),
        "full" => Ok(CemSpace::Full),
        _ => Err(bad(
            "space",
            format!("{name:?}"),
            "\"unweighted\" or \"full\"",
        )),
    }
}

/// The episodes an evaluation flies: `seeds` of `car_set` when given, else the first `n`
/// (None: all) of the protocol's fixed test episodes of `car_set`.
pub fn episodes(
    car_set: CarSet,
    n: Option<usize>,
    seeds: Option<Vec<u64>>,
) -> Result<Vec<Episode>> {
    match seeds {
        Some(s) => Ok(s.into_iter().map(|s| Episode::new(car_set, s)).collect()),
        None => {
            let n = n.unwrap_or(Seeds::N_TEST);
            if n == 0 || n > Seeds::N_TEST {
                return Err(bad(
                    "n",
                    n,
                    format!(
                        "1..={} (the fixed test episodes); pass seeds=[...] for others",
                        Seeds::N_TEST
                    ),
                ));
            }
            Ok(Seeds::test(car_set).into_iter().take(n).collect())
        }
    }
}
