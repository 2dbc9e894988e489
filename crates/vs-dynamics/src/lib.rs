//! vs-dynamics: features pyramid, bilinear feature dynamics, Adam training and the servo
//! (SPEC sections 2-4). This is the crate an onboard controller embeds: it depends on no
//! simulator, renderer, Python or torch.

pub mod bilinear;
pub mod dataset;
pub mod error;
pub mod features;
mod io;
mod kernels;
pub mod model;
pub mod policy;
pub mod servo;
pub mod train;

pub use bilinear::{BilinearDynamics, Jacobian, LevelModel, Parallelism, Variant};
pub use error::{DynamicsError, Result};
pub use features::{cl_index, pixel_features, FeatureMaps, FeaturePyramid, Standardizer};
pub use servo::{BoxMode, ChannelTerms, NormalEquations, Theta, ThetaError};
pub use dataset::{DatasetFeatures, DynamicsDataset};
pub use train::{train, train_from_dataset, TrainParams, TrainReport, Transition, TransitionSet};
pub use model::{ModelFile, ModelHeader};
pub use policy::ServoPolicy;
