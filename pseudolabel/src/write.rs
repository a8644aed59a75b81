//! Output records and crash-safe files: atomic writes, the chunk journal, summary and histogram;
//! [`parquet`] writes the columnar copies of the label files.
//!
//! Every file is written to a temporary name in the same directory, fsynced and renamed, so a
//! reader (or a resumed run) sees either the whole file or none of it.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::model::WAYPOINTS;

pub mod parquet;

/// Errors writing or reading a run's files.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("writing {path}: {source}")]
    Io {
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

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> WriteError + '_ {
    move |source| WriteError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// One pseudo-label: a (frame, command) with the ensemble's mean waypoints and their variance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRecord {
    /// Position of the frame in the job's work order (manifest order, videos expanded).
    pub seq: usize,
    /// Frame id (`MIA-000123`, `MIA-0#35`).
    pub id: String,
    /// The input as written in the source (`MIA/MIA-000123.jpg`, `MIA-0.mp4#35`).
    pub source: String,
    pub city: String,
    /// Region id and its index in the vocabulary (the model's `region` input).
    pub region: String,
    pub region_index: usize,
    /// `gps` (looked up from lat/lon), `city` (no GPS: the city-level id) or `city_gps_outside`
    /// (GPS outside every city of the map: the city-level id); with a map that has no city-level
    /// ids (before anyd 0.2), `city_origin` / `city_origin_gps_outside` (the region nearest the
    /// city's origin).
    pub region_source: String,
    /// The branch: `left`, `forward` or `right`.
    pub command: String,
    /// The command the frame was recorded with, when the source says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recorded_command: Option<String>,
    /// m/s; `speed_imputed` when the source had none and the configured default was used.
    pub speed: f32,
    pub speed_imputed: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp: Option<f64>,
    /// Ensemble mean `[x, y]` per waypoint, metres, ego frame.
    pub waypoints: [[f32; 2]; WAYPOINTS],
    /// Per waypoint: variance of x + variance of y across members, m².
    pub variance: [f32; WAYPOINTS],
    /// Mean of `variance` (the filter's confidence score).
    pub score: f32,
    pub max_variance: f32,
    /// `sha256:` of each member model.
    pub models: Vec<String>,
}

/// A frame or video that could not be labelled, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailedRecord {
    /// Position of the frame in the job's work order.
    pub seq: usize,
    pub id: String,
    pub source: String,
    pub city: String,
    pub reason: String,
}

/// Writes `bytes` to `path` atomically (temp file, fsync, rename, fsync of the directory).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let tmp = tmp_path(path);
    {
        let mut f = File::create(&tmp).map_err(io(&tmp))?;
        f.write_all(bytes).map_err(io(&tmp))?;
        f.sync_all().map_err(io(&tmp))?;
    }
    commit(&tmp, path)
}

/// The temporary name `atomic_write` uses for `path`.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Renames a finished temporary file into place and makes the rename durable.
pub fn commit(tmp: &Path, path: &Path) -> Result<(), WriteError> {
    std::fs::rename(tmp, path).map_err(io(path))?;
    if let Some(dir) = path.parent() {
        // Without this the rename itself may not survive a power cut.
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// A file written through a temporary name, committed by [`AtomicFile::finish`].
pub struct AtomicFile {
    tmp: PathBuf,
    path: PathBuf,
    out: std::io::BufWriter<File>,
}

impl AtomicFile {
    pub fn create(path: &Path) -> Result<AtomicFile, WriteError> {
        let tmp = tmp_path(path);
        let f = File::create(&tmp).map_err(io(&tmp))?;
        Ok(AtomicFile {
            tmp,
            path: path.to_path_buf(),
            out: std::io::BufWriter::with_capacity(1 << 16, f),
        })
    }
    /// Appends one JSON line.
    pub fn line<T: Serialize>(&mut self, value: &T) -> Result<(), WriteError> {
        serde_json::to_writer(&mut self.out, value).map_err(|e| WriteError::Io {
            path: self.tmp.clone(),
            source: e.into(),
        })?;
        self.out.write_all(b"\n").map_err(io(&self.tmp))
    }
    pub fn write_all(&mut self, bytes: &[u8]) -> Result<(), WriteError> {
        self.out.write_all(bytes).map_err(io(&self.tmp))
    }
    pub fn finish(self) -> Result<(), WriteError> {
        let f = self.out.into_inner().map_err(|e| WriteError::Io {
            path: self.tmp.clone(),
            source: e.into_error(),
        })?;
        f.sync_all().map_err(io(&self.tmp))?;
        drop(f);
        commit(&self.tmp, &self.path)
    }
}

/// Serialises records as JSON lines.
pub fn jsonl<T: Serialize>(records: &[T]) -> Vec<u8> {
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

/// One finished chunk, as recorded in the journal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct JournalEntry {
    pub chunk: usize,
    /// Work items in the chunk.
    pub items: usize,
    /// Label records (three per labelled frame).
    pub records: usize,
    pub failed: usize,
}

/// The progress journal: one JSON line per finished chunk, appended and fsynced after the chunk's
/// files are in place. A torn last line (killed mid-append) is ignored: that chunk is redone.
pub struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Opens (creating) the journal and returns the chunks it records as finished.
    pub fn open(path: &Path) -> Result<(Journal, BTreeMap<usize, JournalEntry>), WriteError> {
        let mut done = BTreeMap::new();
        let mut valid_len = 0u64;
        if path.exists() {
            let text = std::fs::read(path).map_err(io(path))?;
            let mut offset = 0usize;
            for line in text.split_inclusive(|b| *b == b'\n') {
                // Only complete lines count; the tail after the last newline is a torn write.
                if !line.ends_with(b"\n") {
                    break;
                }
                if let Ok(e) = serde_json::from_slice::<JournalEntry>(&line[..line.len() - 1]) {
                    done.insert(e.chunk, e);
                }
                offset += line.len();
            }
            valid_len = offset as u64;
        }
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(path)
            .map_err(io(path))?;
        // Drop a torn tail so the next append starts on a fresh line.
        file.set_len(valid_len).map_err(io(path))?;
        let mut journal = Journal {
            path: path.to_path_buf(),
            file,
        };
        use std::io::Seek;
        journal
            .file
            .seek(std::io::SeekFrom::End(0))
            .map_err(io(path))?;
        Ok((journal, done))
    }

    /// Records a finished chunk durably.
    pub fn append(&mut self, entry: &JournalEntry) -> Result<(), WriteError> {
        let mut line = serde_json::to_vec(entry).expect("journal entries serialise");
        line.push(b'\n');
        self.file.write_all(&line).map_err(io(&self.path))?;
        self.file.sync_data().map_err(io(&self.path))
    }
}

/// The chunk files of a run directory.
pub fn chunk_records_path(dir: &Path, chunk: usize) -> PathBuf {
    dir.join("chunks").join(format!("{chunk:06}.jsonl"))
}

/// The failed-frame part of a chunk.
pub fn chunk_failed_path(dir: &Path, chunk: usize) -> PathBuf {
    dir.join("chunks").join(format!("{chunk:06}.failed.jsonl"))
}

/// Quantiles (linear interpolation between order statistics) of sorted values.
///
/// ```
/// let q = anyd_pseudolabel::write::quantile(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.5);
/// assert_eq!(q, 3.0);
/// ```
pub fn quantile(sorted: &[f32], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let frac = pos - lo as f64;
    sorted[lo] as f64 * (1.0 - frac) + sorted[hi] as f64 * frac
}

/// Draws one histogram panel of scores per city (log-spaced bins shared by all panels; the red line
/// is the threshold), top to bottom in the order given, and returns the PNG bytes.
pub fn histogram_png(
    cities: &[(String, Vec<f32>)],
    threshold: Option<f32>,
) -> Result<Vec<u8>, WriteError> {
    use tiny_skia::{Color, Paint, Pixmap, Rect, Transform};
    const W: u32 = 640;
    const PANEL: u32 = 80;
    const BINS: usize = 64;
    let n = cities.len().max(1) as u32;
    let mut pix = Pixmap::new(W, PANEL * n)
        .ok_or_else(|| WriteError::Invalid("histogram has no size".into()))?;
    pix.fill(Color::WHITE);
    let all: Vec<f32> = cities
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .filter(|v| *v > 0.0 && v.is_finite())
        .collect();
    let (lo, hi) = all
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    if all.is_empty() || lo >= hi {
        return pix
            .encode_png()
            .map_err(|e| WriteError::Invalid(format!("encoding histogram: {e}")));
    }
    let (llo, lhi) = ((lo as f64).ln(), (hi as f64).ln() + 1e-9);
    let bin = |v: f32| -> usize {
        ((((v.max(lo) as f64).ln() - llo) / (lhi - llo)) * BINS as f64)
            .floor()
            .clamp(0.0, (BINS - 1) as f64) as usize
    };
    let palette = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ];
    for (row, (_, scores)) in cities.iter().enumerate() {
        let mut counts = [0u32; BINS];
        for &s in scores.iter().filter(|s| s.is_finite()) {
            counts[bin(s)] += 1;
        }
        let max = *counts.iter().max().unwrap_or(&1) as f32;
        let (r, g, b) = palette[row % palette.len()];
        let mut paint = Paint::default();
        paint.set_color_rgba8(r, g, b, 255);
        let top = (row as u32 * PANEL) as f32;
        let bw = W as f32 / BINS as f32;
        for (i, &c) in counts.iter().enumerate() {
            if c == 0 {
                continue;
            }
            let h = (PANEL as f32 - 6.0) * c as f32 / max.max(1.0);
            if let Some(rect) = Rect::from_xywh(
                i as f32 * bw + 1.0,
                top + PANEL as f32 - 2.0 - h,
                bw - 2.0,
                h,
            ) {
                pix.fill_rect(rect, &paint, Transform::identity(), None);
            }
        }
        let mut line = Paint::default();
        line.set_color_rgba8(200, 200, 200, 255);
        if let Some(rect) = Rect::from_xywh(0.0, top + PANEL as f32 - 1.0, W as f32, 1.0) {
            pix.fill_rect(rect, &line, Transform::identity(), None);
        }
    }
    if let Some(t) = threshold.filter(|t| *t > 0.0 && t.is_finite()) {
        let x =
            (((t as f64).ln() - llo) / (lhi - llo) * W as f64).clamp(0.0, W as f64 - 2.0) as f32;
        let mut red = Paint::default();
        red.set_color_rgba8(220, 0, 0, 255);
        if let Some(rect) = Rect::from_xywh(x, 0.0, 2.0, (PANEL * n) as f32) {
            pix.fill_rect(rect, &red, Transform::identity(), None);
        }
    }
    pix.encode_png()
        .map_err(|e| WriteError::Invalid(format!("encoding histogram: {e}")))
}
