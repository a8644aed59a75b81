//! # anyd-pseudolabel
//!
//! The paper's semi-supervised step: models trained from different seeds label unlabelled,
//! city-tagged frames; the variance across them is each label's confidence; low-confidence labels
//! are filtered out and the kept ones join the training set.
//!
//! The modules follow the data's path:
//! [`runtime`] (find and load ONNX Runtime) → [`model`] / [`ensemble`] (metadata, checks, inference,
//! statistics).

pub mod ensemble;
pub mod model;
pub mod runtime;

pub use ensemble::{BranchStats, Ensemble, FrameInput, FrameStats, LoadOptions};
pub use model::{MemberInfo, ModelError, ModelSpec, Normalization};
