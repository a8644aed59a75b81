//! Frame sources → the deterministic work order → decoded, resized tensors.
//!
//! The work order is the manifest order with each video expanded to its sampled source frames
//! (`video#frame_index`); it is what makes chunks, resumption and sharding reproducible.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;

use anyd_regions::columns::{self, ColumnMap, MANIFEST_COLUMNS};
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
    /// A JSONL or CSV manifest (by extension); paths relative to the manifest's directory. JSONL
    /// keys are exactly `path`, `city`, `lat`, …; CSV headers may also use the aliases of
    /// [`MANIFEST_COLUMNS`] (`latitude`, `lng`, `speed_kmh`, …) or `--columns` names.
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
    /// Frames in the video's first video stream (ffprobe's packet count).
    pub frames: usize,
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
    #[serde(default, deserialize_with = "seconds_or_time")]
    timestamp: Option<f64>,
    fps: Option<f64>,
}

/// A timestamp: unix seconds, or (as text) any time [`anyd_regions::ingest::parse_time`] reads.
fn seconds_or_time<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        Seconds(f64),
        Text(String),
    }
    match Option::<Raw>::deserialize(d)? {
        None => Ok(None),
        Some(Raw::Seconds(t)) => Ok(Some(t)),
        Some(Raw::Text(s)) if s.trim().is_empty() => Ok(None),
        Some(Raw::Text(s)) => anyd_regions::ingest::parse_time(&s)
            .map(Some)
            .ok_or_else(|| {
                serde::de::Error::custom(format!(
                    "timestamp {s:?} is neither unix seconds nor an ISO 8601 time with an offset"
                ))
            }),
    }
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
///
/// `columns` names columns of CSV manifests explicitly (`--columns`); JSONL is not affected.
pub fn work_order(
    sources: &[Source],
    video: &VideoOptions,
    columns: &ColumnMap,
) -> Result<Vec<WorkItem>, FramesError> {
    let mut order = OrderBuilder {
        video,
        out: Vec::new(),
        checked_ffmpeg: false,
        strings: std::collections::HashSet::new(),
    };
    for source in sources {
        match source {
            Source::Manifest(path) => read_manifest(path, &mut order, columns)?,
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
                    frames: count,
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

fn read_manifest(
    path: &Path,
    order: &mut OrderBuilder,
    columns: &ColumnMap,
) -> Result<(), FramesError> {
    let base: Arc<Path> = Arc::from(path.parent().unwrap_or(Path::new(".")));
    let file = std::fs::File::open(path).map_err(|source| FramesError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    if ext_of(&path.to_string_lossy()) == "csv" {
        read_csv_manifest(file, path, &base, order, columns)?;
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

/// A CSV manifest: the header's columns are found by alias or `columns` ([`MANIFEST_COLUMNS`]),
/// and speeds in other units (`speed_mph`, `speed_kmh`, …) converted to m/s.
fn read_csv_manifest(
    file: std::fs::File,
    path: &Path,
    base: &Arc<Path>,
    order: &mut OrderBuilder,
    columns: &ColumnMap,
) -> Result<(), FramesError> {
    let error = |line: usize, problem: String| FramesError::Manifest {
        path: path.to_path_buf(),
        line,
        problem,
    };
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(file);
    let header = reader
        .headers()
        .map_err(|e| error(1, e.to_string()))?
        .clone();
    let names: Vec<&str> = header.iter().collect();
    let found = columns::resolve(&MANIFEST_COLUMNS, &names, columns)
        .and_then(|found| found.require(&["path", "city"]).map(|()| found))
        .map_err(|e| error(1, e.to_string()))?;
    // Each found column under its field's name, the others under none (so they are ignored).
    let mut canonical = vec![""; names.len()];
    for field in MANIFEST_COLUMNS.fields {
        if let Some(i) = found.index(field.key) {
            canonical[i] = field.key;
        }
    }
    reader.set_headers(csv::StringRecord::from(canonical));
    let speed_scale = found.get("speed").map_or(1.0, |f| f.scale);
    for (i, row) in reader.deserialize::<Entry>().enumerate() {
        let mut entry = row.map_err(|e| error(i + 2, e.to_string()))?;
        if let Some(Series::One(v)) = entry.speed.as_mut() {
            *v *= speed_scale;
        }
        order.push(base, path, i + 2, entry)?;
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
        .arg(crate::video::video_arg(path))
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

#[cfg(test)]
mod csv_manifest_tests {
    use super::*;

    fn items(name: &str, text: &str, columns: &str) -> Result<Vec<WorkItem>, FramesError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let columns = match columns {
            "" => ColumnMap::default(),
            spec => ColumnMap::parse(spec, &MANIFEST_COLUMNS).unwrap(),
        };
        work_order(
            &[Source::Manifest(path)],
            &VideoOptions::default(),
            &columns,
        )
    }

    #[test]
    fn latitude_lng_speed_mph_are_read_and_converted_to_m_s() {
        let text = "\u{feff}Path,City,latitude,lng,speed_mph,capture_time\n\
                    a.jpg,MIA,25.77,-80.19,30,2018-05-09T20:13:56+02:00\n\
                    b.jpg,PIT,,,,\n";
        let got = items("m.csv", text, "").unwrap();
        assert_eq!(got.len(), 2);
        let a = &got[0];
        assert_eq!((a.source.as_str(), &*a.city), ("a.jpg", "MIA"));
        assert_eq!((a.lat, a.lon), (Some(25.77), Some(-80.19)));
        assert!((a.speed.unwrap() - 13.4112).abs() < 1e-9, "{:?}", a.speed);
        assert_eq!(a.timestamp, Some(1_525_889_636.0));
        assert_eq!(
            (got[1].lat, got[1].speed, got[1].timestamp),
            (None, None, None)
        );
        // km/h and plain m/s.
        let got = items("k.csv", "path,city,speed_kmh\na.jpg,MIA,36\n", "").unwrap();
        assert!((got[0].speed.unwrap() - 10.0).abs() < 1e-9);
        let got = items("s.csv", "path,city,speed\na.jpg,MIA,36\n", "").unwrap();
        assert_eq!(got[0].speed, Some(36.0));
    }

    #[test]
    fn csv_manifest_columns_flag_and_header_errors() {
        let text = "file_name,town,y,x,v\na.jpg,MIA,25.77,-80.19,72\n";
        let got = items("m.csv", text, "city=town,lat=y,lon=x,speed_kmh=v").unwrap();
        assert_eq!(
            (&*got[0].city, got[0].lat, got[0].lon),
            ("MIA", Some(25.77), Some(-80.19))
        );
        assert!((got[0].speed.unwrap() - 20.0).abs() < 1e-9);
        let err = items("m.csv", text, "").unwrap_err().to_string();
        assert!(
            err.ends_with("m.csv:1: no city column (columns: \"file_name\", \"town\", \"y\", \"x\", \"v\"); name it with --columns city=<column>"),
            "{err}"
        );
        let err = items("m.csv", "path,city,lat,latitude\n", "")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("\"lat\" and \"latitude\" both look like the latitude"),
            "{err}"
        );
        let err = items("m.csv", text, "city=Stadt").unwrap_err().to_string();
        assert!(
            err.contains("--columns city=Stadt: no column \"Stadt\""),
            "{err}"
        );
    }

    #[test]
    fn jsonl_keys_are_not_aliased() {
        let text = "{\"path\": \"a.jpg\", \"city\": \"MIA\", \"latitude\": 25.77, \"lat\": 1.5, \"speed_mph\": 30}\n";
        let got = items("m.jsonl", text, "").unwrap();
        assert_eq!((got[0].lat, got[0].speed), (Some(1.5), None));
    }
}
