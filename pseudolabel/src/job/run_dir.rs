//! The layout of a run directory (`--out`, or a shard's): one home for the names of `run.json`,
//! `journal.jsonl` and the chunk files, and for what makes a chunk finished.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::schema::{JournalEntry, RunManifest};
use crate::write::WriteError;

/// The run's identity ([`RunManifest`]).
pub(super) fn run_json(dir: &Path) -> PathBuf {
    dir.join("run.json")
}

/// The journal of finished chunks ([`JournalEntry`]).
pub(super) fn journal(dir: &Path) -> PathBuf {
    dir.join("journal.jsonl")
}

/// Where the chunk files are.
pub(super) fn chunks(dir: &Path) -> PathBuf {
    dir.join("chunks")
}

/// The label records of a chunk.
pub(super) fn chunk_records(dir: &Path, chunk: usize) -> PathBuf {
    chunks(dir).join(format!("{chunk:06}.jsonl"))
}

/// The failed-frame records of a chunk.
pub(super) fn chunk_failed(dir: &Path, chunk: usize) -> PathBuf {
    chunks(dir).join(format!("{chunk:06}.failed.jsonl"))
}

/// A chunk is finished when the journal records it and both its files are in place (they are
/// renamed into place before the journal line is written).
pub(super) fn is_finished(dir: &Path, done: &BTreeMap<usize, JournalEntry>, chunk: usize) -> bool {
    done.contains_key(&chunk)
        && chunk_records(dir, chunk).is_file()
        && chunk_failed(dir, chunk).is_file()
}

/// The `run.json` of `dir`: its path, and the manifest or why its text is not one.
pub(super) fn read_manifest(
    dir: &Path,
) -> Result<(PathBuf, Result<RunManifest, serde_json::Error>), WriteError> {
    let path = run_json(dir);
    let text = std::fs::read_to_string(&path).map_err(|source| WriteError::Io {
        path: path.clone(),
        source,
    })?;
    let manifest = serde_json::from_str(&text);
    Ok((path, manifest))
}
