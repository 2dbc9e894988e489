//! Classical visual servoing baselines (SPEC section 6; the paper's appendix tables for
//! IBVS and PBVS): image-based servoing on points and position-based servoing on the car
//! pose, restricted to the quad's 4 DOF, with ground-truth point and pose sources, gain
//! selection and the results table.
//!
//! * [`law`]: the control laws as pure math (no simulator). [`law::ibvs_action`] is the
//!   entry point for point sources built elsewhere (OpenCV trackers and keypoints through
//!   the Python bindings).
//! * [`sources`]: ground-truth sources from the simulator (visible box corners, the next
//!   frame's box, the car pose now and next) and the [`sources::Controller`] that couples a
//!   source with its law.
//! * [`runner`]: parallel rollouts in the simulator with batched rendering.
//! * [`gains`]: the gain grid and the selection on the validation trajectories.
//! * [`experiment`]: the whole experiment and its markdown table.
//!
//! The episodes, seeds and statistics they are judged by are the evaluation protocol's
//! (vs-protocol), the same as the learned servo's; this crate knows no learning algorithm.

pub mod experiment;
pub mod gains;
pub mod law;
pub mod runner;
pub mod sources;

pub use experiment::{
    classical_markdown, finished_classical, merge_classical, merged_csv, merged_markdown,
    run_classical, ClassicalConfig, ClassicalResults, MergedRow,
};
pub use gains::{
    gain_grid, gain_search_batch, parse_gains, search_gains, select_gain, select_gain_by_costs,
    GainSearch,
};
pub use law::{
    ibvs_action, interaction_matrix, pbvs_action, pbvs_error, step_jacobian, IbvsLaw,
    InteractionAt, LawOutput, PbvsLaw, PoseRotation, QuadKinematics,
};
pub use runner::{sim_cars, ClassicalRollout, ClassicalRunner, Job};
pub use sources::{Controller, EpisodeGoal, Variant};

use vs_protocol::{InputError, ProtocolError};

/// Everything that can go wrong in the classical baselines; each variant says where and why.
#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    /// Bad input: a parameter out of its range (a gain, the grid, the kinematics), two pieces
    /// of data that must agree in size and do not (points and depths), an empty collection, a
    /// NaN or infinity in input data.
    #[error(transparent)]
    Input(#[from] InputError),
    /// The simulator failed (renderer, task, episode loop).
    #[error("simulator failed: {0}")]
    Simulator(String),
    /// The work was cancelled through `vs_dynamics::cancel` (e.g. Ctrl-C from Python).
    #[error("cancelled")]
    Cancelled,
    /// The evaluation protocol refused a request; its message as is.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
}
