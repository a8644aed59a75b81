//! # anyd-pseudolabel
//!
//! The paper's semi-supervised step: models trained from different seeds label unlabelled,
//! city-tagged frames; the variance across them is each label's confidence; low-confidence labels
//! are filtered out and the kept ones join the training set.
//!
//! The modules follow the data's path. They are private: what they export is re-exported here,
//! so every item has the one path `anyd_pseudolabel::Item`.
//!
//! 1. **Models**: `runtime` finds and loads ONNX Runtime ([`init_runtime`]); `convention` is the
//!    command branches and waypoints of anyd's models ([`COMMANDS`], [`WAYPOINTS`]); `model` reads
//!    and checks one model's metadata and signature ([`ModelSpec`]); `interface` maps
//!    models of another convention onto anyd's ([`Interface`]); `ensemble` loads the members,
//!    checks them against each other, runs them and computes the statistics ([`Ensemble`],
//!    [`EnsembleOptions`], [`member_statistics`]).
//! 2. **Frames**: `frames` turns manifests and directory trees into the work order ([`Source`],
//!    [`work_order`]); `pixels` decodes and resizes pictures exactly as the training code's PIL
//!    and makes the model input ([`decode`], [`resize_bilinear`], [`model_input`]; a video frame's
//!    YUV planes: [`Yuv420`]); `video` streams the sampled frames of videos ([`VideoStreams`]).
//! 3. **The job**: `job` is the chunked, resumable, sharded batch job ([`run`], [`RunConfig`]);
//!    `shard` splits a job ([`Shard`]) and [`merge`] joins its shards.
//! 4. **Outputs**: `filter` decides which labels are kept ([`Filter`], [`Calibration`]); `schema`
//!    holds the records of every file a run writes ([`LabelRecord`], [`RunManifest`],
//!    [`Summary`]); `write` writes them (JSON lines, journal, histogram, Parquet:
//!    [`jsonl_to_parquet`]).
//! 5. **Evaluation**: `eval` scores a run against held-back truth ([`evaluate`]) with the error
//!    metrics of `metrics` ([`ade_fde`], [`risk_coverage`]).

mod convention;
mod ensemble;
mod eval;
mod filter;
mod frames;
mod interface;
mod job;
mod metrics;
mod model;
mod pixels;
mod runtime;
mod schema;
mod shard;
mod video;
mod write;

pub use convention::{COMMANDS, WAYPOINTS};
pub use ensemble::{
    calibration_of, member_statistics, BranchStats, Ensemble, EnsembleOptions, FrameInput,
    FrameStats, GraphOptimization,
};
pub use eval::{evaluate, load_truth, Commanded, CoverageRow, EvalReport, TruthEntry, COVERAGES};
pub use filter::{decide, Calibration, Decision, Filter, FilterError, OUT_OF_DISTRIBUTION_FACTOR};
pub use frames::{
    sample_indices, work_order, FrameKind, FramesError, Source, Video, VideoColour, VideoOptions,
    WorkItem, MAX_FRAMES_PER_VIDEO,
};
pub use interface::{Axis, ChannelOrder, Interface, OutputLayout};
pub use job::{
    merge, recorded_shard, run, PipelineError, Progress, RunConfig, RunOptions, RunReport,
};
pub use metrics::{
    ade_fde, format_risk_coverage, risk_coverage, ErrorMetrics, Path5, RiskRow, Scored,
};
pub use model::{MemberInfo, ModelError, ModelSpec, Normalization, MODEL_SCHEMA};
pub use pixels::{
    decode, decode_draft, decode_within, draft_scale, load_image, model_input, resize_bilinear,
    resize_plane, DecodeOptions, JpegDecoding, PixelError, Yuv420, YuvMatrix,
    CHROMA_ENLARGED_BELOW, MAX_IMAGE_SIDE, PREPROCESSING_VERSION,
};
pub use runtime::{init_runtime, RuntimeError};
pub use schema::{
    CalibrationReport, CityCounts, FailedRecord, JournalEntry, LabelRecord, RunManifest, Summary,
    Throughput, RUN_SCHEMA, SUMMARY_SCHEMA,
};
pub use shard::{stable_hash, Shard};
pub use video::{decode_video, VideoStreams};
pub use write::{
    jsonl_to_parquet, jsonl_to_parquet_with, read_jsonl, FooterMetadata, LabelParquetWriter,
    WriteError, PARQUET_FILE_SCHEMA, PARQUET_ROW_GROUP_ROWS, PARQUET_SCHEMA,
};
