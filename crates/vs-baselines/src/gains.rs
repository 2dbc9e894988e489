//! Gain selection (paper appendix, IBVS and PBVS tables): every gain of a grid is rolled
//! out on the 10 validation trajectories, all in one parallel batch, and the gain with the
//! lowest mean validation cost is kept.

use serde::{Deserialize, Serialize};

use crate::law::InteractionAt;
use crate::runner::{BatchTiming, ClassicalRunner, Job};
use crate::sources::{Controller, Variant};
use crate::BaselineError;
use vs_protocol::{Episode, EvalStats, FromInput};

/// `lo, lo + step, ..., hi` (inclusive, up to rounding), each rounded to 1e-9 so that
/// 0.05:2.0:0.05 gives exactly 0.05, 0.1, ..., 2.0 (40 values).
pub fn gain_grid(lo: f64, hi: f64, step: f64) -> Result<Vec<f64>, BaselineError> {
    let bad = |value: String, reason| Err(BaselineError::invalid("gain grid", value, reason));
    if !(lo.is_finite() && hi.is_finite() && step.is_finite()) {
        return bad(
            format!("{lo}:{hi}:{step}"),
            "bounds and step must be finite",
        );
    }
    if lo < 0.0 || hi < lo || step <= 0.0 {
        return bad(
            format!("{lo}:{hi}:{step}"),
            "need 0 <= lo <= hi and step > 0",
        );
    }
    let n = ((hi - lo) / step + 1e-9).floor() as usize + 1;
    if n > 100_000 {
        return bad(format!("{lo}:{hi}:{step}"), "more than 100000 gains");
    }
    Ok((0..n)
        .map(|k| ((lo + k as f64 * step) * 1e9).round() / 1e9)
        .collect())
}

/// Parse `lo:hi:step` (a grid) or `g1,g2,...` (a list).
pub fn parse_gains(s: &str) -> Result<Vec<f64>, BaselineError> {
    let num = |t: &str| {
        t.trim().parse::<f64>().map_err(|e| {
            BaselineError::invalid(
                "gains",
                format!("{t:?} in {s:?} ({e})"),
                "expected a number (lo:hi:step or a comma-separated list)",
            )
        })
    };
    let parts: Vec<&str> = s.split(':').collect();
    let gains = match parts.as_slice() {
        [lo, hi, step] => gain_grid(num(lo)?, num(hi)?, num(step)?)?,
        [list] => list.split(',').map(num).collect::<Result<Vec<_>, _>>()?,
        _ => {
            return Err(BaselineError::invalid(
                "gains",
                s,
                "expected lo:hi:step or a comma-separated list",
            ))
        }
    };
    if gains.is_empty() {
        return Err(BaselineError::empty("gains"));
    }
    if let Some(g) = gains.iter().find(|g| !(g.is_finite() && **g >= 0.0)) {
        return Err(BaselineError::invalid(
            "gains",
            g,
            "every gain must be finite and >= 0",
        ));
    }
    Ok(gains)
}

/// The validation cost of one gain.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GainPoint {
    pub gain: f64,
    pub validation: EvalStats,
}

/// The outcome of a gain search: every gain's validation cost and the chosen one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GainSearch {
    pub points: Vec<GainPoint>,
    /// Index into `points` of the lowest mean validation cost (the smallest such gain on ties).
    pub best: usize,
}

impl GainSearch {
    /// The chosen gain.
    pub fn gain(&self) -> f64 {
        self.points[self.best].gain
    }

    /// Its validation statistics.
    pub fn validation(&self) -> &EvalStats {
        &self.points[self.best].validation
    }
}

/// Pick the gain with the lowest mean validation cost.
pub fn select_gain(gains: &[f64], stats: Vec<EvalStats>) -> Result<GainSearch, BaselineError> {
    if gains.is_empty() {
        return Err(BaselineError::empty("gain search: no gains"));
    }
    if stats.len() != gains.len() {
        return Err(BaselineError::shape(
            "gain search: validation results per gain",
            gains.len(),
            stats.len(),
        ));
    }
    let points: Vec<GainPoint> = gains
        .iter()
        .zip(stats)
        .map(|(&gain, validation)| GainPoint { gain, validation })
        .collect();
    let mut best = 0;
    for (i, p) in points.iter().enumerate() {
        if p.validation.mean < points[best].validation.mean {
            best = i;
        }
    }
    Ok(GainSearch { points, best })
}

/// The gain search's batch: every gain on every validation episode, gain-major (the
/// episodes of `gains[0]` first), as [`search_gains`] rolls it out and
/// [`select_gain_by_costs`] reads its costs.
pub fn gain_search_batch(gains: &[f64], episodes: &[Episode]) -> Vec<(f64, Episode)> {
    gains
        .iter()
        .flat_map(|&gain| episodes.iter().map(move |&episode| (gain, episode)))
        .collect()
}

/// [`select_gain`] on the costs of a [`gain_search_batch`] (one per (gain, episode),
/// gain-major): each gain's statistics over its episodes, then the argmin.
pub fn select_gain_by_costs(gains: &[f64], costs: &[f64]) -> Result<GainSearch, BaselineError> {
    if gains.is_empty() {
        return Err(BaselineError::empty("gain search: no gains"));
    }
    let per_gain = costs.len() / gains.len();
    if per_gain == 0 || costs.len() != per_gain * gains.len() {
        return Err(BaselineError::shape(
            "gain search: costs (the same number of episodes per gain)",
            gains.len() * per_gain.max(1),
            costs.len(),
        ));
    }
    let stats = costs
        .chunks(per_gain)
        .map(|c| EvalStats::from_costs(c.to_vec()))
        .collect::<Result<Vec<_>, _>>()?;
    select_gain(gains, stats)
}

/// Roll out `variant` with every gain on every episode (one batch), then [`select_gain`].
pub fn search_gains(
    runner: &mut ClassicalRunner,
    variant: Variant,
    interaction: InteractionAt,
    gains: &[f64],
    episodes: &[Episode],
) -> Result<(GainSearch, BatchTiming), BaselineError> {
    if episodes.is_empty() {
        return Err(BaselineError::empty("gain search: no validation episodes"));
    }
    let jobs: Vec<Job> = gain_search_batch(gains, episodes)
        .into_iter()
        .map(|(gain, episode)| Job {
            episode,
            controller: Controller {
                variant,
                gain,
                interaction,
            },
        })
        .collect();
    let (rollouts, timing) = runner.run(&jobs, "gain search")?;
    let costs: Vec<f64> = rollouts.iter().map(|r| r.total_cost).collect();
    Ok((select_gain_by_costs(gains, &costs)?, timing))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_grid_has_40_exact_gains() {
        let g = gain_grid(0.05, 2.0, 0.05).unwrap();
        assert_eq!(g.len(), 40);
        assert_eq!(g[0], 0.05);
        assert_eq!(g[1], 0.1);
        assert_eq!(g[19], 1.0);
        assert_eq!(g[39], 2.0);
        assert_eq!(parse_gains("0.05:2.0:0.05").unwrap(), g);
        assert_eq!(parse_gains("0.5, 1").unwrap(), vec![0.5, 1.0]);
        assert!(parse_gains("1:0:0.1").is_err());
        assert!(parse_gains("0:1:0").is_err());
        assert!(parse_gains("a,b").is_err());
        assert!(parse_gains("1:2").is_err());
        assert!(parse_gains("-1").is_err());
    }

    #[test]
    fn selection_is_the_argmin_of_the_mean_validation_cost() {
        let gains = [0.1, 0.2, 0.3, 0.4, 0.5];
        // Means 3, 1.5, 2, 1.5, 4: the minimum 1.5 is shared; the smaller gain wins.
        let costs = [
            vec![2.0, 4.0],
            vec![1.0, 2.0],
            vec![0.0, 4.0],
            vec![1.5, 1.5],
            vec![4.0, 4.0],
        ];
        let stats = costs
            .iter()
            .map(|c| EvalStats::from_costs(c.clone()).unwrap())
            .collect();
        let s = select_gain(&gains, stats).unwrap();
        assert_eq!(s.best, 1);
        assert_eq!(s.gain(), 0.2);
        assert_eq!(s.validation().mean, 1.5);
        // A strictly better later gain is found.
        let stats = [5.0, 4.0, 3.0, 0.5, 0.7]
            .iter()
            .map(|&m| EvalStats::from_costs(vec![m]).unwrap())
            .collect();
        assert_eq!(select_gain(&gains, stats).unwrap().gain(), 0.4);
        assert!(select_gain(&gains, vec![]).is_err());
        assert!(select_gain(&[], vec![]).is_err());
    }

    #[test]
    fn the_batch_is_gain_major_and_its_costs_select_as_the_stats_do() {
        let eps = vs_protocol::Seeds::validation();
        let batch = gain_search_batch(&[0.5, 1.0], &eps[..3]);
        let seen: Vec<(f64, u64)> = batch.iter().map(|(g, e)| (*g, e.seed)).collect();
        let s0 = eps[0].seed;
        assert_eq!(
            seen,
            [0.5, 0.5, 0.5, 1.0, 1.0, 1.0]
                .iter()
                .zip([s0, s0 + 1, s0 + 2, s0, s0 + 1, s0 + 2])
                .map(|(&g, s)| (g, s))
                .collect::<Vec<_>>()
        );
        let s = select_gain_by_costs(&[0.5, 1.0], &[3.0, 1.0, 2.0, 1.0, 1.0, 1.0]).unwrap();
        assert_eq!((s.best, s.gain()), (1, 1.0));
        assert_eq!(s.points[0].validation.costs, vec![3.0, 1.0, 2.0]);
        assert!(select_gain_by_costs(&[0.5, 1.0], &[1.0, 2.0, 3.0]).is_err());
        assert!(select_gain_by_costs(&[], &[1.0]).is_err());
        assert!(select_gain_by_costs(&[1.0], &[]).is_err());
    }
}
