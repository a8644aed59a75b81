//! [`RunConfig`]: everything a run needs, and [`RunConfig::validate`], where every check of it is.

use std::path::PathBuf;

use anyd_io::ColumnMap;

use super::PipelineError;
use crate::ensemble::EnsembleOptions;
use crate::filter::Filter;
use crate::frames::{Source, VideoOptions};
use crate::pixels::JpegDecoding;
use crate::shard::Shard;

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Progress {
    /// A bar on a terminal, periodic log lines otherwise.
    #[default]
    Auto,
    Log,
    Quiet,
}

/// Everything a run needs; `anyd pseudolabel run` flags map one to one onto these fields.
#[derive(Debug, Clone, PartialEq)]
pub struct RunConfig {
    /// Model files, or one directory / `ensemble.toml`.
    pub models: Vec<PathBuf>,
    pub sources: Vec<Source>,
    /// Columns of CSV manifests named explicitly (`--columns`); other fields by alias.
    pub columns: ColumnMap,
    /// The `regions.json` the models were trained on.
    pub region_map: PathBuf,
    pub out: PathBuf,
    pub filter: Filter,
    /// Frames per inference batch.
    pub batch_size: usize,
    /// Frames per chunk (the unit of resumption).
    pub chunk_size: usize,
    /// Decode/resize threads.
    pub decode_threads: usize,
    /// How ONNX Runtime runs the members (threads, spinning, members side by side).
    pub ensemble: EnsembleOptions,
    /// Speed (m/s) used when a frame has none; such labels say `speed_imputed`.
    pub default_speed: f32,
    /// How JPEG frames are decoded before the resize ([`JpegDecoding::Exact`]: the training
    /// code's pixels).
    pub jpeg_decoding: JpegDecoding,
    pub video: VideoOptions,
    pub shard: Shard,
    pub progress: Progress,
}

impl RunConfig {
    /// The embedded default: models in `data/models`, the sample frames and videos, `data/regions.json`.
    ///
    /// ```
    /// let c = anyd_pseudolabel::RunConfig::with_defaults("out".into());
    /// assert!(c.models[0].ends_with("models"));
    /// assert_eq!(c.batch_size, 32);
    /// ```
    pub fn with_defaults(out: PathBuf) -> RunConfig {
        let data = anyd_io::default_data_dir();
        RunConfig {
            models: vec![data.join("models")],
            sources: vec![
                Source::Manifest(data.join("frames").join("manifest.jsonl")),
                Source::Manifest(data.join("videos").join("manifest.jsonl")),
            ],
            columns: ColumnMap::default(),
            region_map: data.join("regions.json"),
            out,
            filter: Filter::Calibrated,
            batch_size: 32,
            chunk_size: 256,
            decode_threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2),
            ensemble: EnsembleOptions::default(),
            default_speed: 8.0,
            jpeg_decoding: JpegDecoding::Exact,
            video: VideoOptions::default(),
            shard: Shard::default(),
            progress: Progress::Auto,
        }
    }

    /// Every check of the configuration, made before anything is read: counts at least 1, numbers
    /// that are numbers, the video sampling rate and the filter's parameters in their ranges.
    ///
    /// ```
    /// let mut c = anyd_pseudolabel::RunConfig::with_defaults("out".into());
    /// assert!(c.validate().is_ok());
    /// c.video.sample_rate = 0.0;
    /// assert!(c.validate().unwrap_err().to_string().contains("--sample-rate 0"));
    /// ```
    pub fn validate(&self) -> Result<(), PipelineError> {
        if self.batch_size == 0
            || self.chunk_size == 0
            || self.decode_threads == 0
            || self.ensemble.ort_threads == Some(0)
        {
            return Err(PipelineError::Config(
                "batch size, chunk size, decode threads and ONNX Runtime threads must be at least 1"
                    .into(),
            ));
        }
        if !self.default_speed.is_finite() {
            return Err(PipelineError::Config(format!(
                "default speed {} is not a number",
                self.default_speed
            )));
        }
        let rate = self.video.sample_rate;
        if !(rate.is_finite() && rate > 0.0) {
            return Err(PipelineError::Config(format!(
                "invalid --sample-rate {rate}: must be frames per second, > 0"
            )));
        }
        self.filter.validate()?;
        Ok(())
    }
}
