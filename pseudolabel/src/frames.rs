//! Frame sources → the deterministic work order → decoded, resized tensors.
//!
//! The work order is the manifest order with each video expanded to its sampled source frames
//! (`video#frame_index`); it is what makes chunks, resumption and sharding reproducible.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;

use serde::Deserialize;

use crate::pixels::JpegDecoding;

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
    /// A JSONL or CSV manifest (by extension); paths relative to the manifest's directory.
    Manifest(PathBuf),
    /// A directory tree of images/videos; the city is the path component at `city_component`
    /// (0 = first directory below `root`).
    Dir {
        root: PathBuf,
        city_component: usize,
    },
}

/// How videos are sampled and decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoOptions {
    /// Frames per second to sample (2 = the 0.5 s waypoint step).
    pub sample_rate: f64,
    /// The ffmpeg program (ffprobe is looked up next to it).
    pub ffmpeg: PathBuf,
}

impl Default for VideoOptions {
    fn default() -> Self {
        let ffmpeg = std::env::var_os("ANYD_FFMPEG")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from("ffmpeg"));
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
    pub lat: Option<Vec<Option<f64>>>,
    pub lon: Option<Vec<Option<f64>>>,
    pub speed: Option<Vec<Option<f64>>>,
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

/// One manifest line (JSONL object or CSV row).
#[derive(Debug, Clone, Default, Deserialize)]
struct Entry {
    id: Option<String>,
    video: Option<String>,
    path: Option<String>,
    city: Option<String>,
    #[serde(default, deserialize_with = "scalar_or_list")]
    lat: Option<Series>,
    #[serde(default, deserialize_with = "scalar_or_list")]
    lon: Option<Series>,
    #[serde(default, deserialize_with = "scalar_or_list")]
    speed: Option<Series>,
    command: Option<String>,
    timestamp: Option<f64>,
    fps: Option<f64>,
}

/// A per-frame value, or a per-source-frame array for videos.
#[derive(Debug, Clone, PartialEq)]
enum Series {
    One(f64),
    Many(Vec<Option<f64>>),
}

fn scalar_or_list<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Series>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        One(f64),
        Many(Vec<Option<f64>>),
        Text(String),
    }
    Ok(match Option::<Raw>::deserialize(d)? {
        None => None,
        Some(Raw::One(v)) => Some(Series::One(v)),
        Some(Raw::Many(v)) => Some(Series::Many(v)),
        // CSV cells arrive as text; an empty cell means "not given".
        Some(Raw::Text(s)) if s.trim().is_empty() => None,
        Some(Raw::Text(s)) => {
            Some(Series::One(s.trim().parse().map_err(|_| {
                serde::de::Error::custom(format!("{s:?} is not a number"))
            })?))
        }
    })
}

const IMAGE_EXTS: [&str; 3] = ["jpg", "jpeg", "png"];
const VIDEO_EXTS: [&str; 3] = ["mp4", "mkv", "webm"];

fn ext_of(path: &str) -> String {
    Path::new(path)
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase()
}

/// Expands sources into the work order. Videos are probed (frame count, fps) here, so a missing
/// ffmpeg is reported before any frame is processed; an unreadable video becomes one broken item.
///
/// Manifests are read line by line straight into work items, and items share their directory,
/// city and command strings, so the order costs about 200 bytes per frame (a 1M-line manifest:
/// ~0.2 GB) rather than a parsed copy of the manifest plus the items.
pub fn work_order(sources: &[Source], video: &VideoOptions) -> Result<Vec<WorkItem>, FramesError> {
    let mut order = OrderBuilder {
        video,
        out: Vec::new(),
        checked_ffmpeg: false,
        strings: std::collections::HashSet::new(),
    };
    for source in sources {
        match source {
            Source::Manifest(path) => read_manifest(path, &mut order)?,
            Source::Dir {
                root,
                city_component,
            } => walk_dir(root, *city_component, &mut order)?,
        }
    }
    let out = order.out;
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

/// The work order as it is read: entries in, items out.
struct OrderBuilder<'a> {
    video: &'a VideoOptions,
    out: Vec<WorkItem>,
    checked_ffmpeg: bool,
    /// One shared copy of each city and command string.
    strings: std::collections::HashSet<Arc<str>>,
}

impl OrderBuilder<'_> {
    fn shared(&mut self, s: &str) -> Arc<str> {
        if let Some(hit) = self.strings.get(s) {
            return hit.clone();
        }
        let new: Arc<str> = Arc::from(s);
        self.strings.insert(new.clone());
        new
    }

    /// Adds one manifest entry (line `line` of `origin`; paths relative to `dir`).
    fn push(
        &mut self,
        dir: &Arc<Path>,
        origin: &Path,
        line: usize,
        e: Entry,
    ) -> Result<(), FramesError> {
        let manifest_error = |problem: String| FramesError::Manifest {
            path: origin.to_path_buf(),
            line,
            problem,
        };
        let path = e
            .path
            .ok_or_else(|| manifest_error("has no `path`".into()))?;
        let city = match e.city.as_deref() {
            Some(c) if !c.is_empty() => self.shared(c),
            _ => return Err(manifest_error(format!("{path}: has no `city`"))),
        };
        let command = e.command.as_deref().map(|c| self.shared(c));
        let ext = ext_of(&path);
        let is_video = e.video.is_some() || VIDEO_EXTS.contains(&ext.as_str());
        if !is_video && !IMAGE_EXTS.contains(&ext.as_str()) {
            return Err(manifest_error(format!(
                "{path}: unsupported file type (images: JPEG/PNG, videos: MP4/MKV/WebM)"
            )));
        }
        if !is_video {
            let one = |s: &Option<Series>| match s {
                Some(Series::One(v)) => Some(*v),
                _ => None,
            };
            self.out.push(WorkItem {
                seq: self.out.len(),
                id: e.id.unwrap_or_else(|| path.clone()),
                lat: one(&e.lat),
                lon: one(&e.lon),
                speed: one(&e.speed),
                source: path,
                city,
                command,
                timestamp: e.timestamp,
                kind: FrameKind::Image { dir: dir.clone() },
            });
            return Ok(());
        }
        if !self.checked_ffmpeg {
            check_ffmpeg(self.video, origin)?;
            self.checked_ffmpeg = true;
        }
        let full = dir.join(&path);
        let id = e.video.or(e.id).unwrap_or_else(|| path.clone());
        let series = |s: Option<Series>| match s {
            Some(Series::Many(v)) => Some(v),
            _ => None,
        };
        match probe(&full, self.video) {
            Err(reason) => self.out.push(WorkItem {
                seq: self.out.len(),
                id,
                source: path,
                city,
                lat: None,
                lon: None,
                speed: None,
                command: None,
                timestamp: None,
                kind: FrameKind::Broken { reason },
            }),
            Ok((count, probed_fps)) => {
                let fps = e.fps.unwrap_or(probed_fps);
                let v = Arc::new(Video {
                    id: id.clone(),
                    path: full,
                    source: path.clone(),
                    fps,
                    lat: series(e.lat),
                    lon: series(e.lon),
                    speed: series(e.speed),
                });
                for index in sample_indices(count, fps, self.video.sample_rate) {
                    let at = |s: &Option<Vec<Option<f64>>>| {
                        s.as_ref().and_then(|v| v.get(index).copied().flatten())
                    };
                    self.out.push(WorkItem {
                        seq: self.out.len(),
                        id: format!("{id}#{index}"),
                        source: format!("{path}#{index}"),
                        city: city.clone(),
                        lat: at(&v.lat),
                        lon: at(&v.lon),
                        speed: at(&v.speed),
                        command: command.clone(),
                        timestamp: e.timestamp.map(|t| t + index as f64 / fps),
                        kind: FrameKind::VideoFrame {
                            video: v.clone(),
                            index,
                        },
                    });
                }
            }
        }
        Ok(())
    }
}

/// Source frame indices sampled at `rate` frames/s from a `fps` video of `count` frames: the frame
/// nearest each multiple of `1/rate` seconds (0, 5, 10, … for 10 fps at 2/s).
///
/// ```
/// use anyd_pseudolabel::frames::sample_indices;
/// assert_eq!(sample_indices(12, 10.0, 2.0), vec![0, 5, 10]);
/// // 25 fps at 10 frames/s: 0 s, 0.1 s, 0.2 s → frames 0, 2 (2.5 floored), 5.
/// assert_eq!(sample_indices(6, 25.0, 10.0), vec![0, 2, 5]);
/// ```
pub fn sample_indices(count: usize, fps: f64, rate: f64) -> Vec<usize> {
    if count == 0 || fps.is_nan() || rate.is_nan() || fps <= 0.0 || rate <= 0.0 {
        return Vec::new();
    }
    let step = fps / rate;
    let mut out = Vec::new();
    let mut k = 0usize;
    loop {
        // Floor of k·step (plus a tolerance for float error): deterministic and never past the end.
        let idx = (k as f64 * step + 1e-9).floor() as usize;
        if idx >= count {
            break;
        }
        if out.last() != Some(&idx) {
            out.push(idx);
        }
        k += 1;
    }
    out
}

fn read_manifest(path: &Path, order: &mut OrderBuilder) -> Result<(), FramesError> {
    let base: Arc<Path> = Arc::from(path.parent().unwrap_or(Path::new(".")));
    let file = std::fs::File::open(path).map_err(|source| FramesError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    if ext_of(&path.to_string_lossy()) == "csv" {
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_reader(file);
        for (i, row) in reader.deserialize::<Entry>().enumerate() {
            let entry = row.map_err(|e| FramesError::Manifest {
                path: path.to_path_buf(),
                line: i + 2,
                problem: e.to_string(),
            })?;
            order.push(&base, path, i + 2, entry)?;
        }
    } else {
        for (i, line) in BufReader::new(file).lines().enumerate() {
            let line = line.map_err(|source| FramesError::Read {
                path: path.to_path_buf(),
                source,
            })?;
            if line.trim().is_empty() {
                continue;
            }
            let entry: Entry = serde_json::from_str(&line).map_err(|e| FramesError::Manifest {
                path: path.to_path_buf(),
                line: i + 1,
                problem: format!("not a manifest JSON object: {e}"),
            })?;
            order.push(&base, path, i + 1, entry)?;
        }
    }
    Ok(())
}

fn walk_dir(
    root: &Path,
    city_component: usize,
    order: &mut OrderBuilder,
) -> Result<(), FramesError> {
    let mut files = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|source| FramesError::Read {
            path: dir.clone(),
            source,
        })?;
        for e in entries {
            let p = e
                .map_err(|source| FramesError::Read {
                    path: dir.clone(),
                    source,
                })?
                .path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let ext = ext_of(&p.to_string_lossy());
                if IMAGE_EXTS.contains(&ext.as_str()) || VIDEO_EXTS.contains(&ext.as_str()) {
                    files.push(p);
                }
            }
        }
    }
    // Sorted, so the work order does not depend on the file system's listing order.
    files.sort();
    let base: Arc<Path> = Arc::from(root);
    for (i, p) in files.into_iter().enumerate() {
        let rel = p.strip_prefix(root).unwrap_or(&p);
        let parts: Vec<String> = rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        // The last component is the file itself, never a city.
        if city_component + 1 >= parts.len() {
            return Err(FramesError::Source(format!(
                "{}: no directory at path component {city_component} to take the city from",
                p.display()
            )));
        }
        let rel_str = parts.join("/");
        let id = match rel_str.rsplit_once('.') {
            Some((stem, _)) => stem.to_string(),
            None => rel_str.clone(),
        };
        let entry = Entry {
            id: Some(id),
            path: Some(rel_str),
            city: Some(parts[city_component].clone()),
            ..Entry::default()
        };
        order.push(&base, root, i + 1, entry)?;
    }
    Ok(())
}

fn ffprobe_of(ffmpeg: &Path) -> PathBuf {
    match ffmpeg.file_name().and_then(|n| n.to_str()) {
        Some(name) if name.contains("ffmpeg") => {
            ffmpeg.with_file_name(name.replace("ffmpeg", "ffprobe"))
        }
        _ => PathBuf::from("ffprobe"),
    }
}

fn check_ffmpeg(video: &VideoOptions, origin: &Path) -> Result<(), FramesError> {
    for program in [video.ffmpeg.clone(), ffprobe_of(&video.ffmpeg)] {
        let status = Command::new(&program)
            .arg("-version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        match status {
            Ok(s) if s.success() => {}
            Ok(s) => {
                return Err(FramesError::Ffmpeg {
                    what: format!("the videos in {}", origin.display()),
                    program: program.display().to_string(),
                    problem: format!("`-version` exited with {s}"),
                })
            }
            Err(e) => {
                return Err(FramesError::Ffmpeg {
                    what: format!("the videos in {}", origin.display()),
                    program: program.display().to_string(),
                    problem: e.to_string(),
                })
            }
        }
    }
    Ok(())
}

/// `(frame count, fps)` of a video's first video stream.
fn probe(path: &Path, video: &VideoOptions) -> Result<(usize, f64), String> {
    if !path.is_file() {
        return Err(format!("video {} does not exist", path.display()));
    }
    let out = Command::new(ffprobe_of(&video.ffmpeg))
        .args(["-v", "error", "-select_streams", "v:0", "-count_packets"])
        .args([
            "-show_entries",
            "stream=nb_read_packets,r_frame_rate",
            "-of",
            "default=noprint_wrappers=1",
        ])
        .arg(path)
        .output()
        .map_err(|e| format!("running ffprobe on {}: {e}", path.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let mut count = None;
    let mut fps = None;
    for line in text.lines() {
        if let Some(v) = line.strip_prefix("nb_read_packets=") {
            count = v.trim().parse::<usize>().ok();
        } else if let Some(v) = line.strip_prefix("r_frame_rate=") {
            fps = match v.trim().split_once('/') {
                Some((a, b)) => a
                    .parse::<f64>()
                    .ok()
                    .zip(b.parse::<f64>().ok())
                    .map(|(a, b)| a / b),
                None => v.trim().parse().ok(),
            };
        }
    }
    match (out.status.success(), count, fps) {
        (true, Some(c), Some(f)) if c > 0 && f.is_finite() && f > 0.0 => Ok((c, f)),
        _ => {
            let err = String::from_utf8_lossy(&out.stderr);
            let err = err
                .lines()
                .last()
                .unwrap_or("no video stream")
                .trim()
                .to_string();
            Err(format!("unreadable video {}: {err}", path.display()))
        }
    }
}

/// Decodes and resizes one image file to `(h, w)`, CHW floats in [0, 1]. With
/// [`JpegDecoding::Exact`] these are the training code's PIL pixels ([`crate::pixels`]).
pub fn load_image(
    path: &Path,
    size: (usize, usize),
    decoding: JpegDecoding,
) -> Result<Vec<f32>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let rgb = decoding
        .decode(&bytes, usize::MAX, size)
        .map_err(|e| format!("decoding {}: {e}", path.display()))?;
    Ok(crate::pixels::model_input(&rgb, size))
}

/// Decodes the given source frames of a video (ascending indices) to `(h, w)` model input.
/// Returns one result per index: frames the stream ends before are errors.
///
/// ffmpeg decodes each frame at its own size to RGB (swscale's `bitexact` colour conversion, so
/// every CPU gets the same bytes, with full chroma interpolation); the resize to the model input is
/// then [`crate::pixels::resize_bilinear`], Pillow's, as for image files. Frames come as PPM,
/// whose header gives each frame's size (after ffmpeg's rotation of rotated phone videos).
pub fn decode_video(
    video: &Video,
    indices: &[usize],
    (h, w): (usize, usize),
    ffmpeg: &Path,
) -> Vec<Result<Vec<f32>, String>> {
    let fail = |msg: String| indices.iter().map(|_| Err(msg.clone())).collect::<Vec<_>>();
    if indices.is_empty() {
        return Vec::new();
    }
    let (first, last) = (indices[0], *indices.last().unwrap());
    let step = if indices.len() > 1 {
        indices[1] - indices[0]
    } else {
        1
    };
    let progression = step > 0 && indices.windows(2).all(|p| p[1] - p[0] == step);
    let select = if progression {
        format!("between(n\\,{first}\\,{last})*not(mod(n-{first}\\,{step}))")
    } else {
        indices
            .iter()
            .map(|i| format!("eq(n\\,{i})"))
            .collect::<Vec<_>>()
            .join("+")
    };
    let filter = format!("select='{select}'");
    let child = Command::new(ffmpeg)
        .args(["-v", "error", "-nostdin", "-i"])
        .arg(&video.path)
        .args([
            "-vf",
            &filter,
            "-fps_mode",
            "passthrough",
            "-frames:v",
            &indices.len().to_string(),
        ])
        .args(["-sws_flags", "bitexact+accurate_rnd+full_chroma_int"])
        .args(["-pix_fmt", "rgb24", "-c:v", "ppm", "-f", "image2pipe", "-"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn();
    let mut child = match child {
        Ok(c) => c,
        Err(e) => {
            return fail(format!(
                "running {} on {}: {e}",
                ffmpeg.display(),
                video.path.display()
            ))
        }
    };
    // stderr is drained on its own thread: a video that makes ffmpeg write more errors than the
    // pipe holds would otherwise block ffmpeg while this thread waits on stdout.
    let stderr_reader = child.stderr.take().map(|mut e| {
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = e.read_to_string(&mut text);
            text
        })
    });
    let mut stdout = std::io::BufReader::new(child.stdout.take().expect("piped"));
    let mut results = Vec::with_capacity(indices.len());
    let mut broken: Option<usize> = None;
    for &index in indices {
        // After a bad frame the stream position is unknown: the rest are not read.
        if let Some(first) = broken {
            results.push(Err(format!(
                "video {}: source frame {index}: not read, source frame {first} failed before it",
                video.path.display()
            )));
            continue;
        }
        match read_ppm(&mut stdout) {
            Ok(rgb) => results.push(Ok(crate::pixels::model_input(&rgb, (h, w)))),
            Err(e) => {
                broken = Some(index);
                results.push(Err(format!(
                    "video {}: source frame {index}: {e}",
                    video.path.display()
                )))
            }
        }
    }
    drop(stdout);
    let stderr = stderr_reader
        .and_then(|t| t.join().ok())
        .unwrap_or_default();
    let _ = child.wait();
    if let Some(last_err) = stderr
        .lines()
        .last()
        .filter(|_| results.iter().any(|r| r.is_err()))
    {
        for r in results.iter_mut() {
            if let Err(msg) = r {
                msg.push_str(&format!(" (ffmpeg: {})", last_err.trim()));
            }
        }
    }
    results
}

/// One binary PPM (`P6`, maxval 255) from ffmpeg's image2pipe: the header's size, then the bytes.
fn read_ppm(r: &mut impl BufRead) -> Result<image::RgbImage, String> {
    // Header: "P6", then width, height, maxval as decimal tokens, each after whitespace; one
    // whitespace byte ends it. ffmpeg writes no comments.
    let mut tokens = Vec::with_capacity(4);
    let mut token = Vec::new();
    let mut byte = [0u8; 1];
    while tokens.len() < 4 {
        match r.read(&mut byte) {
            Ok(0) if tokens.is_empty() && token.is_empty() => {
                return Err("the stream ended before this frame".into())
            }
            Ok(0) => return Err("the stream ended inside a frame header".into()),
            Ok(_) if byte[0].is_ascii_whitespace() => {
                if !token.is_empty() {
                    tokens.push(String::from_utf8_lossy(&token).into_owned());
                    token.clear();
                }
            }
            Ok(_) if token.len() < 16 => token.push(byte[0]),
            Ok(_) => return Err("ffmpeg wrote a malformed frame header".into()),
            Err(e) => return Err(format!("reading ffmpeg's output: {e}")),
        }
    }
    let number = |t: &str| t.parse::<u32>().ok().filter(|&v| v > 0);
    let (width, height) = match (tokens[0].as_str(), number(&tokens[1]), number(&tokens[2])) {
        ("P6", Some(w), Some(h)) if tokens[3] == "255" && w <= 1 << 15 && h <= 1 << 15 => (w, h),
        _ => {
            return Err(format!(
                "ffmpeg wrote an unexpected frame header {tokens:?}"
            ))
        }
    };
    let mut pixels = vec![0u8; 3 * width as usize * height as usize];
    r.read_exact(&mut pixels)
        .map_err(|_| "the stream ended inside a frame".to_string())?;
    Ok(image::RgbImage::from_raw(width, height, pixels).expect("3·w·h bytes"))
}
