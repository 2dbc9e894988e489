//! vs-dynamics: features pyramid, bilinear feature dynamics, Adam training and the servo
//! (SPEC sections 2-4). This is the crate an onboard controller embeds: it depends on no
//! simulator, renderer, Python or torch.
//!
//! Cargo features: `train` (default) adds training and data sets (modules `train`,
//! `dataset`, `checkpoint`, Glorot initialisation); `parallel` (default, implied by
//! `train`) runs the servo terms of large models and pixel feature batches on rayon's pool.
//! With `default-features = false` the crate is the lean servo build: servo, model and theta
//! loaders, features and [`ServoPolicy`], with no training, progress bars or thread pool.
//!
//! Index loops in the numeric kernels mirror the formulas (and the SIMD layout) on purpose.
#![allow(clippy::needless_range_loop)]

pub mod bilinear;
pub mod bundle;
pub mod cancel;
#[cfg(feature = "train")]
pub mod checkpoint;
#[cfg(feature = "train")]
pub mod dataset;
pub mod error;
pub mod extractor;
pub mod features;
mod io;
pub mod model;
pub mod policy;
#[cfg(feature = "train")]
pub mod quality;
pub mod servo;
pub mod spec;
#[cfg(test)]
mod testing;
#[cfg(feature = "train")]
pub mod train;

pub use bilinear::{BilinearDynamics, Jacobian, LevelModel, Parallelism, TermMaps, Variant};
pub use bundle::{BundleServo, BundledServo, ResolvedServo, ServoBundle, SERVO_BUNDLE};
#[cfg(feature = "train")]
pub use checkpoint::TrainCheckpoint;
#[cfg(feature = "train")]
pub use dataset::{DatasetFeatures, DynamicsDataset, FeatureData, FeatureDtype};
pub use error::{DynamicsError, Result};
pub use extractor::{FeatureExtractor, Frames, PixelFeatures};
pub use features::{
    block_means_u8, cl_index, pixel_features, FeatureMaps, FeaturePyramid, Standardizer,
};
pub use io::write_atomic;
pub use model::{ModelFile, ModelHeader};
pub use policy::ServoPolicy;
pub use servo::{
    BoxMode, ChannelTerms, Feedforward, NormalEquations, ServoError, Theta, ThetaError, Window,
    WindowWeights,
};
pub use spec::ServoSpec;
#[cfg(feature = "train")]
pub use train::{
    dataset_transitions, train, train_checkpointed, train_from_dataset,
    train_from_dataset_checkpointed, DatasetTransitions, TrainCheckpoints, TrainParams,
    TrainReport, Transition, TransitionSet,
};
