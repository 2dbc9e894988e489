//! Shared by vs-cli's integration tests: the tiny pixel run config (a short horizon, a few
//! trajectories and iterations) that the reliability tests run and the config fuzzer edits.

/// A sparse config as people write one: every method on a task of 8 steps.
pub const TINY: &str = r#"
features = "pixels"
n_test = 2
parallel = 4
strips = 1
train_checkpoint_every = 50
methods = ["zero", "unweighted", "cem-unweighted", "fqi"]

[task]
horizon = 8

[data]
trajectories = 3
steps = 8
parallel = 4

[train]
iterations = 300

[fqi]
sampling_iters = 2
rollouts_per_iter = 2
fqi_iters = 2

[cem]
iterations = 3
rollouts_per_candidate = 1
"#;
