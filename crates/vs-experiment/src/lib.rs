//! vs-experiment: the machinery that turns the algorithms into experiments (SPEC section 7).
//!
//! It wires the simulator (vs-sim), the features (vs-features), the dynamics (vs-dynamics)
//! and the learning algorithms (vs-fqi) into the main job and its sweeps:
//!
//! * [`config`]: the run configuration and its defaults; [`validate`]: its ranges, checked
//!   before any work starts (errors name the key path).
//! * [`datagen`]: the dynamics data set (SPEC 1, paper appendix C) and its features;
//!   [`aggregate`]: a round of data aggregation (the servo's own trajectories join it).
//! * [`sim_source`]: the simulator adapter, a [`vs_fqi::rollout::RolloutSource`] that renders
//!   and steps real episodes.
//! * [`cache`]: the content-addressed, self-repairing artifact cache; [`artifacts`]: building
//!   a run's artifacts ahead of the runs that share them.
//! * [`pipeline`]: the stages of a run (data, features, training, each method, strips);
//!   [`resume`]: the run directory and its checkpoints; [`report`]: tables, learning
//!   curves and image strips; [`episode_bag`]: an episode as a ROS 2 bag (the strips',
//!   `sim episode --bag`'s).
//! * [`sweep`]: the one sweep engine (grid files, cells, reuse, merged tables and
//!   validation's picks), for `fqi sweep` and `python -m vservo.sweep`.

pub mod aggregate;
pub mod artifacts;
pub mod cache;
pub mod config;
pub mod datagen;
pub mod diagnose;
pub mod episode_bag;
pub mod imitate;
pub mod on_model;
pub mod pipeline;
pub mod report;
pub mod resume;
pub mod sim_source;
pub mod stress;
pub mod sweep;
pub mod validate;
