//! # anyd-io
//!
//! The tools every anyd crate shares, none of them about region maps or models: how files are
//! written, how inputs' columns and times are read, where the embedded data is, and how a flag's
//! number is checked. Each item has one path, `anyd_io::Item`.
//!
//! - `atomic`: [`write_atomic`] and [`AtomicFile`], the workspace's one atomic write (a reader,
//!   or a resumed run, sees the old file or the new one, never a part of it).
//! - `columns`: the one alias table of CSV column names ([`resolve_columns`], [`ColumnMap`] for
//!   `--columns`), with the fields of trace CSVs ([`TRACE_COLUMNS`], `anyd regions build`) and of
//!   frame manifests ([`MANIFEST_COLUMNS`], `anyd pseudolabel run`).
//! - `time` (feature `time`): [`parse_time`], the times of trace points and manifest rows.
//! - [`default_data_dir`]: the embedded default data (`data/`), or `$ANYD_DATA`.
//! - [`flags`] (feature `clap`): the value parsers of every numeric flag of every `anyd` command,
//!   and of the settings `anyd serve` reads from its TOML file, so both refuse the same values
//!   with the same words.

mod atomic;
mod columns;
#[cfg(feature = "clap")]
pub mod flags;
#[cfg(feature = "time")]
mod time;

pub use atomic::{is_atomic_temp, write_atomic, AtomicFile};
pub use columns::{
    normalise_column, resolve_columns, ColumnError, ColumnField, ColumnMap, ColumnSchema,
    FoundColumn, ResolvedColumns, MANIFEST_COLUMNS, TRACE_COLUMNS,
};
#[cfg(feature = "time")]
pub use time::parse_time;

use std::path::PathBuf;

/// The embedded default data directory (`data/` of the anyd checkout), or `$ANYD_DATA` when set.
///
/// ```
/// let dir = anyd_io::default_data_dir();
/// assert!(dir.ends_with("data") || std::env::var_os("ANYD_DATA").is_some());
/// ```
pub fn default_data_dir() -> PathBuf {
    match std::env::var_os("ANYD_DATA") {
        Some(dir) => PathBuf::from(dir),
        None => {
            let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join("data");
            // Canonical when it exists, so messages show `/repo/data/...`, not `/repo/io/../data`.
            dir.canonicalize().unwrap_or(dir)
        }
    }
}
