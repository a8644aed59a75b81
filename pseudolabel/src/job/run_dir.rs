//! The layout of a run directory (`--out`, or a shard's): one home for the names of `run.json`,
//! `journal.jsonl` and the chunk files, and for what makes a chunk finished.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::PipelineError;
use crate::schema::{JournalEntry, RunManifest};
use crate::write::{self, WriteError};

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

/// A run directory held by one job ([`lock`]).
pub(super) struct RunLock {
    _file: std::fs::File,
}

/// Takes `dir` for this process: a second `run` or `merge` into the same directory is refused
/// while the returned guard lives. The lock is the OS's advisory file lock on `dir/.lock`, which
/// the OS drops when the process dies, so a killed run never leaves its directory held.
pub(super) fn lock(dir: &Path) -> Result<RunLock, PipelineError> {
    std::fs::create_dir_all(dir).map_err(write::io(dir))?;
    let path = dir.join(".lock");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(write::io(&path))?;
    match file.try_lock() {
        Ok(()) => Ok(RunLock { _file: file }),
        Err(std::fs::TryLockError::WouldBlock) => Err(PipelineError::Config(format!(
            "{} is in use by another anyd pseudolabel run or merge (it holds {}); wait for it to \
             finish or use another --out",
            dir.display(),
            path.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(write::io(&path)(e).into()),
    }
}

/// Where a chunk of a run directory stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) enum ChunkState {
    /// Journaled, and both files are the ones the journal describes.
    Finished,
    /// Not journaled (never finished, or killed before its journal line).
    Unfinished,
    /// Journaled, but a file is missing or is not what was written: why, naming the file.
    Damaged(String),
}

/// A chunk is finished when the journal records it and both its files are in place (they are
/// renamed into place before the journal line is written) with the journaled content: the same
/// sha256, or for a journal without hashes the same number of records.
pub(super) fn chunk_state(
    dir: &Path,
    done: &BTreeMap<usize, JournalEntry>,
    chunk: usize,
) -> ChunkState {
    let Some(entry) = done.get(&chunk) else {
        return ChunkState::Unfinished;
    };
    let files = [
        (
            chunk_records(dir, chunk),
            entry.records,
            &entry.records_sha256,
        ),
        (chunk_failed(dir, chunk), entry.failed, &entry.failed_sha256),
    ];
    for (path, count, sha256) in files {
        let bytes = match std::fs::read(&path) {
            Ok(bytes) => bytes,
            Err(e) => return ChunkState::Damaged(format!("{}: {e}", path.display())),
        };
        let problem = match sha256 {
            Some(want) => {
                let got = sha256_hex(&bytes);
                (got != *want).then(|| format!("sha256 {got}, the journal says {want}"))
            }
            None => {
                let lines = bytes
                    .split(|b| *b == b'\n')
                    .filter(|l| !l.is_empty())
                    .count();
                (lines != count).then(|| format!("{lines} records, the journal says {count}"))
            }
        };
        if let Some(problem) = problem {
            return ChunkState::Damaged(format!("{}: {problem}", path.display()));
        }
    }
    ChunkState::Finished
}

/// Lower-case hex sha256 of a chunk file's bytes, as the journal records it.
pub(super) fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    hex::encode(Sha256::digest(bytes))
}

/// The `run.json` of `dir`: its path, and the manifest or why its text is not one.
pub(super) fn read_manifest(
    dir: &Path,
) -> Result<(PathBuf, Result<RunManifest, serde_json::Error>), WriteError> {
    let path = run_json(dir);
    let text = std::fs::read_to_string(&path).map_err(|source| WriteError::Read {
        path: path.clone(),
        source,
    })?;
    let manifest = serde_json::from_str(&text);
    Ok((path, manifest))
}
