//! # anyd-pseudolabel
//!
//! The paper's semi-supervised step: models trained from different seeds label unlabelled,
//! city-tagged frames; the variance across them is each label's confidence; low-confidence labels
//! are filtered out and the kept ones join the training set.
//!
//! The modules follow the data's path:
//! [`runtime`] (find and load ONNX Runtime) → [`model`] / [`ensemble`] (metadata, checks, inference,
//! statistics) → [`frames`] (manifests, directory trees, videos → the work order, decoded tensors;
//! [`pixels`]: PIL-exact decoding and resizing) →
//! [`pipeline`] (chunked, resumable, sharded batch job) → [`filter`] → [`write`] (JSONL chunks,
//! journal, summary, histogram) → [`eval`] (ADE/FDE, risk–coverage); [`shard`] splits jobs and
//! [`pipeline::merge`] joins them.

pub mod ensemble;
pub mod eval;
pub mod filter;
pub mod frames;
pub mod interface;
pub mod model;
pub mod pipeline;
pub mod pixels;
pub mod runtime;
pub mod shard;
pub mod video;
pub mod write;

pub use ensemble::{
    BranchStats, Ensemble, EnsembleOptions, FrameInput, FrameStats, GraphOptimization,
};
pub use filter::{Calibration, Filter};
pub use model::{MemberInfo, ModelError, ModelSpec, Normalization};
pub use pipeline::{merge, run, PipelineError, Progress, RunConfig, RunReport, Summary};
pub use pixels::JpegDecoding;
