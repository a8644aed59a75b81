//! ffmpeg and ffprobe: checked once before a manifest's first video, and each video probed for its
//! frame count and rate.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use super::{FramesError, VideoOptions};

fn ffprobe_of(ffmpeg: &Path) -> PathBuf {
    match ffmpeg.file_name().and_then(|n| n.to_str()) {
        Some(name) if name.contains("ffmpeg") => {
            ffmpeg.with_file_name(name.replace("ffmpeg", "ffprobe"))
        }
        _ => PathBuf::from("ffprobe"),
    }
}

pub(super) fn check_ffmpeg(video: &VideoOptions, origin: &Path) -> Result<(), FramesError> {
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
pub(super) fn probe(path: &Path, video: &VideoOptions) -> Result<(usize, f64), String> {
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
