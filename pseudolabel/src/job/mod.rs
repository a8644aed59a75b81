//! The batch job: work order → chunks of decoded frames (thread pool) → batched ensemble
//! inference → chunk files + journal → filtered outputs.
//!
//! Crash safety: chunk `n` always holds the same frames (the work order is deterministic), each
//! finished chunk is renamed into place before the journal records it, and the final files are
//! assembled from the chunks in order. A run killed at any moment and started again with the same
//! arguments skips finished chunks and produces byte-identical outputs.
//!
//! [`run`] reads as the table of contents of a run; the files follow it: `config` (the settings
//! and their checks), `order` (the shard's work items, in chunks), `resume` (`run.json` and the
//! journal; the directory's file names are in `run_dir`), `decode` and `infer` (the two threads of
//! labelling, with `progress`), `chunks` (reading the chunk files back), `finalise` (filter and
//! outputs); [`merge`] finalises the shards of one job together.

mod chunks;
mod config;
mod decode;
mod finalise;
mod infer;
mod merge;
mod order;
mod progress;
mod resume;
mod run_dir;

pub use config::{Progress, RunConfig};
pub use merge::merge;

use std::path::PathBuf;
use std::sync::mpsc::sync_channel;
use std::time::Instant;

use anyd_regions::{RegionIndex, RegionMap};

use crate::ensemble::{self, Ensemble};
use crate::filter::{self, Calibration, Filter};
use crate::frames::FramesError;
use crate::model::ModelError;
use crate::schema::{Summary, Throughput};
use crate::video::VideoStreams;
use crate::write::{Journal, WriteError};
use order::WorkOrder;
use progress::ProgressReporter;

/// Errors that stop a job (per-frame problems go to `failed.jsonl` instead).
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Frames(#[from] FramesError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Filter(#[from] filter::FilterError),
    #[error("region map {path}: {problem}")]
    RegionMap { path: PathBuf, problem: String },
    #[error("{0}")]
    Config(String),
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    pub summary: Summary,
    pub out: PathBuf,
}

impl RunReport {
    /// True when some frames failed (the CLI exits with the "partial" code).
    pub fn partial(&self) -> bool {
        self.summary.failed > 0
    }
}

/// Runs (or resumes) a pseudo-labelling job and writes its outputs to `config.out`.
pub fn run(config: &RunConfig) -> Result<RunReport, PipelineError> {
    config.validate()?;
    let started = Instant::now();
    let (map, ensemble, region_inputs) = load_models(config)?;
    let (filter, calibration) = resolve_filter(config)?;
    tracing::info!(
        "ONNX Runtime: {}; batch size {}, decode threads {}, JPEG decoding {}",
        ensemble.options().describe(),
        config.batch_size,
        config.decode_threads,
        config.jpeg_decoding
    );
    let order = WorkOrder::read(config)?;
    let manifest = resume::identity(config, &order, &ensemble, &map);
    let _lock = run_dir::lock(&config.out)?;
    resume::claim(&config.out, &manifest)?;
    let n_chunks = order.chunks();
    let (mut journal, pending) = resume::pending_chunks(&config.out, n_chunks)?;

    let index = RegionIndex::new(&map);
    if let Some(warning) = map.city_level_warning() {
        tracing::warn!("{warning}");
    }
    let frames = label(
        config,
        &ensemble,
        region_inputs,
        &index,
        &order,
        &pending,
        &mut journal,
    )?;
    let elapsed = started.elapsed().as_secs_f64();
    let throughput = Throughput {
        frames,
        seconds: elapsed,
        frames_per_s: if elapsed > 0.0 {
            frames as f64 / elapsed
        } else {
            0.0
        },
        resumed_chunks: n_chunks - pending.len(),
    };
    let summary = finalise::finalise(
        std::slice::from_ref(&config.out),
        &config.out,
        &filter,
        calibration.as_ref(),
        throughput,
        &[n_chunks],
        &manifest,
    )?;
    Ok(RunReport {
        summary,
        out: config.out.clone(),
    })
}

/// Loads and checks the region map and the ensemble, before any frame is read; with the
/// ensemble's input for each region of the map.
fn load_models(config: &RunConfig) -> Result<(RegionMap, Ensemble, Vec<i64>), PipelineError> {
    let map = RegionMap::load(&config.region_map).map_err(|e| PipelineError::RegionMap {
        path: config.region_map.clone(),
        problem: e.to_string(),
    })?;
    let ensemble = Ensemble::open(&config.models, &config.ensemble)?;
    let region_inputs = ensemble.region_inputs(&map)?;
    Ok((map, ensemble, region_inputs))
}

/// The run's filter with [`Filter::Calibrated`] resolved against the ensemble's `[calibration]`,
/// and that calibration; says in the log which threshold that is.
fn resolve_filter(config: &RunConfig) -> Result<(Filter, Option<Calibration>), PipelineError> {
    let calibration = ensemble::calibration_of(&config.models)?;
    match (&config.filter, &calibration) {
        (Filter::Calibrated, Some(c)) => tracing::info!(
            "filter: the ensemble's calibrated threshold, score <= {} m² (target ADE {} m{})",
            c.max_variance,
            c.target_ade,
            if c.source.is_empty() { String::new() } else { format!(", {}", c.source) }
        ),
        (Filter::Calibrated, None) => tracing::warn!(
            "filter: the ensemble has no [calibration] in its ensemble.toml, so the lowest-variance \
             half of this run's labels is kept, whatever their scores; calibrate it \
             (python -m anyd_train.export --calibration) or pass --max-variance / --calibrate"
        ),
        _ => {}
    }
    Ok((config.filter.resolve(calibration.as_ref()), calibration))
}

/// Labels the pending chunks: the decode threads decode them batch by batch ([`decode`]) while
/// this thread runs each batch through the ensemble and writes each finished chunk ([`infer`]).
/// `region_inputs` is what the ensemble is fed for each region of the map, computed and checked
/// once ([`Ensemble::region_inputs`]). Returns the frames labelled.
fn label(
    config: &RunConfig,
    ensemble: &Ensemble,
    region_inputs: Vec<i64>,
    index: &RegionIndex,
    order: &WorkOrder,
    pending: &[usize],
    journal: &mut Journal,
) -> Result<usize, PipelineError> {
    let size = ensemble.spec().input_size;
    let pool = decode::decode_pool(config.decode_threads)?;
    let already: usize = (0..order.chunks())
        .filter(|c| !pending.contains(c))
        .map(|c| order.chunk(c).len())
        .sum();
    let progress = ProgressReporter::new(config.progress, order.items.len(), already);
    let mut labeller = infer::Labeller::new(
        config,
        ensemble,
        region_inputs,
        index,
        &order.items,
        journal,
    );
    let streams = VideoStreams::new(&config.video);
    let mut frames = 0usize;
    std::thread::scope(|scope| -> Result<(), PipelineError> {
        // Bounded: at most two decoded batches wait for the inference thread, so memory does not
        // grow with the manifest.
        let (tx, rx) = sync_channel(2);
        let (pool, streams) = (&pool, &streams);
        let producer = scope.spawn(move || {
            decode::decode_chunks(config, order, pending, size, index, streams, pool, tx)
        });
        for batch in rx {
            let failed = labeller.label(&batch)?;
            frames += batch.items;
            progress.advance(batch.items, failed);
            if batch.last_of_chunk {
                labeller.finish_chunk(batch.chunk)?;
            }
        }
        producer.join().expect("the decode thread does not panic");
        Ok(())
    })?;
    progress.finish();
    Ok(frames)
}
