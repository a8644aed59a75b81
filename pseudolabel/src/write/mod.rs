//! Writing and reading a run's files: JSON lines, pretty JSON, the chunk journal (`journal`), the
//! figures (`figures`: histogram, kept per city, risk–coverage) and the Parquet copies of the label files (`parquet`). The records
//! themselves are in [`crate::schema`].
//!
//! Every file is written through [`anyd_io::write_atomic`] / [`anyd_io::AtomicFile`]
//! (a temporary name in the same directory, fsynced and renamed), so a reader (or a resumed run)
//! sees either the whole file or none of it.

mod figures;
mod journal;
mod parquet;

pub(crate) use figures::{histogram_png, kept_by_city_png, risk_coverage_png, CityScores};
pub(crate) use journal::Journal;
pub use parquet::{
    jsonl_to_parquet, jsonl_to_parquet_with, FooterMetadata, LabelParquetWriter,
    PARQUET_FILE_SCHEMA, PARQUET_ROW_GROUP_ROWS, PARQUET_SCHEMA,
};

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Errors writing or reading a run's files.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("writing {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {problem}")]
    Parse {
        path: PathBuf,
        line: usize,
        problem: String,
    },
    #[error("{0}")]
    Invalid(String),
    #[error("writing Parquet {path}: {source}")]
    Parquet {
        path: PathBuf,
        source: ::parquet::errors::ParquetError,
    },
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> WriteError + '_ {
    move |source| WriteError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// [`anyd_io::write_atomic`], its error naming the file.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    anyd_io::write_atomic(path, bytes).map_err(io(path))
}

/// Serialises records as JSON lines.
pub(crate) fn jsonl<T: Serialize>(records: &[T]) -> Vec<u8> {
    let mut out = Vec::with_capacity(records.len() * 400);
    for r in records {
        serde_json::to_writer(&mut out, r).expect("records serialise");
        out.push(b'\n');
    }
    out
}

/// Reads JSON lines, calling `f` on each value.
pub fn read_jsonl<T: for<'de> Deserialize<'de>>(
    path: &Path,
    mut f: impl FnMut(T) -> Result<(), WriteError>,
) -> Result<(), WriteError> {
    let file = File::open(path).map_err(io(path))?;
    for (i, line) in BufReader::with_capacity(1 << 16, file).lines().enumerate() {
        let line = line.map_err(io(path))?;
        if line.is_empty() {
            continue;
        }
        let v = serde_json::from_str(&line).map_err(|e| WriteError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            problem: e.to_string(),
        })?;
        f(v)?;
    }
    Ok(())
}

/// Pretty JSON and a final newline: `run.json` and `summary.json`.
pub(crate) fn pretty_json<T: Serialize>(value: &T) -> Vec<u8> {
    let mut b = serde_json::to_vec_pretty(value).expect("serialises");
    b.push(b'\n');
    b
}
