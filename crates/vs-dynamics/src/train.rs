//! Training the bilinear dynamics with a hand-written Adam (SPEC section 3).
//!
//! Loss = sum over levels of 1/2 mean-over-batch |y'_l - yhat'_l|^2 + weight_decay / 2 |W|^2
//! (biases not decayed). Gradients are analytic: with r = yhat' - y' and the term maps
//! a_t = W_t * y + B_t, d loss / d a_t = r u_t / batch (u_0 = 1 for the drift), and the
//! convolution-shaped backward pass of [`crate::bilinear`] carries that to W and B.
//!
//! Channels and levels never interact, so every (channel, level) "unit" owns a disjoint slice
//! of the parameters and its own Adam state; each iteration runs the channels (each with its
//! levels' units) in parallel with rayon on the same mini-batch. For the locally connected
//! model the gradient and the Adam step are one fused pass over the parameters
//! ([`crate::bilinear::kernels::lc_train_batch_adam`]), bitwise the separate passes. Batches
//! are drawn (with replacement) from one seeded ChaCha8 stream, and per-unit losses are
//! summed in a fixed order, so a run is reproducible.
//!
//! The submodules, by concern: `params` ([`TrainParams`]), `frames` (the frame store,
//! transitions, split and the mini-batch gather), `unit` (the (channel, level) units and
//! the parameter layout), `grad` (loss and gradients), `adam` (the optimizer, fused and
//! separate), `run` (the training loop, checkpoints, [`TrainReport`]) and `from_dataset`
//! (data-set conversion). Everything public is re-exported here.

mod adam;
mod frames;
mod from_dataset;
mod grad;
mod params;
mod run;
#[cfg(test)]
mod tests;
mod unit;

pub use frames::{FrameStore, RawFrames, Split, Transition, TransitionSet};
pub use from_dataset::{
    dataset_transitions, train_from_dataset, train_from_dataset_checkpointed, DatasetTransitions,
};
pub use grad::{loss_and_gradient, mean_loss, Gradient};
pub use params::TrainParams;
pub use run::{train, train_checkpointed, SaveCheckpoint, TrainCheckpoints, TrainReport};
pub use unit::unit_params;
