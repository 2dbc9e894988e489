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

pub mod experiment;
pub mod gains;
pub mod law;
pub mod runner;
pub mod sources;

pub use experiment::{classical_markdown, run_classical, ClassicalConfig, ClassicalResults};
pub use gains::{gain_grid, parse_gains, search_gains, select_gain, GainSearch};
pub use law::{
    ibvs_action, interaction_matrix, pbvs_action, pbvs_error, step_jacobian, IbvsLaw,
    InteractionAt, LawOutput, PbvsLaw, PoseRotation, QuadKinematics,
};
pub use runner::{ClassicalRollout, ClassicalRunner, Job};
pub use sources::{Controller, EpisodeGoal, Variant};
