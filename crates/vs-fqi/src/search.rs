//! The servo's action weights lambda, learned by a coordinate search in log space with a fixed
//! trajectory budget (issue 35).
//!
//! ```text
//! lambda = theta0's; score it (the median, or mean, cost of the servo flown noise-free on E
//!     validation episodes)
//! repeat while a candidate fits in the budget and the last sweep moved lambda:
//!     for j in 0..4:
//!         multiply lambda_j by factor while that lowers the score;
//!         if the first step did not, divide it by factor while that lowers the score
//! return lambda with theta0's feature weights
//! ```
//!
//! Every candidate is flown on the same episodes, and every trajectory flown is counted: the
//! result is a servo learned from at most `budget` trajectories (the ones that selected it
//! included). The feature weights w stay theta0's. On the main job's servo the drifts that
//! carry its mean cost fly along the camera's optical axis (forward and down, closing on the
//! car until it leaves the image); heavier weights on the sideways, vertical and yaw rates
//! stop most of them (docs/results.md).

use serde::{Deserialize, Serialize};
use vs_dynamics::servo::{BoxMode, Theta, ACTION_DIM};
use vs_protocol::{EvalStats, FromInput, Progress, Seeds};

use crate::rollout::{evaluate, PolicySpec, RolloutSource};
use crate::FqiError;

/// What a candidate is scored by on the search's episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", try_from = "String")]
pub enum SearchScore {
    /// The mean trajectory cost.
    Mean,
    /// The median trajectory cost (of an even number: the mean of the middle two): one
    /// episode that loses the car does not decide the search.
    #[default]
    Median,
}

impl TryFrom<String> for SearchScore {
    type Error = String;

    fn try_from(s: String) -> Result<Self, String> {
        match s.as_str() {
            "median" => Ok(SearchScore::Median),
            "mean" => Ok(SearchScore::Mean),
            _ => Err(format!("score must be \"median\" or \"mean\", not {s:?}")),
        }
    }
}

impl SearchScore {
    /// The score of `costs` (not empty).
    pub fn of(self, costs: &[f64]) -> f64 {
        match self {
            SearchScore::Mean => costs.iter().sum::<f64>() / costs.len() as f64,
            SearchScore::Median => {
                let mut c = costs.to_vec();
                c.sort_by(f64::total_cmp);
                let m = c.len() / 2;
                if c.len() % 2 == 1 {
                    c[m]
                } else {
                    0.5 * (c[m - 1] + c[m])
                }
            }
        }
    }
}

/// The search's settings (`[lambda_search]` in a run config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LambdaSearchParams {
    /// Validation episodes every candidate is flown on (the first of the protocol's, seeds
    /// 1,000..).
    pub episodes: usize,
    /// The most trajectories the search flies, the start's included.
    pub budget: usize,
    /// The step: each move multiplies or divides one lambda_j by it (> 1).
    pub factor: f64,
    /// What a candidate is scored by: `"median"` (the default) or `"mean"` cost.
    pub score: SearchScore,
    /// The box mode of the servo searched: a run takes it from its servo spec.
    #[serde(skip)]
    pub mode: BoxMode,
}

impl Default for LambdaSearchParams {
    fn default() -> Self {
        Self {
            episodes: 8,
            budget: 100,
            factor: 10.0,
            score: SearchScore::Median,
            mode: BoxMode::Clip,
        }
    }
}

impl LambdaSearchParams {
    /// The largest budget (trajectories).
    pub const MAX_BUDGET: usize = 100_000;
    /// The largest step factor.
    pub const MAX_FACTOR: f64 = 1e3;

    pub fn validate(&self) -> Result<(), FqiError> {
        if self.episodes == 0 || self.episodes > Seeds::MAX_VALIDATION {
            return Err(FqiError::invalid(
                "episodes",
                self.episodes,
                "must lie in 1..=99000 (validation episodes per candidate)",
            ));
        }
        if self.budget < self.episodes || self.budget > Self::MAX_BUDGET {
            return Err(FqiError::invalid(
                "budget",
                self.budget,
                "must lie in episodes..=100000 (trajectories, the start's included)",
            ));
        }
        if !(self.factor > 1.0 && self.factor <= Self::MAX_FACTOR) {
            return Err(FqiError::invalid(
                "factor",
                self.factor,
                "must lie in (1, 1000] (each move multiplies or divides one lambda_j by it)",
            ));
        }
        Ok(())
    }
}

/// One candidate the search flew.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SearchStep {
    pub lambda: [f64; ACTION_DIM],
    /// Its cost on the search episodes.
    pub validation: EvalStats,
    /// Its score there (`LambdaSearchParams::score` of the costs).
    pub score: f64,
    /// Trajectories flown so far, this candidate's included.
    pub trajectories: usize,
    /// Whether it became the search's lambda.
    pub accepted: bool,
}

/// What the search produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LambdaSearchResult {
    /// theta0's feature weights with the learned lambda.
    pub best_theta: Theta,
    /// Its score on the search episodes.
    pub best_score: f64,
    /// Every candidate in the order flown; the first is the start.
    pub steps: Vec<SearchStep>,
    /// Every trajectory flown (at most the budget).
    pub trajectories: usize,
}

/// Learn lambda from `theta0` on `source` (module docs).
pub fn lambda_search(
    source: &mut dyn RolloutSource,
    params: &LambdaSearchParams,
    theta0: &Theta,
    progress: Progress,
) -> Result<LambdaSearchResult, FqiError> {
    params.validate()?;
    theta0.validate(source.n_cl())?;
    let episodes = Seeds::validation_from(0, params.episodes)?;
    let n = episodes.len();
    let max_steps = params.budget / n;
    let bar = progress.bar(max_steps as u64, "lambda search: candidates");
    let mut steps: Vec<SearchStep> = Vec::new();
    let mut fly = |lambda: [f64; ACTION_DIM], steps: &mut Vec<SearchStep>| {
        let theta = Theta {
            w: theta0.w.clone(),
            lambda,
        };
        theta.validate(theta0.w.len())?;
        let policy = PolicySpec::Servo {
            theta,
            mode: params.mode,
        };
        let v = evaluate(source, &policy, &episodes)?;
        bar.inc(1);
        let score = params.score.of(&v.costs);
        steps.push(SearchStep {
            lambda,
            validation: v,
            score,
            trajectories: (steps.len() + 1) * n,
            accepted: false,
        });
        Ok::<f64, FqiError>(score)
    };
    let mut lambda = theta0.lambda;
    let mut best = fly(lambda, &mut steps)?;
    steps[0].accepted = true;
    let mut moved_in_sweep = true;
    while moved_in_sweep && steps.len() < max_steps {
        moved_in_sweep = false;
        for j in 0..ACTION_DIM {
            for f in [params.factor, 1.0 / params.factor] {
                let mut moved = false;
                while steps.len() < max_steps {
                    let mut cand = lambda;
                    cand[j] *= f;
                    // A lambda_j of 0 stays 0: a move would fly the same servo again.
                    if cand[j] == lambda[j] || !cand[j].is_finite() {
                        break;
                    }
                    let cost = fly(cand, &mut steps)?;
                    if cost >= best {
                        break;
                    }
                    if let Some(last) = steps.last_mut() {
                        last.accepted = true;
                    }
                    (lambda, best, moved, moved_in_sweep) = (cand, cost, true, true);
                }
                if moved {
                    break;
                }
            }
        }
    }
    bar.finish_and_clear();
    Ok(LambdaSearchResult {
        best_theta: Theta {
            w: theta0.w.clone(),
            lambda,
        },
        best_score: best,
        trajectories: steps.len() * n,
        steps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::{Rollout, RolloutRequest};

    /// Cost |log10 lambda - log10 target|^2 per episode (w ignored): a known optimum.
    struct LogBowl {
        target: [f64; ACTION_DIM],
        flown: usize,
    }

    impl RolloutSource for LogBowl {
        fn n_cl(&self) -> usize {
            3
        }
        fn run_rollouts(&mut self, req: RolloutRequest<'_>) -> Result<Vec<Rollout>, FqiError> {
            let PolicySpec::Servo { theta, .. } = req.policy else {
                return Err(FqiError::Source("servo policies only".into()));
            };
            let c: f64 = (0..ACTION_DIM)
                .map(|j| (theta.lambda[j].log10() - self.target[j].log10()).powi(2))
                .sum();
            self.flown += req.episodes.len();
            Ok(req
                .episodes
                .iter()
                .map(|_| Rollout {
                    costs: vec![c],
                    total_cost: c,
                    transitions: Vec::new(),
                })
                .collect())
        }
    }

    #[test]
    fn the_search_finds_a_known_lambda_and_counts_every_trajectory() {
        let mut src = LogBowl {
            target: [1.0, 100.0, 1000.0, 0.01],
            flown: 0,
        };
        let p = LambdaSearchParams {
            episodes: 4,
            budget: 400,
            ..LambdaSearchParams::default()
        };
        let r = lambda_search(&mut src, &p, &Theta::ones(3), Progress::Hidden).unwrap();
        for (got, want) in r.best_theta.lambda.iter().zip([1.0, 100.0, 1000.0, 0.01]) {
            assert!((got / want - 1.0).abs() < 1e-9, "{:?}", r.best_theta.lambda);
        }
        assert_eq!(r.best_theta.w, vec![1.0; 3]);
        assert!(r.best_score < 1e-12);
        assert_eq!(r.trajectories, src.flown);
        assert_eq!(r.trajectories, r.steps.len() * 4);
        assert!(r.trajectories <= p.budget);
        assert!(r.steps[0].accepted && r.steps[0].lambda == [1.0; 4]);
        let accepted: Vec<_> = r.steps.iter().filter(|s| s.accepted).collect();
        // 0 moves for lambda_0, 2 up for lambda_1, 3 up for lambda_2, 2 down for lambda_3.
        assert_eq!(accepted.len(), 1 + 2 + 3 + 2);
    }

    #[test]
    fn the_budget_stops_the_search() {
        let mut src = LogBowl {
            target: [1e3, 1e3, 1e3, 1e3],
            flown: 0,
        };
        let p = LambdaSearchParams {
            episodes: 8,
            budget: 100,
            ..LambdaSearchParams::default()
        };
        let r = lambda_search(&mut src, &p, &Theta::ones(3), Progress::Hidden).unwrap();
        assert_eq!(r.trajectories, 96);
        assert_eq!(src.flown, 96);
        assert_eq!(r.steps.len(), 12);
        // It climbs lambda_0 then lambda_1 (3 moves and one refusal each), then lambda_2 with
        // the 3 candidates left.
        assert_eq!(r.best_theta.lambda, [1e3, 1e3, 1e3, 1.0]);
    }

    #[test]
    fn the_median_score_ignores_one_lost_episode() {
        assert_eq!(SearchScore::Median.of(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(SearchScore::Median.of(&[4.0, 1.0, 2.0, 100.0]), 3.0);
        assert_eq!(SearchScore::Mean.of(&[4.0, 1.0, 2.0, 101.0]), 27.0);
        let p: LambdaSearchParams = serde_json::from_str(r#"{"score": "mean"}"#).unwrap();
        assert_eq!(p.score, SearchScore::Mean);
        assert_eq!(LambdaSearchParams::default().score, SearchScore::Median);
        let e = serde_json::from_str::<LambdaSearchParams>(r#"{"scor": "mean"}"#).unwrap_err();
        assert!(e.to_string().contains("scor"), "{e}");
        let e = serde_json::from_str::<LambdaSearchParams>(r#"{"score": "best"}"#).unwrap_err();
        assert!(e.to_string().contains("score must be"), "{e}");
        let back: LambdaSearchParams =
            serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
    }

    #[test]
    fn bad_settings_and_thetas_are_errors_naming_them() {
        let mut src = LogBowl {
            target: [1.0; 4],
            flown: 0,
        };
        let bad = [
            (
                LambdaSearchParams {
                    episodes: 0,
                    ..Default::default()
                },
                "episodes",
            ),
            (
                LambdaSearchParams {
                    budget: 7,
                    ..Default::default()
                },
                "budget",
            ),
            (
                LambdaSearchParams {
                    factor: 1.0,
                    ..Default::default()
                },
                "factor",
            ),
            (
                LambdaSearchParams {
                    factor: f64::NAN,
                    ..Default::default()
                },
                "factor",
            ),
        ];
        for (p, name) in bad {
            let e = lambda_search(&mut src, &p, &Theta::ones(3), Progress::Hidden).unwrap_err();
            assert!(e.to_string().contains(name), "{e}");
        }
        let e = lambda_search(
            &mut src,
            &LambdaSearchParams::default(),
            &Theta::ones(4),
            Progress::Hidden,
        )
        .unwrap_err();
        assert!(matches!(e, FqiError::Theta(_)), "{e}");
        assert_eq!(src.flown, 0);
    }
}
