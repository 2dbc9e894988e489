//! Mean ± standard error of trajectory cost (SPEC 7): the statistic of every results table.

use serde::{Deserialize, Serialize};

use crate::{FromInput, ProtocolError};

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
    pub fn from_costs(costs: Vec<f64>) -> Result<Self, ProtocolError> {
        if costs.is_empty() {
            return Err(ProtocolError::empty("evaluation: no episodes"));
        }
        if let Some(index) = costs.iter().position(|c| !c.is_finite()) {
            return Err(ProtocolError::non_finite(
                "evaluation: trajectory costs",
                index,
                costs[index],
            ));
        }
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

    /// The three CSV fields `mean,stderr,n` of a results table (the columns `*_mean`,
    /// `*_se`, `*_n`).
    pub fn csv_fields(&self) -> String {
        format!("{},{},{}", self.mean, self.stderr, self.costs.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::InputError;

    #[test]
    fn stats_match_hand_computation() {
        let s = EvalStats::from_costs(vec![1.0, 2.0, 3.0, 6.0]).unwrap();
        assert!((s.mean - 3.0).abs() < 1e-12);
        // sample var = (4 + 1 + 0 + 9) / 3 = 14/3; stderr = sqrt(14/3 / 4)
        assert!((s.stderr - (14.0f64 / 12.0).sqrt()).abs() < 1e-12);
        assert_eq!(s.costs, vec![1.0, 2.0, 3.0, 6.0]);
        assert_eq!(
            EvalStats::from_costs(vec![1.0, 2.0]).unwrap().csv_fields(),
            "1.5,0.5,2"
        );
        assert_eq!(EvalStats::from_costs(vec![5.0]).unwrap().stderr, 0.0);
        assert!(matches!(
            EvalStats::from_costs(vec![]),
            Err(ProtocolError::Input(InputError::Empty(_)))
        ));
        assert!(matches!(
            EvalStats::from_costs(vec![1.0, f64::NAN]),
            Err(ProtocolError::Input(InputError::NonFinite { index: 1, .. }))
        ));
    }

    /// The sums run in episode order, as they always have: results tables stay bitwise.
    #[test]
    fn the_mean_is_the_plain_sum_in_order() {
        let costs = vec![0.1, 0.2, 0.3, 1e16, -1e16];
        let s = EvalStats::from_costs(costs.clone()).unwrap();
        let sum = (((0.1 + 0.2) + 0.3) + 1e16) + -1e16;
        assert_eq!(s.mean.to_bits(), (sum / 5.0f64).to_bits());
    }
}
