//! Entries → work items: one item per image, one per sampled frame of a video.

use std::path::Path;
use std::sync::Arc;

use serde::Deserialize;

use super::probe::{check_ffmpeg, probe, Probe};
use super::{FrameKind, FramesError, Video, VideoOptions, WorkItem};

/// One manifest line (JSONL object or CSV row).
#[derive(Debug, Clone, Default, Deserialize)]
pub(super) struct Entry {
    pub(super) id: Option<String>,
    pub(super) video: Option<String>,
    pub(super) path: Option<String>,
    pub(super) city: Option<String>,
    #[serde(default, deserialize_with = "scalar_or_list")]
    pub(super) lat: Option<Series>,
    #[serde(default, deserialize_with = "scalar_or_list")]
    pub(super) lon: Option<Series>,
    #[serde(default, deserialize_with = "scalar_or_list")]
    pub(super) speed: Option<Series>,
    pub(super) command: Option<String>,
    #[serde(default, deserialize_with = "seconds_or_time")]
    pub(super) timestamp: Option<f64>,
    pub(super) fps: Option<f64>,
}

/// What an unusable manifest line still says about itself, for its `failed.jsonl` record.
#[derive(Debug, Clone, Default)]
pub(super) struct Found {
    pub(super) id: Option<String>,
    pub(super) path: Option<String>,
    pub(super) city: Option<String>,
}

impl Found {
    /// What a parsed entry that cannot be used gives (built only on that path: the good lines,
    /// millions of them, copy nothing).
    fn of(e: &Entry, path: Option<&str>) -> Found {
        Found {
            id: e.id.clone().or_else(|| e.video.clone()),
            path: path.map(str::to_string),
            city: e.city.clone(),
        }
    }

    /// The text fields of a JSON line that is not a valid entry (none when it is not an object).
    pub(super) fn in_json(line: &str) -> Found {
        let v: serde_json::Value = serde_json::from_str(line).unwrap_or_default();
        let text = |key: &str| v.get(key).and_then(|s| s.as_str()).map(str::to_string);
        Found {
            id: text("id").or_else(|| text("video")),
            path: text("path"),
            city: text("city"),
        }
    }

    /// The non-empty cells of a CSV row under the entry's field names (`headers`).
    pub(super) fn in_csv(row: &csv::ByteRecord, headers: &csv::StringRecord) -> Found {
        let cell = |key: &str| {
            let i = headers.iter().position(|h| h == key)?;
            let text = String::from_utf8_lossy(row.get(i)?).into_owned();
            (!text.is_empty()).then_some(text)
        };
        Found {
            id: cell("id").or_else(|| cell("video")),
            path: cell("path"),
            city: cell("city"),
        }
    }
}

/// A timestamp: unix seconds, or (as text) any time [`anyd_io::parse_time`] reads.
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
        Some(Raw::Text(s)) => anyd_io::parse_time(&s).map(Some).ok_or_else(|| {
            serde::de::Error::custom(format!(
                "timestamp {s:?} is neither unix seconds nor an ISO 8601 time with an offset"
            ))
        }),
    }
}

/// A per-frame value, or a per-source-frame array for videos.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Series {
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

pub(super) const IMAGE_EXTS: [&str; 3] = ["jpg", "jpeg", "png"];
pub(super) const VIDEO_EXTS: [&str; 3] = ["mp4", "mkv", "webm"];

pub(super) fn ext_of(path: &str) -> String {
    Path::new(path)
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase()
}

/// The work order as it is read: entries in, items out ([`OrderBuilder::finish`]).
pub(super) struct OrderBuilder<'a> {
    video: &'a VideoOptions,
    /// Images and failed lines; each video's frames go in at its place when it has been probed.
    out: Vec<WorkItem>,
    /// Videos waiting for their probe, in manifest order.
    videos: Vec<PendingVideo>,
    checked_ffmpeg: bool,
    /// One shared copy of each city and command string.
    strings: std::collections::HashSet<Arc<str>>,
}

/// What probing a video gives: its frame count, fps (the manifest's, when it has one) and colour,
/// or why it cannot be used.
type Probed = Result<Probe, String>;

/// A video entry whose frames are known once ffprobe has counted them.
struct PendingVideo {
    /// Where its frames go: before the item that is `at` in `out` (images and failures only).
    at: usize,
    id: String,
    /// The path as written in the source.
    path: String,
    full: std::path::PathBuf,
    city: Arc<str>,
    command: Option<Arc<str>>,
    entry: Entry,
}

/// How many ffprobe processes run at once. Each spends most of its time starting and reading the
/// file, not computing, so more than the cores; few enough not to flood a disk.
fn probe_threads(videos: usize) -> usize {
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    (2 * cores).clamp(1, 16).min(videos.max(1))
}

impl<'a> OrderBuilder<'a> {
    pub(super) fn new(video: &'a VideoOptions) -> Self {
        OrderBuilder {
            video,
            out: Vec::new(),
            videos: Vec::new(),
            checked_ffmpeg: false,
            strings: std::collections::HashSet::new(),
        }
    }

    /// The work order: the videos probed side by side ([`probe_threads`] at once; one at a
    /// time, a pool of thousands of short clips spent minutes in ffprobe before its first frame),
    /// their frames put in at their places, and every item numbered in order.
    pub(super) fn finish(self) -> Vec<WorkItem> {
        let OrderBuilder {
            video: options,
            out: rest,
            videos,
            ..
        } = self;
        let next = std::sync::atomic::AtomicUsize::new(0);
        let mut probed: Vec<(usize, Probed)> = std::thread::scope(|scope| {
            let workers: Vec<_> = (0..probe_threads(videos.len()))
                .map(|_| {
                    scope.spawn(|| {
                        let mut done = Vec::new();
                        loop {
                            let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            let Some(v) = videos.get(i) else { break done };
                            let result = probe(&v.full, options).and_then(|p| {
                                let fps = v.entry.fps.unwrap_or(p.fps);
                                check_sampling(p.frames, fps, options.sample_rate)
                                    .map(|()| Probe { fps, ..p })
                            });
                            done.push((i, result));
                        }
                    })
                })
                .collect();
            workers
                .into_iter()
                .flat_map(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                .collect()
        });
        probed.sort_unstable_by_key(|(i, _)| *i);
        let mut out = Vec::with_capacity(rest.len());
        let mut rest = rest.into_iter();
        let mut taken = 0usize;
        for (v, (_, result)) in videos.into_iter().zip(probed) {
            out.extend(rest.by_ref().take(v.at - taken));
            taken = v.at;
            push_video(&mut out, v, result, options);
        }
        out.extend(rest);
        for (seq, item) in out.iter_mut().enumerate() {
            item.seq = seq;
        }
        out
    }
}

/// A probed video's items: one per sampled frame, or one broken item when it cannot be read.
fn push_video(out: &mut Vec<WorkItem>, v: PendingVideo, probed: Probed, options: &VideoOptions) {
    let PendingVideo {
        id,
        path,
        full,
        city,
        command,
        entry: e,
        ..
    } = v;
    let Probe {
        frames: count,
        fps,
        colour,
    } = match probed {
        Ok(p) => p,
        Err(reason) => {
            out.push(broken_item(id, path, city, reason));
            return;
        }
    };
    let series = |s: Option<Series>| match s {
        Some(Series::Many(v)) => Some(v),
        _ => None,
    };
    let v = Arc::new(Video {
        id: id.clone(),
        path: full,
        source: path.clone(),
        fps,
        frames: count,
        colour,
        lat: series(e.lat),
        lon: series(e.lon),
        speed: series(e.speed),
    });
    for index in sample_indices(count, fps, options.sample_rate) {
        let at =
            |s: &Option<Vec<Option<f64>>>| s.as_ref().and_then(|v| v.get(index).copied().flatten());
        out.push(WorkItem {
            seq: 0, // numbered by `finish`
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

/// An item that fails with `reason` when it is decoded (so in its place in the work order).
fn broken_item(id: String, source: String, city: Arc<str>, reason: String) -> WorkItem {
    WorkItem {
        seq: 0, // numbered by `finish`
        id,
        source,
        city,
        lat: None,
        lon: None,
        speed: None,
        command: None,
        timestamp: None,
        kind: FrameKind::Broken { reason },
    }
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

    /// A manifest line that gives no frame: one failed item, so the job goes on and
    /// `failed.jsonl` says which line and why. `id`, `source` and `city` are what the line gives,
    /// else its place (`manifest.jsonl:7`) and no city.
    pub(super) fn push_unusable(
        &mut self,
        origin: &Path,
        line: usize,
        found: Found,
        problem: String,
    ) {
        let place = format!("{}:{line}", origin.display());
        let source = found.path.unwrap_or_else(|| place.clone());
        let city = self.shared(found.city.as_deref().unwrap_or(""));
        let id = found.id.unwrap_or_else(|| source.clone());
        self.push_broken(
            id,
            source,
            city,
            format!("manifest line {place}: {problem}"),
        );
    }

    /// One item that fails with `reason` when it is decoded (so in its place in the work order).
    fn push_broken(&mut self, id: String, source: String, city: Arc<str>, reason: String) {
        self.out.push(broken_item(id, source, city, reason));
    }

    /// Adds one manifest entry (line `line` of `origin`; paths relative to `dir`). A line that
    /// names no usable frame becomes a failed item ([`Self::push_unusable`]).
    pub(super) fn push(
        &mut self,
        dir: &Arc<Path>,
        origin: &Path,
        line: usize,
        mut e: Entry,
    ) -> Result<(), FramesError> {
        let Some(path) = e.path.take() else {
            self.push_unusable(origin, line, Found::of(&e, None), "has no `path`".into());
            return Ok(());
        };
        let city = match e.city.as_deref() {
            Some(c) if !c.is_empty() => self.shared(c),
            _ => {
                let problem = format!("{path}: has no `city`");
                self.push_unusable(origin, line, Found::of(&e, Some(&path)), problem);
                return Ok(());
            }
        };
        let command = e.command.as_deref().map(|c| self.shared(c));
        let ext = ext_of(&path);
        let is_video = e.video.is_some() || VIDEO_EXTS.contains(&ext.as_str());
        if !is_video && !IMAGE_EXTS.contains(&ext.as_str()) {
            let problem =
                format!("{path}: unsupported file type (images: JPEG/PNG, videos: MP4/MKV/WebM)");
            self.push_unusable(origin, line, Found::of(&e, Some(&path)), problem);
            return Ok(());
        }
        if !is_video {
            let one = |s: &Option<Series>| match s {
                Some(Series::One(v)) => Some(*v),
                _ => None,
            };
            self.out.push(WorkItem {
                seq: 0, // numbered by `finish`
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
        let id = e
            .video
            .take()
            .or(e.id.take())
            .unwrap_or_else(|| path.clone());
        // Probed with the others in `finish`; its frames go in here.
        self.videos.push(PendingVideo {
            at: self.out.len(),
            id,
            path,
            full,
            city,
            command,
            entry: e,
        });
        Ok(())
    }
}

/// The most frames one video may give the work order: bounds its memory (a few hundred bytes per
/// frame) whatever a file's header claims. A million is 5.8 days of video sampled at 2/s.
pub const MAX_FRAMES_PER_VIDEO: usize = 1_000_000;

/// Why a video's sampling cannot be planned, if it cannot: a frame rate that is not a positive
/// number (from the manifest's `fps` or the file), or more frames than [`MAX_FRAMES_PER_VIDEO`].
fn check_sampling(count: usize, fps: f64, rate: f64) -> Result<(), String> {
    if !(fps.is_finite() && fps > 0.0) {
        return Err(format!("fps {fps} is not a positive number"));
    }
    let frames = match sampling_step(fps, rate) {
        None => count as f64,
        Some(step) => (count as f64 / step).ceil(),
    };
    if frames > MAX_FRAMES_PER_VIDEO as f64 {
        return Err(format!(
            "sampling {count} frames of {fps} fps at {rate}/s gives {frames} frames, more than \
             the {MAX_FRAMES_PER_VIDEO} one video may give; lower --sample-rate or split the video"
        ));
    }
    Ok(())
}

/// The source frames between two samples, or `None` when sampling at `rate` is at least as fast
/// as the video's `fps` and so takes every frame. (Looping over the sample times instead would
/// take count/step steps: 10¹² for fps 1e-9.)
fn sampling_step(fps: f64, rate: f64) -> Option<f64> {
    let step = fps / rate;
    (step > 1.0).then_some(step)
}

/// Source frame indices sampled at `rate` frames/s from a `fps` video of `count` frames: the frame
/// nearest each multiple of `1/rate` seconds (0, 5, 10, … for 10 fps at 2/s).
///
/// ```
/// use anyd_pseudolabel::sample_indices;
/// assert_eq!(sample_indices(12, 10.0, 2.0), vec![0, 5, 10]);
/// // 25 fps at 10 frames/s: 0 s, 0.1 s, 0.2 s → frames 0, 2 (2.5 floored), 5.
/// assert_eq!(sample_indices(6, 25.0, 10.0), vec![0, 2, 5]);
/// ```
pub fn sample_indices(count: usize, fps: f64, rate: f64) -> Vec<usize> {
    if count == 0 || !fps.is_finite() || !rate.is_finite() || fps <= 0.0 || rate <= 0.0 {
        return Vec::new();
    }
    let Some(step) = sampling_step(fps, rate) else {
        return (0..count).collect();
    };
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn entry(json: serde_json::Value) -> Entry {
        serde_json::from_value(json).unwrap()
    }

    /// Videos probed side by side land where their lines are, numbered with everything else,
    /// with the frames probing each on its own gives.
    #[test]
    fn videos_probed_together_keep_their_places() {
        let video = VideoOptions::default();
        let data: Arc<Path> =
            Arc::from(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/videos"));
        let origin = Path::new("manifest.jsonl");
        let lines = [
            serde_json::json!({"path": "a.jpg", "city": "MIA"}),
            serde_json::json!({"path": "MIA-0.mp4", "city": "MIA"}),
            serde_json::json!({"path": "b.jpg", "city": "MIA"}),
            serde_json::json!({"path": "missing.mp4", "city": "PIT"}),
            serde_json::json!({"path": "PIT-0.mp4", "city": "PIT"}),
            serde_json::json!({"path": "SGP-0.mp4", "city": "SGP"}),
            serde_json::json!({"path": "c.jpg", "city": "SGP"}),
        ];
        let mut order = OrderBuilder::new(&video);
        for (i, line) in lines.iter().enumerate() {
            if let Err(e) = order.push(&data, origin, i + 1, entry(line.clone())) {
                eprintln!("skipped: {e}"); // no ffmpeg here (scripts/setup.sh installs it)
                return;
            }
        }
        let out = order.finish();
        assert!(out.iter().enumerate().all(|(i, item)| item.seq == i));
        // Each line's items, by the source they name, in manifest order.
        let mut blocks: Vec<(String, usize)> = Vec::new();
        for item in &out {
            let line = item.source.split('#').next().unwrap().to_string();
            match blocks.last_mut() {
                Some((l, n)) if *l == line => *n += 1,
                _ => blocks.push((line, 1)),
            }
        }
        let names: Vec<&str> = blocks.iter().map(|(l, _)| l.as_str()).collect();
        assert_eq!(
            names,
            [
                "a.jpg",
                "MIA-0.mp4",
                "b.jpg",
                "missing.mp4",
                "PIT-0.mp4",
                "SGP-0.mp4",
                "c.jpg"
            ]
        );
        for (name, n) in &blocks {
            let want = match name.strip_suffix(".mp4") {
                Some("missing") => 1,
                Some(_) => {
                    let p = probe(&data.join(name), &video).unwrap();
                    sample_indices(p.frames, p.fps, video.sample_rate).len()
                }
                None => 1,
            };
            assert_eq!(*n, want, "{name}");
        }
        let missing = out.iter().find(|i| i.source == "missing.mp4").unwrap();
        assert!(
            matches!(&missing.kind, FrameKind::Broken { reason } if reason.contains("does not exist"))
        );
    }
}
