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

pub use config::{Progress, RunConfig, RunOptions};
pub use merge::merge;
pub use resume::recorded_shard;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::{Arc, Mutex};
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
        "ONNX Runtime: {}; batch size {}, batches in flight {}, decode threads {}, JPEG decoding {}",
        ensemble.options().describe(),
        config.options.batch_size,
        ensemble.options().batches_in_flight(),
        config.options.decode_threads,
        config.options.decode.jpeg_decoding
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
    let ensemble = Ensemble::open(&config.models, &config.options.ensemble)?;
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
/// queues: the decode threads decode them batch by batch ([`decode`]), the inference lanes run
/// each batch through the ensemble ([`infer`]; [`EnsembleOptions::batches_in_flight`] lanes, each
/// taking the next decoded batch), and the writer thread puts the results back in work order,
/// turns them into records and writes each finished chunk ([`records`]). `region_inputs` is what
/// the ensemble is fed for each region of the map, computed and checked once
/// ([`Ensemble::region_inputs`]). Returns the frames labelled.
///
/// [`EnsembleOptions::batches_in_flight`]: crate::EnsembleOptions::batches_in_flight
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
    let pool = decode::decode_pool(config.options.decode_threads)?;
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
    let streams = VideoStreams::new(&config.options.video);
    // Bounded queues, so memory does not grow with the manifest: at most `DECODED_AHEAD` decoded
    // batches wait for the models, and at most a chunk's worth of labelled batches for the writer,
    // so a chunk's fsyncs never hold up inference.
    let (decoded_tx, decoded_rx) = sync_channel(DECODED_AHEAD);
    let (labelled_tx, labelled_rx) = sync_channel::<(usize, infer::LabelledBatch)>(
        config
            .options
            .chunk_size
            .div_ceil(config.options.batch_size),
    );
    let lanes = ensemble.options().batches_in_flight();
    // The lanes share the decoded queue, each batch numbered as it is taken (so the writer can put
    // them back in order); the last lane to finish drops it, which stops the decode thread.
    let decoded = Arc::new(Mutex::new(NumberedBatches {
        rx: decoded_rx,
        next: 0,
    }));
    let stop = AtomicBool::new(false);
    let (inferred, written) = std::thread::scope(|scope| {
        let (pool, streams, progress) = (&pool, &streams, &progress);
        let (region_inputs, stop) = (&region_inputs, &stop);
        let producer = scope.spawn(move || {
            decode::decode_chunks(
                config, order, pending, size, index, streams, pool, decoded_tx,
            )
        });
        let writer = std::thread::Builder::new()
            .name("anyd-write".into())
            .spawn_scoped(scope, move || -> Result<(), PipelineError> {
                // Batches finish out of order across lanes: each waits here for the ones before it.
                let mut in_order = InOrder::default();
                for (n, labelled) in labelled_rx {
                    in_order.put(n, labelled);
                    while let Some(labelled) = in_order.next_ready() {
                        let (items, failed) = (labelled.batch.items, labelled.batch.failed.len());
                        writer.add(labelled)?;
                        progress.advance(items, failed);
                    }
                }
                Ok(())
            })
            .map_err(|e| PipelineError::Config(format!("starting the writer thread: {e}")))?;
        let mut lane_handles = Vec::with_capacity(lanes);
        for lane in 0..lanes {
            let (decoded, labelled_tx) = (Arc::clone(&decoded), labelled_tx.clone());
            let handle = std::thread::Builder::new()
                .name(format!("anyd-infer-{lane}"))
                .spawn_scoped(scope, move || {
                    infer_lane(ensemble, region_inputs, &decoded, &labelled_tx, stop)
                });
            match handle {
                Ok(h) => lane_handles.push(h),
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    tracing::error!("starting inference lane {lane}: {e}");
                }
            }
        }
        // Only the lanes hold the queues' ends now: when they stop, the decode thread stops at its
        // next send, and the writer finishes the batches it has in order and writes no partial chunk.
        drop((decoded, labelled_tx));
        let mut frames = 0usize;
        let mut inferred: Result<(), PipelineError> = if lane_handles.len() < lanes {
            Err(PipelineError::Config(
                "an inference lane did not start".into(),
            ))
        } else {
            Ok(())
        };
        for h in lane_handles {
            match h.join().expect("an inference lane does not panic") {
                Ok(n) => frames += n,
                Err(e) if inferred.is_ok() => inferred = Err(e),
                Err(e) => tracing::error!("another inference lane failed too: {e}"),
            }
        }
        let written = writer.join().expect("the writer thread does not panic");
        producer.join().expect("the decode thread does not panic");
        Ok::<_, PipelineError>((inferred.map(|()| frames), written))
    })?;
    // The writer's error first: when it stopped, inference stopped because of it. Both failing on
    // their own (a model error, then a full disk) is rare; the other error is logged then.
    match (inferred, written) {
        (Err(infer), Err(write)) => {
            tracing::error!("inference failed too: {infer}");
            Err(write)
        }
        (inferred, written) => {
            written?;
            let frames = inferred?;
            progress.finish();
            Ok(frames)
        }
    }
}

/// Numbered items put back in their order: `next_ready` gives item 0, 1, 2… as soon as each and
/// all before it are in.
struct InOrder<T> {
    waiting: BTreeMap<usize, T>,
    next: usize,
}

impl<T> Default for InOrder<T> {
    fn default() -> Self {
        InOrder {
            waiting: BTreeMap::new(),
            next: 0,
        }
    }
}

impl<T> InOrder<T> {
    fn put(&mut self, n: usize, item: T) {
        self.waiting.insert(n, item);
    }

    fn next_ready(&mut self) -> Option<T> {
        let item = self.waiting.remove(&self.next)?;
        self.next += 1;
        Some(item)
    }
}

/// The decoded queue as the lanes share it: the receiver, and the number the next batch taken
/// gets (its place in work order).
struct NumberedBatches {
    rx: Receiver<decode::DecodedBatch>,
    next: usize,
}

/// One inference lane: takes the next decoded batch, runs it through the ensemble and sends it on
/// numbered, until the queue ends, the writer stops, or another lane failed (`stop`). Returns the
/// frames it labelled.
fn infer_lane(
    ensemble: &Ensemble,
    region_inputs: &[i64],
    decoded: &Mutex<NumberedBatches>,
    labelled_tx: &std::sync::mpsc::SyncSender<(usize, infer::LabelledBatch)>,
    stop: &AtomicBool,
) -> Result<usize, PipelineError> {
    let mut frames = 0usize;
    while !stop.load(Ordering::Relaxed) {
        let (n, batch) = {
            let mut queue = decoded.lock().unwrap_or_else(|p| p.into_inner());
            let Ok(batch) = queue.rx.recv() else { break };
            queue.next += 1;
            (queue.next - 1, batch)
        };
        let items = batch.items;
        let labelled = match infer::infer(ensemble, region_inputs, batch) {
            Ok(labelled) => labelled,
            Err(e) => {
                stop.store(true, Ordering::Relaxed);
                return Err(e);
            }
        };
        if labelled_tx.send((n, labelled)).is_err() {
            break; // the writer stopped on an error, which it returns
        }
        frames += items;
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::InOrder;

    #[test]
    fn batches_finished_out_of_order_come_out_in_order() {
        let mut q = InOrder::default();
        q.put(1, "b");
        assert_eq!(q.next_ready(), None, "0 is not in yet");
        q.put(0, "a");
        q.put(3, "d");
        assert_eq!(
            (q.next_ready(), q.next_ready(), q.next_ready()),
            (Some("a"), Some("b"), None)
        );
        q.put(2, "c");
        assert_eq!(
            (q.next_ready(), q.next_ready(), q.next_ready()),
            (Some("c"), Some("d"), None)
        );
    }
}
