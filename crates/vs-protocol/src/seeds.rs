//! The fixed, disjoint seed ranges of SPEC section 7, every one the project uses.
//!
//! An episode seed fixes the initial state and which car of the set is drawn (with
//! replacement), so the same seed means the same initial state for every method and for both
//! car sets; only the car set differs.
//!
//! | use | seeds | cars |
//! | --- | --- | --- |
//! | dynamics data set (`DataParams::seed`, default [`Seeds::DATA_BASE`]; `fqi --seed` moves it) | 0 .. trajectories + retries | train |
//! | validation (10; FQI's selection may use others, `FqiParams::validation_episodes`, `validation_offset`) | 1_000 .. 100_000 | train |
//! | FQI training rollouts, sampling iteration s | 100_000 + 1_000 s .. + n | train |
//! | CEM candidate rollouts, CEM iteration i | 200_000 + 1_000 i .. + n | train |
//! | test (100) | 1_000_000 .. 1_000_100 | train and novel |
//! | data aggregation (the servo's own dynamics data) | 2_000_000 .. + n (< 3_000_000) | train |
//! | TRPO's training episodes (python/vservo/baselines/trpo.py, an endless stream) | 3_000_000 .. | train |
//!
//! Exploration noise seeds are separate streams ([`Seeds::fqi_noise`], [`Seeds::cem_noise`],
//! [`Seeds::aggregate_noise`]).

use crate::episode::{CarSet, Episode};
use crate::{FromInput, ProtocolError};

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
    /// The default first seed of the dynamics data set (`DataParams::seed`).
    pub const DATA_BASE: u64 = 0;
    pub const VALIDATION_BASE: u64 = 1_000;
    pub const TRAIN_BASE: u64 = 100_000;
    pub const CEM_BASE: u64 = 200_000;
    pub const TEST_BASE: u64 = 1_000_000;
    pub const AGGREGATE_BASE: u64 = 2_000_000;
    /// The first seed of TRPO's endless stream of training episodes (train cars): above every
    /// other range, so TRPO never trains on a validation or test episode.
    pub const TRPO_BASE: u64 = 3_000_000;
    /// Aggregation episodes at most (below [`Self::TRPO_BASE`]).
    pub const MAX_AGGREGATE: usize = (Self::TRPO_BASE - Self::AGGREGATE_BASE) as usize;
    /// Room per iteration inside the training and CEM ranges.
    pub const PER_ITER: u64 = 1_000;
    /// FQI sampling iterations whose training seeds stay below the CEM range (100).
    pub const MAX_FQI_ITERS: usize =
        ((Self::CEM_BASE - Self::TRAIN_BASE) / Self::PER_ITER) as usize;
    /// CEM iterations whose seeds stay below the test range (800).
    pub const MAX_CEM_ITERS: usize = ((Self::TEST_BASE - Self::CEM_BASE) / Self::PER_ITER) as usize;

    fn range(base: u64, n: usize, car_set: CarSet) -> Vec<Episode> {
        (0..n as u64)
            .map(|i| Episode::new(car_set, base + i))
            .collect()
    }

    /// The 10 validation episodes (train cars, as in the paper).
    pub fn validation() -> Vec<Episode> {
        Self::range(Self::VALIDATION_BASE, Self::N_VALIDATION, CarSet::Train)
    }

    /// `n` validation episodes from the `offset`-th validation seed on (offset 0, n = 10:
    /// [`Seeds::validation`]); `offset + n` must be at most [`Self::MAX_VALIDATION`].
    pub fn validation_from(offset: usize, n: usize) -> Result<Vec<Episode>, ProtocolError> {
        if offset.saturating_add(n) > Self::MAX_VALIDATION {
            return Err(ProtocolError::invalid(
                "validation episodes",
                format!("{offset} + {n}"),
                "at most 99000 from the first, or their seeds would be the training episodes'",
            ));
        }
        Ok(Self::range(
            Self::VALIDATION_BASE + offset as u64,
            n,
            CarSet::Train,
        ))
    }

    /// `n` training episodes of FQI sampling iteration `iter`; `n` must be at most 1000.
    pub fn training(iter: usize, n: usize) -> Result<Vec<Episode>, ProtocolError> {
        Self::iteration(
            Self::TRAIN_BASE,
            Self::MAX_FQI_ITERS,
            iter,
            n,
            "FQI sampling iteration",
            "at most 99, or its seeds would be CEM's",
        )
    }

    /// Training episodes for sampling iterations first..first + n_iters, `n` each (first = 0:
    /// the paper's schedule; see `FqiParams::state_offset`).
    pub fn training_schedule(
        first: usize,
        n_iters: usize,
        n: usize,
    ) -> Result<Vec<Vec<Episode>>, ProtocolError> {
        (first..first + n_iters)
            .map(|s| Self::training(s, n))
            .collect()
    }

    /// `n` episodes that score CEM candidates in CEM iteration `iter` (the same for every
    /// candidate of that iteration).
    pub fn cem(iter: usize, n: usize) -> Result<Vec<Episode>, ProtocolError> {
        Self::iteration(
            Self::CEM_BASE,
            Self::MAX_CEM_ITERS,
            iter,
            n,
            "CEM iteration",
            "at most 799, or its seeds would be the test episodes'",
        )
    }

    /// CEM episodes for iterations 0..n_iters, `n` each.
    pub fn cem_schedule(n_iters: usize, n: usize) -> Result<Vec<Vec<Episode>>, ProtocolError> {
        (0..n_iters).map(|i| Self::cem(i, n)).collect()
    }

    /// The 100 test episodes on `car_set`: the seeds are the same for every set.
    pub fn test(car_set: CarSet) -> Vec<Episode> {
        Self::range(Self::TEST_BASE, Self::N_TEST, car_set)
    }

    /// The `n` episodes whose servo rollouts join the dynamics data in a round of data
    /// aggregation (train cars, like the data set); `n` must be at most [`Self::MAX_AGGREGATE`].
    pub fn aggregate(n: usize) -> Result<Vec<Episode>, ProtocolError> {
        if n > Self::MAX_AGGREGATE {
            return Err(ProtocolError::invalid(
                "aggregation episodes",
                n,
                "at most 1,000,000",
            ));
        }
        Ok(Self::range(Self::AGGREGATE_BASE, n, CarSet::Train))
    }

    /// Exploration-noise seed of FQI sampling iteration `iter`.
    pub const fn fqi_noise(iter: usize) -> u64 {
        0xF0_0000 + iter as u64
    }

    /// Exploration-noise seed of CEM iteration `iter`.
    pub const fn cem_noise(iter: usize) -> u64 {
        0xCE_0000 + iter as u64
    }

    /// The default exploration-noise seed of data aggregation's servo rollouts
    /// (`AggregateParams::noise_seed`).
    pub const fn aggregate_noise() -> u64 {
        0xA0_0000
    }

    /// `n` train-car episodes of iteration `iter` (of `max_iters`) of a range that gives each
    /// iteration [`Self::PER_ITER`] seeds from `base` on; an `iter` past the range is an
    /// [`crate::InputError::InvalidParam`] named `name`, with `reason`.
    fn iteration(
        base: u64,
        max_iters: usize,
        iter: usize,
        n: usize,
        name: &'static str,
        reason: &'static str,
    ) -> Result<Vec<Episode>, ProtocolError> {
        Self::check_per_iter(n)?;
        if iter >= max_iters {
            return Err(ProtocolError::invalid(name, iter, reason));
        }
        Ok(Self::range(
            base + Self::PER_ITER * iter as u64,
            n,
            CarSet::Train,
        ))
    }

    fn check_per_iter(n: usize) -> Result<(), ProtocolError> {
        if n as u64 > Self::PER_ITER {
            return Err(ProtocolError::invalid(
                "episodes per iteration",
                n,
                "at most 1000, or seed ranges would overlap",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn seed_ranges_are_disjoint_and_test_sets_share_seeds() {
        let mut all = HashSet::new();
        let mut push = |eps: Vec<Episode>| {
            for e in eps {
                assert!(all.insert(e.seed), "seed {} used twice", e.seed);
            }
        };
        // The default data set's 100 trajectories and a generous allowance of retries.
        push(Seeds::range(Seeds::DATA_BASE, 900, CarSet::Train));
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
        push(Seeds::test(CarSet::Train));
        push(Seeds::aggregate(Seeds::MAX_AGGREGATE).unwrap());
        assert!(Seeds::aggregate(Seeds::MAX_AGGREGATE + 1).is_err());
        // TRPO's stream begins where aggregation's room ends.
        push(Seeds::range(Seeds::TRPO_BASE, 10_000, CarSet::Train));
        assert!(Seeds::training(0, 1001).is_err());
        // One iteration further would reuse CEM's (resp. the test episodes') seeds.
        assert!(Seeds::training(Seeds::MAX_FQI_ITERS, 1).is_err());
        assert!(Seeds::cem(Seeds::MAX_CEM_ITERS, 1).is_err());
        assert!(Seeds::training_schedule(0, Seeds::MAX_FQI_ITERS + 1, 10).is_err());
        let a = Seeds::test(CarSet::Train);
        let b = Seeds::test(CarSet::Novel);
        assert_eq!(a.len(), 100);
        assert!(a
            .iter()
            .zip(&b)
            .all(|(x, y)| x.seed == y.seed && x.car_set != y.car_set));
        // Every range but the test set's is on train cars.
        assert!(Seeds::validation()
            .iter()
            .chain(&Seeds::training(3, 5).unwrap())
            .chain(&Seeds::cem(3, 5).unwrap())
            .chain(&Seeds::aggregate(5).unwrap())
            .all(|e| e.car_set == CarSet::Train));
    }

    /// The values the project has always used (a changed constant changes every result).
    #[test]
    fn the_seed_bases_are_the_projects() {
        assert_eq!(
            [
                Seeds::DATA_BASE,
                Seeds::VALIDATION_BASE,
                Seeds::TRAIN_BASE,
                Seeds::CEM_BASE,
                Seeds::TEST_BASE,
                Seeds::AGGREGATE_BASE,
                Seeds::TRPO_BASE,
                Seeds::PER_ITER,
            ],
            [0, 1_000, 100_000, 200_000, 1_000_000, 2_000_000, 3_000_000, 1_000]
        );
        assert_eq!((Seeds::N_VALIDATION, Seeds::N_TEST), (10, 100));
        assert_eq!((Seeds::MAX_FQI_ITERS, Seeds::MAX_CEM_ITERS), (100, 800));
        assert_eq!(
            (Seeds::MAX_VALIDATION, Seeds::MAX_AGGREGATE),
            (99_000, 1_000_000)
        );
        assert_eq!(
            [
                Seeds::fqi_noise(0),
                Seeds::fqi_noise(3),
                Seeds::cem_noise(2),
                Seeds::aggregate_noise()
            ],
            [0xF0_0000, 0xF0_0003, 0xCE_0002, 0xA0_0000]
        );
        assert_eq!(Seeds::training(2, 1).unwrap()[0].seed, 102_000);
        assert_eq!(Seeds::cem(3, 1).unwrap()[0].seed, 203_000);
    }
}
