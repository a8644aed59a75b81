//! Video decoding: one ffmpeg process per video streams its sampled frames as planar YUV 4:2:0
//! (Y4M), and its reader thread turns each into the model input as it arrives.
//!
//! Why one process per video and not one per batch: ffmpeg's `select` filter counts frames from
//! the start of the stream, so a process started for each batch decoded the clip from its first
//! frame again every time (0.44× ffmpeg's own speed on 720p dash-cam clips). [`VideoStreams`]
//! keeps each video's process open across batches and chunks, and its reader thread keeps ffmpeg
//! decoding while earlier frames are run through the ensemble.
//!
//! Why YUV and not RGB: ffmpeg's decoder makes YUV planes; converting each full-size frame to RGB
//! (bit-exact swscale, as anyd did before) cost ffmpeg about 15 % more time than decoding, and
//! the RGB was then shrunk to a few thousand pixels. Now ffmpeg converts nothing (`-pix_fmt
//! yuv420p`, or `yuvj420p` for a full-range video, is what H.264 and HEVC decoders make): the
//! reader resizes the three planes to the model input with Pillow's bilinear and converts only
//! those pixels ([`crate::pixels::Yuv420`]), as the training code's video reader does. Y4M's
//! stream header gives the frames' size (after ffmpeg's rotation of rotated phone videos) and
//! range.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{sync_channel, Receiver, RecvError};
use std::sync::{Arc, Mutex};

use crate::frames::{sample_indices, video_arg, Video, VideoColour, VideoOptions};
use crate::pixels::Yuv420;

/// Frames a stream's reader holds ahead of the batch that asks for them (as model input: 46 KB
/// each at 80×48), so ffmpeg keeps decoding while the frames before are run through the ensemble.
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
///     fps: 25.0, frames: 250, colour: Default::default(), lat: None, lon: None, speed: None,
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
    launcher: Launcher,
}

impl VideoStreams {
    /// Decoders that sample videos as `options` says. Their ffmpeg processes and reader threads
    /// run at the priority of the thread that calls this (see [`Launcher`]).
    pub fn new(options: &VideoOptions) -> Self {
        VideoStreams {
            ffmpeg: options.ffmpeg.clone(),
            sample_rate: options.sample_rate,
            open: Mutex::new(Vec::new()),
            launcher: Launcher::new(),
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
                .position(|s| s.key == key && s.size == size)
                .map(|i| open.remove(i))
        };
        let mut out = Vec::with_capacity(indices.len());
        for &index in indices {
            if !stream.as_mut().is_some_and(|s| s.skip_to(index)) {
                stream = Some(self.open_at(key, video, index, size));
            }
            let s = stream.as_mut().expect("opened");
            out.push(s.next(index, video));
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
    fn open_at(&self, key: usize, video: &Video, index: usize, size: (usize, usize)) -> Stream {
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
            size,
            Some(&self.launcher),
        )
    }
}

/// Starts the ffmpeg processes and their reader threads from one thread made with the
/// [`VideoStreams`], so they run at the job's priority, not at the decode threads' lower one
/// (`job::decode::DECODE_NICENESS`; Linux's nice value is per thread, and a process or thread
/// inherits its creator's). Video is decoded at the speed of ffmpeg, and an ffmpeg 10 nice steps
/// down got about half the CPU it needs whenever other programs were busy (a full-size decode
/// of two real clips under another job's load: 27.6 s at +10, 15.7 s at 0).
struct Launcher {
    /// Tasks for the launcher's thread, which ends when this is dropped; `None` when that thread
    /// could not be started, and then tasks run on the caller's thread.
    tasks: Option<std::sync::mpsc::Sender<Task>>,
}

type Task = Box<dyn FnOnce() + Send>;

impl Launcher {
    fn new() -> Launcher {
        let (tx, rx) = std::sync::mpsc::channel::<Task>();
        let started = std::thread::Builder::new()
            .name("anyd-video-launch".into())
            .spawn(move || {
                for task in rx {
                    task();
                }
            });
        Launcher {
            tasks: started.ok().map(|_| tx),
        }
    }

    /// Runs `task` on the launcher's thread and returns what it returns.
    fn run<T: Send + 'static>(&self, task: impl FnOnce() -> T + Send + 'static) -> T {
        let (done_tx, done_rx) = sync_channel(1);
        let task: Task = Box::new(move || {
            let _ = done_tx.send(task());
        });
        let unsent = match &self.tasks {
            Some(tasks) => tasks.send(task).err().map(|e| e.0),
            None => Some(task),
        };
        if let Some(task) = unsent {
            task(); // no launcher thread: here, at this thread's priority
        }
        done_rx.recv().expect("a task sends its result")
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
    let mut stream = Stream::open(0, video, indices.to_vec(), None, ffmpeg, size, None);
    indices.iter().map(|&i| stream.next(i, video)).collect()
}

/// One ffmpeg process and the frames it has still to deliver, as model input of `size`.
struct Stream {
    key: usize,
    size: (usize, usize),
    /// Source frame indices still to come, in order.
    plan: VecDeque<usize>,
    frames: Option<Receiver<Result<Vec<f32>, String>>>,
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
    /// Starts ffmpeg for the frames of `plan` that one selection covers, and its reader thread,
    /// through `launcher` when there is one (else on this thread).
    fn open(
        key: usize,
        video: &Video,
        plan: Vec<usize>,
        step: Option<f64>,
        ffmpeg: &Path,
        size: (usize, usize),
        launcher: Option<&Launcher>,
    ) -> Self {
        let (select, covered) = selection(&plan, step);
        let plan: VecDeque<usize> = plan.into_iter().take(covered).collect();
        let mut command = Command::new(ffmpeg);
        command
            .args(["-v", "error", "-nostdin", "-i"])
            .arg(video_arg(&video.path))
            .args(["-vf", &format!("select='{select}'")])
            .args(["-fps_mode", "passthrough"])
            .args(["-frames:v", &covered.to_string()])
            .args(ffmpeg_output_args(video.colour))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let colour = video.colour;
        let launch = move || launch(command, covered, colour, size);
        let started = match launcher {
            Some(l) => l.run(launch),
            None => launch(),
        };
        let mut stream = Stream {
            key,
            size,
            plan,
            frames: None,
            child: None,
            failed: None,
        };
        match started {
            Ok((child, frames)) => {
                stream.child = Some(child);
                match frames {
                    Ok(rx) => stream.frames = Some(rx),
                    Err(e) => stream.failed = Some((None, e)),
                }
            }
            Err(e) => {
                let why = format!(
                    "running {} on {}: {e}",
                    ffmpeg.display(),
                    video.path.display()
                );
                stream.failed = Some((None, why));
            }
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
    fn next(&mut self, index: usize, video: &Video) -> Result<Vec<f32>, String> {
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

    fn receive(&mut self) -> Result<Vec<f32>, String> {
        match self.frames.as_ref().map(|rx| rx.recv()) {
            Some(Ok(frame)) => frame,
            Some(Err(RecvError)) | None => Err("the stream ended before this frame".into()),
        }
    }
}

/// The frames a reader thread delivers: each one's model input, or why the stream stopped.
type Frames = Receiver<Result<Vec<f32>, String>>;

/// Starts `command` (ffmpeg writing `count` frames as Y4M) and the thread that reads them, turning
/// each into the model input of `size` as it arrives. Returns the process and the frames' channel
/// (or why the reader did not start); an error when ffmpeg did not start.
fn launch(
    mut command: Command,
    count: usize,
    colour: VideoColour,
    size: (usize, usize),
) -> std::io::Result<(Child, Result<Frames, String>)> {
    let mut child = command.spawn()?;
    // stderr is drained on its own thread: a video that makes ffmpeg write more errors than the
    // pipe holds would otherwise block ffmpeg while the reader waits on stdout.
    let stderr = child.stderr.take().map(|mut e| {
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = e.read_to_string(&mut text);
            text
        })
    });
    let stdout = child.stdout.take().expect("piped");
    let (tx, rx) = sync_channel(READ_AHEAD);
    let reader = std::thread::Builder::new()
        .name("anyd-video-read".into())
        .spawn(move || {
            let mut r = BufReader::with_capacity(1 << 16, stdout);
            let mut y4m = Y4mReader::default();
            for _ in 0..count {
                match y4m
                    .next(&mut r, colour)
                    .map(|frame| frame.model_input(size))
                {
                    Ok(pixels) => {
                        if tx.send(Ok(pixels)).is_err() {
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
    let frames = reader
        .map(|_| rx)
        .map_err(|e| format!("starting a video reader thread: {e}"));
    Ok((child, frames))
}

/// ffmpeg's output options: the frames as Y4M, in the decoder's own 4:2:0 YUV (`yuvj420p` for a
/// full-range video, so its range is not converted). Only other formats (4:2:2, 4:4:4, 10-bit)
/// are converted, with swscale's `bitexact` flags, so every CPU gets the same bytes. The training
/// code's video reader (`anyd_train.video_frames`) asks for the same.
fn ffmpeg_output_args(colour: VideoColour) -> [&'static str; 7] {
    let format = if colour.full_range_format {
        "yuvj420p"
    } else {
        "yuv420p"
    };
    [
        "-sws_flags",
        "bitexact+accurate_rnd+full_chroma_int",
        "-pix_fmt",
        format,
        "-f",
        "yuv4mpegpipe",
        "-",
    ]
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

/// Reads ffmpeg's `yuv4mpegpipe` output: the stream header once (`YUV4MPEG2 W… H… C420… …`),
/// then each frame (`FRAME`, a line, then its Y, U and V planes) into one reused buffer.
#[derive(Default)]
struct Y4mReader {
    /// The frames' size and range, once the header is read.
    format: Option<((usize, usize), bool)>,
    frame: Vec<u8>,
    line: Vec<u8>,
}

/// Longest header line read (ffmpeg's are under 100 bytes).
const MAX_Y4M_LINE: u64 = 1024;

impl Y4mReader {
    fn next<'a>(
        &'a mut self,
        r: &mut impl BufRead,
        colour: VideoColour,
    ) -> Result<Yuv420<'a>, String> {
        let ((width, height), full_range) = match self.format {
            Some(f) => f,
            None => {
                if !self.read_line(r)? {
                    return Err("the stream ended before this frame".into());
                }
                let f = parse_y4m_header(&self.line)?;
                let (cw, ch) = Yuv420::chroma_size(f.0 .0, f.0 .1);
                self.frame = vec![0; f.0 .0 * f.0 .1 + 2 * cw * ch];
                self.format = Some(f);
                f
            }
        };
        if !self.read_line(r)? {
            return Err("the stream ended before this frame".into());
        }
        if !self.line.starts_with(b"FRAME") {
            return Err("ffmpeg wrote a malformed frame header".into());
        }
        r.read_exact(&mut self.frame)
            .map_err(|_| "the stream ended inside a frame".to_string())?;
        Ok(
            Yuv420::from_planes(&self.frame, (width, height), full_range, colour.matrix)
                .expect("the buffer holds the three planes"),
        )
    }

    /// One line (without its newline) into `self.line`: false at the end of the stream.
    fn read_line(&mut self, r: &mut impl BufRead) -> Result<bool, String> {
        self.line.clear();
        let n = r
            .take(MAX_Y4M_LINE)
            .read_until(b'\n', &mut self.line)
            .map_err(|e| format!("reading ffmpeg's output: {e}"))?;
        if n == 0 {
            return Ok(false);
        }
        if self.line.pop() != Some(b'\n') {
            return Err(if (n as u64) < MAX_Y4M_LINE {
                "the stream ended inside a frame header".into()
            } else {
                "ffmpeg wrote a malformed frame header".into()
            });
        }
        Ok(true)
    }
}

/// The frame size and range (true: full) of a Y4M stream header, which must be 8-bit 4:2:0.
fn parse_y4m_header(line: &[u8]) -> Result<((usize, usize), bool), String> {
    let text = String::from_utf8_lossy(line);
    let mut tokens = text.split(' ');
    if tokens.next() != Some("YUV4MPEG2") {
        return Err(format!("ffmpeg wrote an unexpected stream header {text:?}"));
    }
    let (mut width, mut height, mut full_range) = (None, None, false);
    let side = |v: &str| v.parse::<usize>().ok().filter(|&v| v > 0 && v <= 1 << 15);
    for t in tokens {
        match t.split_at(t.len().min(1)) {
            ("W", v) => width = side(v),
            ("H", v) => height = side(v),
            ("C", v) if !matches!(v, "420" | "420jpeg" | "420mpeg2" | "420paldv") => {
                return Err(format!(
                    "ffmpeg wrote {v} frames, not 8-bit 4:2:0 ({text:?})"
                ))
            }
            ("X", "COLORRANGE=FULL") => full_range = true,
            _ => {}
        }
    }
    match (width, height) {
        (Some(w), Some(h)) => Ok(((w, h), full_range)),
        _ => Err(format!("ffmpeg wrote an unexpected stream header {text:?}")),
    }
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
    fn y4m_headers() {
        let h = |s: &str| parse_y4m_header(s.as_bytes());
        assert_eq!(
            h("YUV4MPEG2 W1280 H720 F25:1 Ip A1:1 C420mpeg2 XYSCSS=420MPEG2"),
            Ok(((1280, 720), false))
        );
        assert_eq!(
            h("YUV4MPEG2 W63 H47 F10:1 Ip A1:1 C420jpeg XYSCSS=420JPEG XCOLORRANGE=FULL"),
            Ok(((63, 47), true))
        );
        // No C: 4:2:0 (the format's default).
        assert_eq!(h("YUV4MPEG2 W8 H6 F25:1"), Ok(((8, 6), false)));
        assert!(h("YUV4MPEG2 W8 H6 C444").unwrap_err().contains("444"));
        assert!(h("YUV4MPEG2 W8 H6 C420p10").unwrap_err().contains("420p10"));
        assert!(h("YUV4MPEG2 W0 H6").is_err());
        assert!(h("P6 8 6 255").is_err());
    }

    #[test]
    fn y4m_frames_and_their_ends() {
        let colour = VideoColour::default();
        let mut stream =
            b"YUV4MPEG2 W2 H2 F25:1 C420jpeg\nFRAME\n\x10\x10\x10\x10\x80\x80FRAME\n\xeb".to_vec();
        let mut r = std::io::Cursor::new(std::mem::take(&mut stream));
        let mut y4m = Y4mReader::default();
        let first = y4m.next(&mut r, colour).unwrap();
        assert_eq!(first.to_rgb((1, 1)), [0, 0, 0]);
        assert_eq!(
            y4m.next(&mut r, colour).unwrap_err(),
            "the stream ended inside a frame"
        );
        let mut empty = std::io::Cursor::new(Vec::new());
        assert_eq!(
            Y4mReader::default().next(&mut empty, colour).unwrap_err(),
            "the stream ended before this frame"
        );
    }

    /// The nice value of process or thread `id` (Linux's `/proc/ID/stat`, field 19).
    #[cfg(target_os = "linux")]
    fn nice_of(id: u32) -> i32 {
        let stat = std::fs::read_to_string(format!("/proc/{id}/stat")).unwrap();
        let after_name = &stat[stat.rfind(')').unwrap() + 2..];
        after_name.split(' ').nth(16).unwrap().parse().unwrap()
    }

    /// ffmpeg and the reader run at the priority of whoever made the streams, even when a
    /// decode thread (10 nice steps down) opens them.
    #[cfg(target_os = "linux")]
    #[test]
    fn ffmpeg_runs_at_the_priority_of_the_streams_owner() {
        let this_thread = || {
            // SAFETY: gettid takes no arguments and returns this thread's id.
            (unsafe { libc::syscall(libc::SYS_gettid) }) as u32
        };
        let owner = nice_of(this_thread());
        let video = Arc::new(Video {
            id: "PIT-0".into(),
            path: Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/videos/PIT-0.mp4"),
            source: "PIT-0.mp4".into(),
            fps: 10.0,
            frames: 50,
            colour: VideoColour::default(),
            lat: None,
            lon: None,
            speed: None,
        });
        let streams = VideoStreams::new(&VideoOptions::default());
        std::thread::scope(|scope| {
            scope
                .spawn(|| {
                    let tid = this_thread();
                    // SAFETY: setpriority takes plain integers and acts on this thread only.
                    unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, (owner + 10).min(19)) };
                    assert_eq!(nice_of(tid), (owner + 10).min(19));
                    let got = streams.read(&video, &[0], (48, 80));
                    assert!(got[0].is_ok(), "{:?}", got[0]);
                })
                .join()
                .unwrap()
        });
        let open = streams.open.lock().unwrap();
        let ffmpeg = open[0]
            .child
            .as_ref()
            .expect("still open for frames 5, 10, …");
        assert_eq!(nice_of(ffmpeg.id()), owner, "ffmpeg's nice value");
    }
}
