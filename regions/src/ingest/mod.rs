//! GPS traces (GPX 1.0/1.1 and CSV) → validated points, per city.
//!
//! A traces directory holds one subdirectory per city code (`DIR/MIA/*.gpx|*.csv`), which is
//! what `anyd regions fetch --out DIR` writes. Files are read in sorted name order so that a
//! build is deterministic; hidden files and directories, and other files (the fetch's
//! `fetch.json` manifest), are skipped.
//!
//! Every point read is counted exactly once: `invalid` (NaN, infinite, or latitude outside
//! [-90, 90] / longitude outside [-180, 180]), `outside` (valid but outside the city's extent) or
//! kept. Malformed input (truncated XML, a non-numeric coordinate, an unreadable time) is an
//! error naming the file and line, never silently dropped.
//!
//! CSV headers may spell their columns as real exports do (`Latitude`, `lng`, `capture_time`,
//! `trip_id`, …): see [`anyd_io::resolve_columns`] for the aliases and `--columns` mappings.
//!
//! GPX is read with a streaming pass of `xml-rs` (the XML parser under the `gpx` crate) rather
//! than `gpx::read`, because `gpx::read` rejects a whole file for one out-of-range coordinate
//! and its errors carry no line number; track/segment structure and `<time>` are kept.
//! Route points (`<rte>/<rtept>`) count as one segment per route; waypoints (`<wpt>`) are places,
//! not traces, and are skipped.
//!
//! Files follow the data: `dir` (a traces directory → its cities and trace files → one city's
//! kept points) reads each file with `gpx_reader` or `csv_reader`, which take times apart with
//! [`anyd_io::parse_time`].

mod csv_reader;
mod dir;
mod gpx_reader;

use std::path::PathBuf;

use anyd_io::ColumnError;

use crate::city::UnknownCity;
use crate::map::{InputFile, PointCounts};

pub use csv_reader::{read_csv, read_csv_with};
pub use dir::{
    city_dirs, city_trace_points, read_city, read_city_with, read_trace_file, read_trace_file_with,
    trace_files,
};
pub use gpx_reader::read_gpx;

/// One valid trace point; `time` is unix seconds, NaN when the point has none.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracePoint {
    pub lat: f64,
    pub lon: f64,
    pub time: f64,
}

impl TracePoint {
    /// The point's time, if it has one.
    pub fn time(&self) -> Option<f64> {
        self.time.is_finite().then_some(self.time)
    }
}

/// Points of one file, grouped into segments (GPX `<trkseg>`, or one CSV `track` id).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TraceFile {
    /// Segments of valid points, in file order.
    pub segments: Vec<Vec<TracePoint>>,
    /// Points read, valid or not.
    pub read: u64,
    /// Points with NaN, infinite or out-of-range coordinates (not in `segments`).
    pub invalid: u64,
}

/// The traces of one city, filtered to its extent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CityTraces {
    /// City code.
    pub code: String,
    /// Segments of kept points, files in sorted order.
    pub segments: Vec<Vec<TracePoint>>,
    pub counts: PointCounts,
    /// The files read (`<CODE>/<file name>`), with point counts and hashes.
    pub inputs: Vec<InputFile>,
}

impl CityTraces {
    /// Number of kept points.
    pub fn len(&self) -> usize {
        self.segments.iter().map(Vec::len).sum()
    }

    /// True when no point was kept.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Kept points in order (segment by segment).
    pub fn points(&self) -> impl Iterator<Item = &TracePoint> {
        self.segments.iter().flatten()
    }
}

/// Why traces could not be read. Every variant names the file or directory.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Malformed content at a 1-based line.
    #[error("{path}: line {line}: {problem}")]
    Malformed {
        path: PathBuf,
        line: u64,
        problem: String,
    },
    #[error("{path}: {problem}")]
    Format { path: PathBuf, problem: String },
    /// A CSV header whose columns could not be mapped (missing, ambiguous, not as `--columns` says).
    #[error("{path}: {source}")]
    Columns { path: PathBuf, source: ColumnError },
    #[error("traces directory {dir}: subdirectory {:?} is not a city code of the city table (known: {})", .city.code, .city.known)]
    UnknownCityDir { dir: PathBuf, city: UnknownCity },
}

/// Segment lengths of a file, for tests.
#[cfg(test)]
fn lens(f: &TraceFile) -> Vec<usize> {
    f.segments.iter().map(Vec::len).collect()
}
