//! Video decoding: one ffmpeg process per video streams its sampled frames, at full size, as RGB.
//!
//! Why one process per video and not one per batch: ffmpeg's `select` filter counts frames from
//! the start of the stream, so a process started for each batch decoded the clip from its first
//! frame again every time (0.44× ffmpeg's own speed on 720p dash-cam clips). [`VideoStreams`]
//! keeps each video's process open across batches and chunks, and its reader thread keeps ffmpeg
//! decoding while earlier frames are resized and run through the ensemble.
//!
//! ffmpeg decodes each frame at its own size to RGB (swscale's `bitexact` colour conversion, so
//! every CPU gets the same bytes, with full chroma interpolation); the resize to the model input is
//! then [`crate::pixels::model_input`], Pillow's, as for image files. Frames come as PPM, whose
//! header gives each frame's size (after ffmpeg's rotation of rotated phone videos).

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{sync_channel, Receiver, RecvError};
use std::sync::{Arc, Mutex};

use image::RgbImage;

use crate::frames::{sample_indices, Video, VideoOptions};

/// Decoded frames a stream's reader holds ahead of the batch that asks for them, so ffmpeg keeps
/// decoding while the frames before are resized (four 1080p frames: 25 MB).
const READ_AHEAD: usize = 4;
/// Streams kept open at once. The work order keeps a video's frames together, so at most one per
/// video being decoded is needed; more happen only around a resumed run's gaps.
const MAX_OPEN: usize = 8;
/// The most frames one process is asked for when its frames have no compact selection expression
/// (a sampling step that is no simple fraction): the expression lists each frame.
const MAX_LISTED: usize = 256;

/// The video decoders of one run: each video's ffmpeg process, kept open across batches.
///
/// ```no_run
/// use std::sync::Arc;
/// use anyd_pseudolabel::{Video, VideoOptions, VideoStreams};
/// let streams = VideoStreams::new(&VideoOptions::default());
/// let video = Arc::new(Video {
///     id: "drive".into(), path: "drive.mp4".into(), source: "drive.mp4".into(),
///     fps: 25.0, frames: 250, lat: None, lon: None, speed: None,
/// });
/// // 2 frames/s from a 25 fps clip: source frames 0, 12, 25, 37, …; the second call goes on
/// // reading the same ffmpeg process.
/// let first = streams.read(&video, &[0, 12, 25], (48, 80));
/// let next = streams.read(&video, &[37, 50], (48, 80));
/// assert_eq!((first.len(), next.len()), (3, 2));
/// ```
pub struct VideoStreams {
    ffmpeg: PathBuf,
    sample_rate: f64,
    /// Least recently used first.
    open: Mutex<Vec<Stream>>,
}

impl VideoStreams {
    /// Decoders that sample videos as `options` says.
    pub fn new(options: &VideoOptions) -> Self {
        VideoStreams {
            ffmpeg: options.ffmpeg.clone(),
            sample_rate: options.sample_rate,
            open: Mutex::new(Vec::new()),
        }
    }

    /// Source frames `indices` (ascending, from the video's work order) resized to `(h, w)` model
    /// input: one result per index. A frame the stream ends before, and every later frame of the
    /// video, is an error naming the frame.
    pub fn read(
        &self,
        video: &Arc<Video>,
        indices: &[usize],
        size: (usize, usize),
    ) -> Vec<Result<Vec<f32>, String>> {
        let key = Arc::as_ptr(video) as usize;
        let mut stream = {
            let mut open = self.open.lock().unwrap_or_else(|p| p.into_inner());
            open.iter()
                .position(|s| s.key == key)
                .map(|i| open.remove(i))
        };
        let mut out = Vec::with_capacity(indices.len());
        for &index in indices {
            if !stream.as_mut().is_some_and(|s| s.skip_to(index)) {
                stream = Some(self.open_at(key, video, index));
            }
            let s = stream.as_mut().expect("opened");
            out.push(
                s.next(index, video)
                    .map(|rgb| crate::pixels::model_input(&rgb, size)),
            );
        }
        if let Some(s) = stream.filter(|s| !s.plan.is_empty()) {
            let mut open = self.open.lock().unwrap_or_else(|p| p.into_inner());
            open.push(s);
            if open.len() > MAX_OPEN {
                open.remove(0); // its process is killed on drop
            }
        }
        out
    }

    /// A process for the video's sampled frames from `index` on (or `index` alone when the work
    /// order was made with other sampling settings).
    fn open_at(&self, key: usize, video: &Video, index: usize) -> Stream {
        let sampled = sample_indices(video.frames, video.fps, self.sample_rate);
        let from = sampled.partition_point(|&i| i < index);
        let plan = if sampled.get(from) == Some(&index) {
            sampled[from..].to_vec()
        } else {
            vec![index]
        };
        Stream::open(
            key,
            video,
            plan,
            Some(video.fps / self.sample_rate),
            &self.ffmpeg,
        )
    }
}

/// Decodes the given source frames of a video (ascending indices) to `(h, w)` model input with one
/// ffmpeg process. Returns one result per index: frames the stream ends before are errors.
pub fn decode_video(
    video: &Video,
    indices: &[usize],
    size: (usize, usize),
    ffmpeg: &Path,
) -> Vec<Result<Vec<f32>, String>> {
    if indices.is_empty() {
        return Vec::new();
    }
    let mut stream = Stream::open(0, video, indices.to_vec(), None, ffmpeg);
    indices
        .iter()
        .map(|&i| {
            stream
                .next(i, video)
                .map(|rgb| crate::pixels::model_input(&rgb, size))
        })
        .collect()
}

/// One ffmpeg process and the frames it has still to deliver.
struct Stream {
    key: usize,
    /// Source frame indices still to come, in order.
    plan: VecDeque<usize>,
    frames: Option<Receiver<Result<RgbImage, String>>>,
    child: Option<Child>,
    /// Why the stream stopped: (the frame that failed, the message), or why it never started.
    failed: Option<(Option<usize>, String)>,
}

impl Drop for Stream {
    fn drop(&mut self) {
        // A stream dropped before its end (evicted, or the run stopped) must not leave ffmpeg
        // decoding the rest of the video.
        if let Some(child) = &mut self.child {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Stream {
    fn open(key: usize, video: &Video, plan: Vec<usize>, step: Option<f64>, ffmpeg: &Path) -> Self {
        let (select, covered) = selection(&plan, step);
        let plan: VecDeque<usize> = plan.into_iter().take(covered).collect();
        let mut stream = Stream {
            key,
            plan,
            frames: None,
            child: None,
            failed: None,
        };
        let child = Command::new(ffmpeg)
            .args(["-v", "error", "-nostdin", "-i"])
            .arg(video_arg(&video.path))
            .args(["-vf", &format!("select='{select}'")])
            .args(["-fps_mode", "passthrough"])
            .args(["-frames:v", &covered.to_string()])
            .args(["-sws_flags", "bitexact+accurate_rnd+full_chroma_int"])
            .args(["-pix_fmt", "rgb24", "-c:v", "ppm", "-f", "image2pipe", "-"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn();
        let mut child = match child {
            Ok(c) => c,
            Err(e) => {
                let why = format!(
                    "running {} on {}: {e}",
                    ffmpeg.display(),
                    video.path.display()
                );
                stream.failed = Some((None, why));
                return stream;
            }
        };
        // stderr is drained on its own thread: a video that makes ffmpeg write more errors than
        // the pipe holds would otherwise block ffmpeg while the reader waits on stdout.
        let stderr = child.stderr.take().map(|mut e| {
            std::thread::spawn(move || {
                let mut text = String::new();
                let _ = e.read_to_string(&mut text);
                text
            })
        });
        let stdout = child.stdout.take().expect("piped");
        let (tx, rx) = sync_channel(READ_AHEAD);
        let count = covered;
        let reader = std::thread::Builder::new()
            .name("anyd-video-read".into())
            .spawn(move || {
                let mut r = BufReader::with_capacity(1 << 20, stdout);
                for _ in 0..count {
                    match read_ppm(&mut r) {
                        Ok(rgb) => {
                            if tx.send(Ok(rgb)).is_err() {
                                return; // the stream was dropped
                            }
                        }
                        Err(e) => {
                            // Closing the pipe first ends an ffmpeg still writing, so its stderr
                            // closes and the join returns.
                            drop(r);
                            let text = stderr.and_then(|t| t.join().ok()).unwrap_or_default();
                            let msg = match text.lines().last() {
                                Some(last) => format!("{e} (ffmpeg: {})", last.trim()),
                                None => e,
                            };
                            let _ = tx.send(Err(msg));
                            return;
                        }
                    }
                }
            });
        stream.child = Some(child);
        match reader {
            Ok(_) => stream.frames = Some(rx),
            Err(e) => stream.failed = Some((None, format!("starting a video reader thread: {e}"))),
        }
        stream
    }

    /// Moves to `index`, discarding earlier frames: false when `index` is not ahead in the plan.
    fn skip_to(&mut self, index: usize) -> bool {
        while self.plan.front().is_some_and(|&i| i < index) {
            let skipped = self.plan.pop_front().expect("non-empty");
            if self.failed.is_none() {
                if let Err(e) = self.receive() {
                    self.failed = Some((Some(skipped), e));
                }
            }
        }
        self.plan.front() == Some(&index)
    }

    /// The next frame, which must be `index` (see [`Stream::skip_to`]).
    fn next(&mut self, index: usize, video: &Video) -> Result<RgbImage, String> {
        debug_assert_eq!(self.plan.front(), Some(&index));
        self.plan.pop_front();
        let path = video.path.display();
        if let Some((first, why)) = &self.failed {
            return Err(match first {
                Some(first) => format!(
                    "video {path}: source frame {index}: not read, source frame {first} failed before it"
                ),
                None => format!("video {path}: source frame {index}: {why}"),
            });
        }
        self.receive().map_err(|e| {
            self.failed = Some((Some(index), e.clone()));
            format!("video {path}: source frame {index}: {e}")
        })
    }

    fn receive(&mut self) -> Result<RgbImage, String> {
        match self.frames.as_ref().map(|rx| rx.recv()) {
            Some(Ok(frame)) => frame,
            Some(Err(RecvError)) | None => Err("the stream ended before this frame".into()),
        }
    }
}

/// A path ffmpeg reads as a file, never as an option or a protocol (`-x.mp4`, `http:…`).
pub(crate) fn video_arg(path: &Path) -> PathBuf {
    if path.is_absolute() {
        path.to_path_buf()
    } else {
        Path::new(".").join(path)
    }
}

/// The `select` expression for the first frames of `plan` and how many it covers.
///
/// Three forms: an arithmetic progression; the frames `floor(k·step)` for a step that is a
/// fraction `p/q` (12.5 for 25 fps sampled at 2/s), checked against the plan; else a list of
/// `eq(n,i)` terms for at most [`MAX_LISTED`] frames, since ffmpeg evaluates the whole expression
/// for every decoded frame.
fn selection(plan: &[usize], step: Option<f64>) -> (String, usize) {
    let (first, last) = match plan {
        [] => return ("0".into(), 0),
        [one] => (*one, *one),
        [first, .., last] => (*first, *last),
    };
    let d = plan.get(1).map_or(1, |second| second - first);
    if d > 0 && plan.windows(2).all(|p| p[1] - p[0] == d) {
        let expr = format!("between(n\\,{first}\\,{last})*not(mod(n-{first}\\,{d}))");
        return (expr, plan.len());
    }
    if let Some((p, q)) = step.and_then(fraction) {
        // n is some floor(k·p/q) exactly when a multiple of p lies in [n·q, n·q + q).
        let picks = |n: u64| (p - (n * q) % p) % p < q;
        let mut planned = plan.iter().peekable();
        let agrees = (first as u64..=last as u64).all(|n| {
            let want = planned.peek().is_some_and(|&&i| i as u64 == n);
            if want {
                planned.next();
            }
            picks(n) == want
        });
        if agrees {
            let expr =
                format!("between(n\\,{first}\\,{last})*lt(mod({p}-mod(n*{q}\\,{p})\\,{p})\\,{q})");
            return (expr, plan.len());
        }
    }
    let listed = &plan[..plan.len().min(MAX_LISTED)];
    let expr = listed
        .iter()
        .map(|i| format!("eq(n\\,{i})"))
        .collect::<Vec<_>>()
        .join("+");
    (expr, listed.len())
}

/// `x` as a fraction `p/q` with `q ≤ 10⁵` (continued fractions), if one is within 1e-12 of it.
fn fraction(x: f64) -> Option<(u64, u64)> {
    if !x.is_finite() || x <= 0.0 || x > 1e9 {
        return None;
    }
    let (mut p0, mut q0, mut p1, mut q1) = (0u64, 1u64, 1u64, 0u64);
    let mut rest = x;
    for _ in 0..40 {
        let a = rest.floor();
        let (p2, q2) = (a as u64 * p1 + p0, a as u64 * q1 + q0);
        if q2 > 100_000 {
            return None;
        }
        if ((p2 as f64 / q2 as f64) - x).abs() <= 1e-12 * x {
            return Some((p2, q2));
        }
        (p0, q0, p1, q1) = (p1, q1, p2, q2);
        let frac = rest - a;
        if frac <= 0.0 {
            return None;
        }
        rest = 1.0 / frac;
    }
    None
}

/// One binary PPM (`P6`, maxval 255) from ffmpeg's image2pipe: the header's size, then the bytes.
fn read_ppm(r: &mut impl BufRead) -> Result<RgbImage, String> {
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
    Ok(RgbImage::from_raw(width, height, pixels).expect("3·w·h bytes"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fractions_of_common_sampling_steps() {
        assert_eq!(fraction(12.5), Some((25, 2)));
        assert_eq!(fraction(5.0), Some((5, 1)));
        assert_eq!(fraction(30000.0 / 1001.0 / 2.0), Some((15000, 1001)));
        assert_eq!(fraction(f64::NAN), None);
        assert_eq!(fraction(std::f64::consts::PI), None);
    }

    #[test]
    fn the_fraction_expression_selects_exactly_the_sampled_frames() {
        for (count, fps, rate) in [
            (1260, 25.0, 2.0),
            (900, 30000.0 / 1001.0, 2.0),
            (500, 29.97, 2.0),
            (100, 24.0, 10.0),
            (50, 5.0, 10.0),
            (3000, 59.94, 2.0),
        ] {
            let plan = sample_indices(count, fps, rate);
            for from in [0, plan.len() / 3] {
                let (expr, covered) = selection(&plan[from..], Some(fps / rate));
                assert!(expr.len() < 120, "{fps}/{rate}: {expr}");
                assert_eq!(covered, plan.len() - from, "{fps}/{rate}");
            }
        }
    }

    #[test]
    fn a_step_without_a_fraction_lists_a_bounded_window() {
        // sample_indices of an irrational step: no `p/q` reproduces it.
        let plan = sample_indices(5000, std::f64::consts::PI * 2.0, 2.0);
        let (expr, covered) = selection(&plan, Some(std::f64::consts::PI));
        assert_eq!(covered, MAX_LISTED);
        assert!(expr.starts_with("eq(n\\,0)+eq(n\\,3)+"), "{expr}");
        // A progression needs no step.
        assert_eq!(
            selection(&[5, 10, 15], None),
            ("between(n\\,5\\,15)*not(mod(n-5\\,5))".into(), 3)
        );
    }

    #[test]
    fn video_paths_never_read_as_options() {
        assert_eq!(video_arg(Path::new("-y.mp4")), Path::new("./-y.mp4"));
        assert_eq!(video_arg(Path::new("/v/-y.mp4")), Path::new("/v/-y.mp4"));
    }
}
