//! vs-fqi: fitted Q-iteration, CEM, baselines and the evaluation protocol (SPEC sections 5-7).
pub mod report;
