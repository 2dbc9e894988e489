//! [`TrainParams`]: every knob of training, its defaults and its validation.

use crate::error::Result;

/// Every knob of training, with the paper's values as defaults (SPEC section 3).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrainParams {
    /// Adam iterations (10,000).
    pub iterations: usize,
    /// Transitions per mini-batch (32).
    pub batch_size: usize,
    /// Initial learning rate (1e-3).
    pub learning_rate: f64,
    /// Multiplicative learning-rate decay (0.9) ...
    pub lr_decay: f64,
    /// ... applied every this many iterations (1000): lr = lr0 * decay^floor(iter / every).
    pub lr_decay_every: usize,
    /// Adam beta1 (0.9).
    pub beta1: f64,
    /// Adam beta2 (0.999).
    pub beta2: f64,
    /// Adam epsilon (1e-8).
    pub epsilon: f64,
    /// L2 weight decay on W, not on biases (5e-4).
    pub weight_decay: f64,
    /// Seed of initialisation, batch sampling and the train/validation split.
    pub seed: u64,
    /// Fraction of trajectories held out for validation (0.1; the authors used a separate
    /// 10-trajectory set next to 100 training trajectories).
    pub val_fraction: f64,
    /// Pyramid levels (3: 32, 16, 8).
    pub levels: usize,
    /// Hide the progress bar (it is also hidden when stderr is not a terminal).
    pub quiet: bool,
}

impl Default for TrainParams {
    fn default() -> Self {
        Self {
            iterations: 10_000,
            batch_size: 32,
            learning_rate: 1e-3,
            lr_decay: 0.9,
            lr_decay_every: 1000,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            weight_decay: 5e-4,
            seed: 0,
            val_fraction: 0.1,
            levels: crate::features::DEFAULT_LEVELS,
            quiet: false,
        }
    }
}

impl TrainParams {
    /// The most Adam iterations.
    pub const MAX_ITERATIONS: usize = 100_000_000;
    /// The largest mini-batch.
    pub const MAX_BATCH_SIZE: usize = 1 << 16;
    /// The most pyramid levels of 32x32 maps (32, 16, 8, 4, 2, 1).
    pub const MAX_LEVELS: usize = 6;

    /// Reject values that would make training meaningless or non-finite: the first one out
    /// of its range is a [`DynamicsError::InvalidParam`](crate::DynamicsError::InvalidParam)
    /// naming the field and the range.
    pub fn check(&self) -> Result<()> {
        fn bad(name: &'static str, value: impl std::fmt::Display, valid: &str) -> Result<()> {
            Err(crate::error::DynamicsError::InvalidParam {
                name,
                value: value.to_string(),
                valid: valid.to_string(),
            })
        }
        let in_range = |name, v: usize, max: usize| {
            if (1..=max).contains(&v) {
                Ok(())
            } else {
                bad(name, v, &format!("1..={max}"))
            }
        };
        let positive = |name, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bad(name, v, "> 0 (finite)")
            }
        };
        let unit_open = |name, v: f64| {
            if (0.0..1.0).contains(&v) {
                Ok(())
            } else {
                bad(name, v, "[0, 1)")
            }
        };
        in_range("iterations", self.iterations, Self::MAX_ITERATIONS)?;
        in_range("batch_size", self.batch_size, Self::MAX_BATCH_SIZE)?;
        positive("learning_rate", self.learning_rate)?;
        positive("lr_decay", self.lr_decay)?;
        in_range("lr_decay_every", self.lr_decay_every, usize::MAX)?;
        unit_open("beta1", self.beta1)?;
        unit_open("beta2", self.beta2)?;
        positive("epsilon", self.epsilon)?;
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("weight_decay", self.weight_decay, ">= 0 (finite)");
        }
        unit_open("val_fraction", self.val_fraction)?;
        in_range("levels", self.levels, Self::MAX_LEVELS)?;
        Ok(())
    }

    /// Learning rate at (0-based) iteration `iter`.
    pub fn lr_at(&self, iter: usize) -> f64 {
        self.learning_rate * self.lr_decay.powi((iter / self.lr_decay_every) as i32)
    }
}
