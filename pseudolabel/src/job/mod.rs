//! The batch job: work order → chunks of decoded frames (thread pool) → batched ensemble
//! inference → records, chunk files + journal (writer thread) → filtered outputs.
//!
//! Crash safety: chunk `n` always holds the same frames (the work order is deterministic), each
//! finished chunk is renamed into place before the journal records it, and the final files are
//! assembled from the chunks in order. A run killed at any moment and started again with the same
//! arguments skips finished chunks and produces byte-identical outputs.
//!
//! [`run`] reads as the table of contents of a run; the files follow it: `config` (the settings
//! and their checks), `order` (the shard's work items, in chunks), `resume` (`run.json` and the
//! journal; the directory's file names are in `run_dir`), `decode`, `infer` and `records` (the three
//! stages of labelling, each on its own threads, with `progress`), `chunks` (reading the chunk files
//! back), `finalise` (filter and outputs); [`merge`] finalises the shards of one job together.

mod chunks;
mod config;
mod decode;
mod finalise;
mod infer;
mod merge;
mod order;
mod progress;
mod records;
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
    tracing::debug!(
        "region map and ensemble loaded in {:.3} s",
        started.elapsed().as_secs_f64()
    );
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
    tracing::debug!(
        "labelling starts {:.3} s into the run",
        started.elapsed().as_secs_f64()
    );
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

/// How many decoded batches may wait for the models: enough for the decode threads, which run
/// below the models' priority ([`decode`]), to work ahead in the members' idle moments; few
/// enough that memory stays a few batches of model inputs.
const DECODED_AHEAD: usize = 4;

/// Labels the pending chunks in three stages, each on its own threads and joined by bounded
/// queues: the decode threads decode them batch by batch ([`decode`]), this thread runs each batch
/// through the ensemble ([`infer`]), and the writer thread turns the results into records and
/// writes each finished chunk ([`records`]). `region_inputs` is what the ensemble is fed for each
/// region of the map, computed and checked once ([`Ensemble::region_inputs`]). Returns the frames
/// labelled.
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
    let mut writer = records::ChunkWriter::new(
        config,
        ensemble.spec().model_hashes(),
        index,
        &order.items,
        journal,
    );
    let streams = VideoStreams::new(&config.video);
    // Bounded queues, so memory does not grow with the manifest: at most `DECODED_AHEAD` decoded
    // batches wait for the models, and at most a chunk's worth of labelled batches for the writer,
    // so a chunk's fsyncs never hold up inference.
    let (decoded_tx, decoded_rx) = sync_channel(DECODED_AHEAD);
    let (labelled_tx, labelled_rx) =
        sync_channel::<infer::LabelledBatch>(config.chunk_size.div_ceil(config.batch_size));
    let mut frames = 0usize;
    let (inferred, written) = std::thread::scope(|scope| {
        let (pool, streams, progress) = (&pool, &streams, &progress);
        let producer = scope.spawn(move || {
            decode::decode_chunks(
                config, order, pending, size, index, streams, pool, decoded_tx,
            )
        });
        let writer = std::thread::Builder::new()
            .name("anyd-write".into())
            .spawn_scoped(scope, move || -> Result<(), PipelineError> {
                for labelled in labelled_rx {
                    let (items, failed) = (labelled.batch.items, labelled.batch.failed.len());
                    writer.add(labelled)?;
                    progress.advance(items, failed);
                }
                Ok(())
            })
            .map_err(|e| PipelineError::Config(format!("starting the writer thread: {e}")))?;
        // An error here drops both ends this thread holds: the decode thread stops at its next
        // send, and the writer finishes the batches it has and writes no partial chunk.
        let inferred = (|| -> Result<(), PipelineError> {
            for batch in decoded_rx {
                let items = batch.items;
                if labelled_tx
                    .send(infer::infer(ensemble, &region_inputs, batch)?)
                    .is_err()
                {
                    break; // the writer stopped on an error, which it returns
                }
                frames += items;
            }
            Ok(())
        })();
        drop(labelled_tx);
        let written = writer.join().expect("the writer thread does not panic");
        producer.join().expect("the decode thread does not panic");
        Ok::<_, PipelineError>((inferred, written))
    })?;
    // The writer's error first: when it stopped, inference stopped because of it. Both failing on
    // their own (a model error, then a full disk) is rare; the other error is logged then.
    match (inferred, written) {
        (Err(infer), Err(write)) => {
            tracing::error!("inference failed too: {infer}");
            return Err(write);
        }
        (inferred, written) => {
            written?;
            inferred?;
        }
    }
    progress.finish();
    Ok(frames)
}
