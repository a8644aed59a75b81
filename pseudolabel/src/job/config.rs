//! [`RunConfig`]: everything a run needs, [`RunOptions`]: the settings among it, each with its
//! default (the flags of `anyd pseudolabel run`), and [`RunConfig::validate`], where every check
//! of it is.

use std::path::PathBuf;

use anyd_io::ColumnMap;
use serde::{Deserialize, Serialize};

use super::PipelineError;
use crate::ensemble::EnsembleOptions;
use crate::filter::Filter;
use crate::frames::{Source, VideoOptions};
use crate::pixels::DecodeOptions;
use crate::shard::Shard;

/// The most decode threads a flag takes.
#[cfg(feature = "clap")]
const MAX_THREADS: u64 = 1024;

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Progress {
    /// A progress bar on a terminal, periodic log lines otherwise.
    #[default]
    Auto,
    /// Periodic log lines.
    Log,
    /// Nothing.
    Quiet,
}

/// Everything a run needs: its inputs and outputs, and its settings ([`RunOptions`]).
/// `anyd pseudolabel run`'s flags map one to one onto these fields (the frames' sources from
/// `--manifest`, `--frames-dir` and `--city-component`, the filter from the filter flags).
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
    /// How the run labels: batch and chunk sizes, threads, decoding, video sampling, ONNX Runtime.
    pub options: RunOptions,
    pub shard: Shard,
    pub progress: Progress,
}

/// The settings of a run, each declared once, with its flag, its range and its default
/// (`anyd pseudolabel run` flattens this struct, with the `clap` feature).
///
/// ```
/// let o = anyd_pseudolabel::RunOptions::default();
/// assert_eq!((o.batch_size, o.chunk_size, o.default_speed), (32, 256, 8.0));
/// assert_eq!(o.video.sample_rate, 2.0);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
#[serde(default, deny_unknown_fields)]
pub struct RunOptions {
    /// Frames per inference batch [range: 1 to 4096].
    #[cfg_attr(
        feature = "clap",
        arg(
            long, value_name = "N", value_parser = anyd_io::flags::integer::<usize>(1, 4096),
            default_value_t = RunOptions::default().batch_size
        )
    )]
    pub batch_size: usize,
    /// Frames per chunk, the unit of resumption (changing it starts a new run) [range: 1 to
    /// 1048576].
    #[cfg_attr(
        feature = "clap",
        arg(
            long, value_name = "N", value_parser = anyd_io::flags::integer::<usize>(1, 1 << 20),
            default_value_t = RunOptions::default().chunk_size
        )
    )]
    pub chunk_size: usize,
    /// Decode/resize threads [range: 1 to 1024] [default: number of CPUs].
    #[cfg_attr(
        feature = "clap",
        arg(
            long = "threads", value_name = "N",
            value_parser = anyd_io::flags::integer::<usize>(1, MAX_THREADS),
            default_value_t = RunOptions::default().decode_threads, hide_default_value = true
        )
    )]
    pub decode_threads: usize,
    /// How ONNX Runtime runs the members (threads, spinning, members side by side).
    #[cfg_attr(feature = "clap", command(flatten))]
    pub ensemble: EnsembleOptions,
    /// Speed (m/s) for frames without one; their labels say speed_imputed [range: 0 to 100].
    #[cfg_attr(
        feature = "clap",
        arg(
            long, value_name = "M/S", value_parser = anyd_io::flags::number::<f32>(0.0, 100.0),
            default_value_t = RunOptions::default().default_speed
        )
    )]
    pub default_speed: f32,
    /// How JPEG frames are decoded before the resize ([`crate::JpegDecoding::Exact`]: the
    /// training code's pixels).
    #[cfg_attr(feature = "clap", command(flatten))]
    pub decode: DecodeOptions,
    /// How videos are sampled, and the ffmpeg that decodes them.
    #[cfg_attr(feature = "clap", command(flatten))]
    pub video: VideoOptions,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            batch_size: 32,
            chunk_size: 256,
            decode_threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2),
            ensemble: EnsembleOptions::default(),
            default_speed: 8.0,
            decode: DecodeOptions::default(),
            video: VideoOptions::default(),
        }
    }
}

impl RunConfig {
    /// The embedded default: models in `data/models`, the sample frames and videos, `data/regions.json`.
    ///
    /// ```
    /// let c = anyd_pseudolabel::RunConfig::with_defaults("out".into());
    /// assert!(c.models[0].ends_with("models"));
    /// assert_eq!(c.options, anyd_pseudolabel::RunOptions::default());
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
            options: RunOptions::default(),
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
    /// c.options.video.sample_rate = 0.0;
    /// assert!(c.validate().unwrap_err().to_string().contains("--sample-rate 0"));
    /// ```
    pub fn validate(&self) -> Result<(), PipelineError> {
        let o = &self.options;
        if o.batch_size == 0 || o.chunk_size == 0 || o.decode_threads == 0 {
            return Err(PipelineError::Config(
                "batch size, chunk size and decode threads must be at least 1".into(),
            ));
        }
        if !o.default_speed.is_finite() {
            return Err(PipelineError::Config(format!(
                "default speed {} is not a number",
                o.default_speed
            )));
        }
        let rate = o.video.sample_rate;
        if !(rate.is_finite() && rate > 0.0) {
            return Err(PipelineError::Config(format!(
                "invalid --sample-rate {rate}: must be frames per second, > 0"
            )));
        }
        self.filter.validate()?;
        Ok(())
    }
}
