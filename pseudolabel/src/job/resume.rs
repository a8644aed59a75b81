//! Run identity and resumption: `run.json` says which job a directory holds (a run with other
//! inputs or settings is refused), and the journal which of its chunks are finished.

use std::path::Path;

use anyd_regions::RegionMap;

use super::order::WorkOrder;
use super::run_dir::{self, ChunkState};
use super::{PipelineError, RunConfig};
use crate::ensemble::Ensemble;
use crate::pixels::PREPROCESSING_VERSION;
use crate::schema::{RunManifest, RUN_SCHEMA};
use crate::shard::Shard;
use crate::write::{self, Journal, WriteError};

/// The identity of this run: its inputs and every setting that changes its labels.
pub(super) fn identity(
    config: &RunConfig,
    order: &WorkOrder,
    ensemble: &Ensemble,
    map: &RegionMap,
) -> RunManifest {
    let mut manifest = RunManifest {
        schema: RUN_SCHEMA.into(),
        job: String::new(),
        shard: config.shard.to_string(),
        total_items: order.total_items,
        work_order_sha256: order.sha256.clone(),
        columns: config.columns.to_map(),
        items: order.items.len(),
        chunk_size: config.options.chunk_size,
        batch_size: config.options.batch_size,
        default_speed: config.options.default_speed,
        sample_rate: config.options.video.sample_rate,
        jpeg_decoding: config.options.decode.jpeg_decoding,
        preprocessing: PREPROCESSING_VERSION,
        models: ensemble.spec().model_hashes(),
        interface: ensemble.spec().interface.clone(),
        region_map_hash: map.content_hash.clone(),
    };
    manifest.job = manifest.job_hash();
    manifest
}

/// The shard that the run directory `out` already holds (its `run.json`), if it holds one: what a
/// task resubmitted alone resumes ([`Shard::from_env`]).
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// assert_eq!(anyd_pseudolabel::recorded_shard(dir.path()), None);
/// ```
pub fn recorded_shard(out: &Path) -> Option<Shard> {
    let (_, manifest) = run_dir::read_manifest(out).ok()?;
    manifest.ok()?.shard.parse().ok()
}

/// Makes `out` the directory of this run: writes its `run.json`, or checks that the one there is
/// this run's.
pub(super) fn claim(out: &Path, manifest: &RunManifest) -> Result<(), PipelineError> {
    let chunks = run_dir::chunks(out);
    std::fs::create_dir_all(&chunks).map_err(|source| WriteError::Io {
        path: chunks,
        source,
    })?;
    let run_json = run_dir::run_json(out);
    if !run_json.exists() {
        write::write_atomic(&run_json, &write::pretty_json(manifest))?;
        return Ok(());
    }
    let (_, previous) = run_dir::read_manifest(out)?;
    let previous = previous.map_err(|e| {
        PipelineError::Config(format!(
            "{}: not a run manifest ({e}); use an empty --out",
            run_json.display()
        ))
    })?;
    if previous != *manifest {
        return Err(PipelineError::Config(format!(
            "{} holds a run with other inputs or settings ({}); resume with the same arguments or use another --out",
            out.display(),
            previous.describe_diff(manifest)
        )));
    }
    Ok(())
}

/// Opens the journal of `out` and returns it with the chunks still to label, in order.
pub(super) fn pending_chunks(
    out: &Path,
    n_chunks: usize,
) -> Result<(Journal, Vec<usize>), PipelineError> {
    let (journal, done) = Journal::open(&run_dir::journal(out))?;
    // Chunk n always holds the same frames, so a damaged chunk is simply labelled again.
    let pending: Vec<usize> = (0..n_chunks)
        .filter(|&c| match run_dir::chunk_state(out, &done, c) {
            ChunkState::Finished => false,
            ChunkState::Unfinished => true,
            ChunkState::Damaged(why) => {
                tracing::warn!(
                    "chunk {c} of {} is damaged ({why}); labelling it again",
                    out.display()
                );
                true
            }
        })
        .collect();
    let resumed = n_chunks - pending.len();
    if resumed > 0 {
        tracing::info!(
            "resuming {}: {resumed} of {n_chunks} chunks already finished",
            out.display()
        );
    }
    Ok((journal, pending))
}
