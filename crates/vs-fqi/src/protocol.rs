//! The evaluation protocol of SPEC section 7: fixed, disjoint seed ranges and mean +- standard
//! error of trajectory cost.
//!
//! Seed ranges (an episode seed fixes the initial state and which car of the set is drawn,
//! with replacement, so the same seed means the same initial state for every method and for
//! both car sets; only the car-set tag differs):
//!
//! | use | seeds |
//! | --- | --- |
//! | validation (10; FQI's selection may use others, `FqiParams::validation_episodes`, `validation_offset`) | 1_000 .. 100_000 |
//! | FQI training rollouts, sampling iteration s | 100_000 + 1_000 s .. + n |
//! | CEM candidate rollouts, CEM iteration i | 200_000 + 1_000 i .. + n |
//! | test (100) | 1_000_000 .. 1_000_100 |
//! | data aggregation (the servo's own dynamics data) | 2_000_000 .. + n |
//!
//! Exploration noise seeds are separate streams ([`Seeds::fqi_noise`], [`Seeds::cem_noise`]).

use serde::{Deserialize, Serialize};

use crate::rollout::{Episode, PolicySpec, RolloutSource};
use crate::FqiError;

/// The car-set tag of the training cars.
pub const TRAIN_CARS: &str = "train";
/// The car-set tag of the novel (test-only) cars.
pub const NOVEL_CARS: &str = "novel";

/// The project's fixed seeds (see the module table).
#[derive(Clone, Copy, Debug, Default)]
pub struct Seeds;

impl Seeds {
    /// Validation episodes: 10, shared by every method.
    pub const N_VALIDATION: usize = 10;
    /// Validation episodes at most (their seeds stay below the training range).
    pub const MAX_VALIDATION: usize = (Self::TRAIN_BASE - Self::VALIDATION_BASE) as usize;
    /// Test episodes: 100, shared by every method and both car sets.
    pub const N_TEST: usize = 100;
    pub const VALIDATION_BASE: u64 = 1_000;
    pub const TRAIN_BASE: u64 = 100_000;
    pub const CEM_BASE: u64 = 200_000;
    pub const TEST_BASE: u64 = 1_000_000;
    pub const AGGREGATE_BASE: u64 = 2_000_000;
    /// Aggregation episodes at most (below 3_000_000).
    pub const MAX_AGGREGATE: usize = 1_000_000;
    /// Room per iteration inside the training and CEM ranges.
    pub const PER_ITER: u64 = 1_000;
    /// FQI sampling iterations whose training seeds stay below the CEM range (100).
    pub const MAX_FQI_ITERS: usize =
        ((Self::CEM_BASE - Self::TRAIN_BASE) / Self::PER_ITER) as usize;
    /// CEM iterations whose seeds stay below the test range (800).
    pub const MAX_CEM_ITERS: usize = ((Self::TEST_BASE - Self::CEM_BASE) / Self::PER_ITER) as usize;

    fn range(base: u64, n: usize, car_set: &str) -> Vec<Episode> {
        (0..n as u64)
            .map(|i| Episode::new(car_set, base + i))
            .collect()
    }

    /// The 10 validation episodes (train cars, as in the paper).
    pub fn validation() -> Vec<Episode> {
        Self::range(Self::VALIDATION_BASE, Self::N_VALIDATION, TRAIN_CARS)
    }

    /// `n` validation episodes from the `offset`-th validation seed on (offset 0, n = 10:
    /// [`Seeds::validation`]); `offset + n` must be at most [`Self::MAX_VALIDATION`].
    pub fn validation_from(offset: usize, n: usize) -> Result<Vec<Episode>, FqiError> {
        if offset.saturating_add(n) > Self::MAX_VALIDATION {
            return Err(FqiError::InvalidParam {
                name: "validation episodes",
                value: format!("{offset} + {n}"),
                reason:
                    "at most 99000 from the first, or their seeds would be the training episodes'",
            });
        }
        Ok(Self::range(
            Self::VALIDATION_BASE + offset as u64,
            n,
            TRAIN_CARS,
        ))
    }

    /// `n` training episodes of FQI sampling iteration `iter`; `n` must be at most 1000.
    pub fn training(iter: usize, n: usize) -> Result<Vec<Episode>, FqiError> {
        Self::check_per_iter(n)?;
        if iter >= Self::MAX_FQI_ITERS {
            return Err(FqiError::InvalidParam {
                name: "FQI sampling iteration",
                value: iter.to_string(),
                reason: "at most 99, or its seeds would be CEM's",
            });
        }
        Ok(Self::range(
            Self::TRAIN_BASE + Self::PER_ITER * iter as u64,
            n,
            TRAIN_CARS,
        ))
    }

    /// Training episodes for sampling iterations first..first + n_iters, `n` each (first = 0:
    /// the paper's schedule; see `FqiParams::state_offset`).
    pub fn training_schedule(
        first: usize,
        n_iters: usize,
        n: usize,
    ) -> Result<Vec<Vec<Episode>>, FqiError> {
        (first..first + n_iters)
            .map(|s| Self::training(s, n))
            .collect()
    }

    /// `n` episodes that score CEM candidates in CEM iteration `iter` (the same for every
    /// candidate of that iteration).
    pub fn cem(iter: usize, n: usize) -> Result<Vec<Episode>, FqiError> {
        Self::check_per_iter(n)?;
        if iter >= Self::MAX_CEM_ITERS {
            return Err(FqiError::InvalidParam {
                name: "CEM iteration",
                value: iter.to_string(),
                reason: "at most 799, or its seeds would be the test episodes'",
            });
        }
        Ok(Self::range(
            Self::CEM_BASE + Self::PER_ITER * iter as u64,
            n,
            TRAIN_CARS,
        ))
    }

    /// CEM episodes for iterations 0..n_iters, `n` each.
    pub fn cem_schedule(n_iters: usize, n: usize) -> Result<Vec<Vec<Episode>>, FqiError> {
        (0..n_iters).map(|i| Self::cem(i, n)).collect()
    }

    /// The 100 test episodes with car-set tag `car_set`: the seeds are the same for every set.
    pub fn test(car_set: &str) -> Vec<Episode> {
        Self::range(Self::TEST_BASE, Self::N_TEST, car_set)
    }

    /// The `n` episodes whose servo rollouts join the dynamics data in a round of data
    /// aggregation (train cars, like the data set); `n` must be at most [`Self::MAX_AGGREGATE`].
    pub fn aggregate(n: usize) -> Result<Vec<Episode>, FqiError> {
        if n > Self::MAX_AGGREGATE {
            return Err(FqiError::InvalidParam {
                name: "aggregation episodes",
                value: n.to_string(),
                reason: "at most 1,000,000",
            });
        }
        Ok(Self::range(Self::AGGREGATE_BASE, n, TRAIN_CARS))
    }

    /// Exploration-noise seed of FQI sampling iteration `iter`.
    pub fn fqi_noise(iter: usize) -> u64 {
        0xF0_0000 + iter as u64
    }

    /// Exploration-noise seed of CEM iteration `iter`.
    pub fn cem_noise(iter: usize) -> u64 {
        0xCE_0000 + iter as u64
    }

    fn check_per_iter(n: usize) -> Result<(), FqiError> {
        if n as u64 > Self::PER_ITER {
            return Err(FqiError::InvalidParam {
                name: "episodes per iteration",
                value: n.to_string(),
                reason: "at most 1000, or seed ranges would overlap",
            });
        }
        Ok(())
    }
}

/// Mean +- standard error of trajectory cost over a set of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalStats {
    /// Mean total cost.
    pub mean: f64,
    /// Standard error of the mean: sample std (n - 1) / sqrt(n); 0 for a single episode.
    pub stderr: f64,
    /// Total cost of each episode, in episode order.
    pub costs: Vec<f64>,
}

impl EvalStats {
    /// Statistics of a list of trajectory costs; errors on an empty list or a non-finite cost.
    pub fn from_costs(costs: Vec<f64>) -> Result<Self, FqiError> {
        if costs.is_empty() {
            return Err(FqiError::Empty("evaluation: no episodes"));
        }
        crate::check_finite("evaluation: trajectory costs", &costs)?;
        let n = costs.len() as f64;
        let mean = costs.iter().sum::<f64>() / n;
        let stderr = if costs.len() > 1 {
            let var = costs.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / (n - 1.0);
            (var / n).sqrt()
        } else {
            0.0
        };
        Ok(Self {
            mean,
            stderr,
            costs,
        })
    }
}

/// Run `policy` without exploration noise from each episode and summarize the trajectory costs.
pub fn evaluate(
    source: &mut dyn RolloutSource,
    policy: &PolicySpec,
    episodes: &[Episode],
) -> Result<EvalStats, FqiError> {
    if episodes.is_empty() {
        return Err(FqiError::Empty("evaluation: no episodes"));
    }
    let rollouts = source.rollouts(policy, 0.0, 0, episodes, false)?;
    if rollouts.len() != episodes.len() {
        return Err(FqiError::Shape {
            what: "evaluation: rollouts returned by the source",
            expected: episodes.len(),
            found: rollouts.len(),
        });
    }
    EvalStats::from_costs(rollouts.iter().map(|r| r.total_cost).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::{SyntheticParams, SyntheticSource};
    use std::collections::HashSet;
    use vs_dynamics::servo::{BoxMode, Theta};

    #[test]
    fn seed_ranges_are_disjoint_and_test_sets_share_seeds() {
        let mut all = HashSet::new();
        let mut push = |eps: Vec<Episode>| {
            for e in eps {
                assert!(all.insert(e.seed), "seed {} used twice", e.seed);
            }
        };
        // FQI's longest validation set starts with the shared 10 and stops below training.
        assert_eq!(
            Seeds::validation_from(0, Seeds::N_VALIDATION).unwrap(),
            Seeds::validation()
        );
        push(Seeds::validation_from(0, Seeds::MAX_VALIDATION).unwrap());
        assert!(Seeds::validation_from(0, Seeds::MAX_VALIDATION + 1).is_err());
        assert!(Seeds::validation_from(Seeds::MAX_VALIDATION, 1).is_err());
        assert_eq!(
            Seeds::validation_from(10, 10).unwrap()[0].seed,
            Seeds::VALIDATION_BASE + 10
        );
        // Every iteration the schedules allow, at the largest size they allow.
        for s in 0..Seeds::MAX_FQI_ITERS {
            push(Seeds::training(s, 1000).unwrap());
        }
        for i in 0..Seeds::MAX_CEM_ITERS {
            push(Seeds::cem(i, 1000).unwrap());
        }
        push(Seeds::test(TRAIN_CARS));
        push(Seeds::aggregate(Seeds::MAX_AGGREGATE).unwrap());
        assert!(Seeds::aggregate(Seeds::MAX_AGGREGATE + 1).is_err());
        assert!(Seeds::training(0, 1001).is_err());
        // One iteration further would reuse CEM's (resp. the test episodes') seeds.
        assert!(Seeds::training(Seeds::MAX_FQI_ITERS, 1).is_err());
        assert!(Seeds::cem(Seeds::MAX_CEM_ITERS, 1).is_err());
        assert!(Seeds::training_schedule(0, Seeds::MAX_FQI_ITERS + 1, 10).is_err());
        let a = Seeds::test(TRAIN_CARS);
        let b = Seeds::test(NOVEL_CARS);
        assert_eq!(a.len(), 100);
        assert!(a
            .iter()
            .zip(&b)
            .all(|(x, y)| x.seed == y.seed && x.car_set != y.car_set));
    }

    #[test]
    fn stats_match_hand_computation() {
        let s = EvalStats::from_costs(vec![1.0, 2.0, 3.0, 6.0]).unwrap();
        assert!((s.mean - 3.0).abs() < 1e-12);
        // sample var = (4 + 1 + 0 + 9) / 3 = 14/3; stderr = sqrt(14/3 / 4)
        assert!((s.stderr - (14.0f64 / 12.0).sqrt()).abs() < 1e-12);
        assert_eq!(EvalStats::from_costs(vec![5.0]).unwrap().stderr, 0.0);
        assert!(EvalStats::from_costs(vec![]).is_err());
        assert!(EvalStats::from_costs(vec![1.0, f64::NAN]).is_err());
    }

    #[test]
    fn evaluation_is_deterministic_and_uses_the_same_initial_states_for_every_method() {
        let mut src = SyntheticSource::new(SyntheticParams::default()).unwrap();
        let n_cl = src.n_cl();
        let eps = Seeds::validation();
        let ones = PolicySpec::Servo {
            theta: Theta::ones(n_cl),
            mode: BoxMode::Clip,
        };
        let mut w = vec![0.0; n_cl];
        w[0] = 1.0;
        let target_only = PolicySpec::Servo {
            theta: Theta {
                w,
                lambda: [0.1; 4],
            },
            mode: BoxMode::Clip,
        };
        let a = evaluate(&mut src, &ones, &eps).unwrap();
        let b = evaluate(&mut src, &ones, &eps).unwrap();
        assert_eq!(a, b);
        let c = evaluate(&mut src, &target_only, &eps).unwrap();
        assert_ne!(a.costs, c.costs);
        // Same initial states: the first transition of the zero-error reset state has the same
        // next-state terms whichever policy acts, when the first action is the same (u = 0 for
        // any servo at zero error), so the recorded s_1 must coincide across methods.
        let ra = src.rollouts(&ones, 0.0, 0, &eps, true).unwrap();
        let rc = src.rollouts(&target_only, 0.0, 0, &eps, true).unwrap();
        let rz = src.rollouts(&PolicySpec::Zero, 0.0, 0, &eps, true).unwrap();
        for ((x, y), z) in ra.iter().zip(&rc).zip(&rz) {
            assert_eq!(x.transitions[0].next, y.transitions[0].next);
            assert_eq!(x.transitions[0].next, z.transitions[0].next);
        }
        // different seeds give different initial conditions (drift directions)
        assert_ne!(ra[0].transitions[0].next, ra[1].transitions[0].next);
        // novel cars: same seeds, same dynamics (target error identical under u = 0), but a
        // different appearance of the target channels
        let novel: Vec<Episode> = eps
            .iter()
            .map(|e| Episode::new(NOVEL_CARS, e.seed))
            .collect();
        let zt = src
            .rollouts(&PolicySpec::Zero, 0.0, 0, &eps, false)
            .unwrap();
        let zn = src
            .rollouts(&PolicySpec::Zero, 0.0, 0, &novel, false)
            .unwrap();
        assert_eq!(zt, zn);
        assert!(evaluate(&mut src, &ones, &[]).is_err());
    }
}
