//! Frame sources → the deterministic work order → decoded, resized tensors.
//!
//! The work order is the manifest order with each video expanded to its sampled source frames
//! (`video#frame_index`); it is what makes chunks, resumption and sharding reproducible.
//!
//! The files follow a source's path into the order: `manifest` (JSONL and CSV manifests) and
//! `tree` (directory trees) read entries, `order` turns each entry into work items (a video into
//! its sampled frames, probed by `probe`).

mod manifest;
mod order;
mod probe;
mod tree;

pub use order::{sample_indices, MAX_FRAMES_PER_VIDEO};
pub(crate) use probe::video_arg;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyd_io::ColumnMap;

use crate::pixels::YuvMatrix;

use order::OrderBuilder;

/// Problems reading sources (job-level; per-frame problems become failed records instead).
#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {problem}")]
    Manifest {
        path: PathBuf,
        line: usize,
        problem: String,
    },
    #[error("{0}")]
    Source(String),
    #[error(
        "{what} needs the system ffmpeg, but `{program}` could not be run ({problem}); install ffmpeg (scripts/setup.sh does) or set ANYD_FFMPEG"
    )]
    Ffmpeg {
        what: String,
        program: String,
        problem: String,
    },
}

/// Where frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// A JSONL or CSV manifest (by extension); paths relative to the manifest's directory. JSONL
    /// keys are exactly `path`, `city`, `lat`, …; CSV headers may also use the aliases of
    /// [`MANIFEST_COLUMNS`](anyd_io::MANIFEST_COLUMNS) (`latitude`, `lng`,
    /// `speed_kmh`, …) or `--columns` names.
    Manifest(PathBuf),
    /// A directory tree of images/videos; the city is the path component at `city_component`
    /// (0 = first directory below `root`).
    Dir {
        root: PathBuf,
        city_component: usize,
    },
}

/// The ffmpeg program when neither `--ffmpeg` nor `ANYD_FFMPEG` names one: the one on `PATH`.
const DEFAULT_FFMPEG: &str = "ffmpeg";

/// How videos are sampled and decoded (flags of `anyd pseudolabel run`, with the `clap`
/// feature).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
#[serde(default, deny_unknown_fields)]
pub struct VideoOptions {
    /// Video frames sampled per second (2 = the 0.5 s waypoint step) [range: 0.001 to 1000].
    #[cfg_attr(
        feature = "clap",
        arg(
            long, value_name = "FPS", value_parser = anyd_io::flags::number::<f64>(0.001, 1000.0),
            default_value_t = VideoOptions::default().sample_rate
        )
    )]
    pub sample_rate: f64,
    /// The ffmpeg program used for videos (ffprobe is found next to it).
    #[cfg_attr(
        feature = "clap",
        arg(long, value_name = "PATH", env = "ANYD_FFMPEG", default_value = DEFAULT_FFMPEG)
    )]
    pub ffmpeg: PathBuf,
}

impl Default for VideoOptions {
    fn default() -> Self {
        let ffmpeg = std::env::var_os("ANYD_FFMPEG")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(DEFAULT_FFMPEG));
        VideoOptions {
            sample_rate: 2.0,
            ffmpeg,
        }
    }
}

/// A video of the work order.
#[derive(Debug, Clone, PartialEq)]
pub struct Video {
    pub id: String,
    pub path: PathBuf,
    /// The path as written in the source (recorded in outputs).
    pub source: String,
    pub fps: f64,
    /// Frames in the video's first video stream (ffprobe's packet count).
    pub frames: usize,
    /// How its pictures turn into RGB (ffprobe's pixel format and colour space).
    pub colour: VideoColour,
    pub lat: Option<Vec<Option<f64>>>,
    pub lon: Option<Vec<Option<f64>>>,
    pub speed: Option<Vec<Option<f64>>>,
}

/// What a video's first stream says about its colour, as far as the model input needs
/// ([`crate::pixels::Yuv420`]). The default is what a video that says nothing gets: BT.601,
/// limited range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct VideoColour {
    /// The YUV → RGB matrix (ffprobe's `color_space`, [`YuvMatrix::from_ffprobe`]).
    pub matrix: YuvMatrix,
    /// A full-range pixel format (`yuvj420p`, `yuvj422p`, …): ffmpeg is asked for `yuvj420p`
    /// rather than `yuv420p`, so it passes the samples on without converting their range.
    pub full_range_format: bool,
}

/// What to decode for one work item.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameKind {
    /// An image file: `dir` joined with the item's `source`.
    Image { dir: Arc<Path> },
    /// Source frame `index` of a video.
    VideoFrame { video: Arc<Video>, index: usize },
    /// Known to be unusable before decoding (e.g. a video ffprobe cannot read).
    Broken { reason: String },
}

/// One unit of the work order.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkItem {
    /// Position in the whole (unsharded) work order.
    pub seq: usize,
    /// Unique, stable id (`MIA-000123`, `MIA-0#35`).
    pub id: String,
    /// The input as written in the source (`MIA/MIA-000123.jpg`, `MIA-0.mp4#35`).
    pub source: String,
    pub city: Arc<str>,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub speed: Option<f64>,
    /// The command recorded in the source, if any.
    pub command: Option<Arc<str>>,
    pub timestamp: Option<f64>,
    pub kind: FrameKind,
}

/// Expands sources into the work order. Videos are probed (frame count, fps) here, several at a
/// time, so a missing ffmpeg is reported before any frame is processed; an unreadable video
/// becomes one broken item.
///
/// Manifests are read line by line straight into work items (a video's frames once it is probed,
/// after the last line), and items share their directory,
/// city and command strings, so the order costs about 200 bytes per frame (a 1M-line manifest:
/// ~0.2 GB) rather than a parsed copy of the manifest plus the items.
///
/// `columns` names columns of CSV manifests explicitly (`--columns`); JSONL is not affected.
pub fn work_order(
    sources: &[Source],
    video: &VideoOptions,
    columns: &ColumnMap,
) -> Result<Vec<WorkItem>, FramesError> {
    let mut order = OrderBuilder::new(video);
    for source in sources {
        match source {
            Source::Manifest(path) => manifest::read_manifest(path, &mut order, columns)?,
            Source::Dir {
                root,
                city_component,
            } => tree::walk_dir(root, *city_component, &mut order)?,
        }
    }
    let out = order.finish();
    let mut seen = HashMap::with_capacity(out.len());
    for (i, item) in out.iter().enumerate() {
        if let Some(first) = seen.insert(item.id.as_str(), i) {
            return Err(FramesError::Source(format!(
                "frame id {:?} appears twice in the work order (items {first} and {i}); ids must be unique",
                item.id
            )));
        }
    }
    Ok(out)
}
