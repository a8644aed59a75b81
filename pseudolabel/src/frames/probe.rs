//! ffmpeg and ffprobe: checked once before a manifest's first video, and each video probed for its
//! frame count and rate.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use super::{FramesError, VideoColour, VideoOptions};
use crate::pixels::YuvMatrix;

/// A path ffmpeg and ffprobe read as a file, never as an option or a protocol (`-x.mp4`, `http:…`).
pub(crate) fn video_arg(path: &Path) -> PathBuf {
    if path.is_absolute() {
        path.to_path_buf()
    } else {
        Path::new(".").join(path)
    }
}

/// What the work order needs to know of a video: its first video stream's frame count (packets),
/// frame rate and colour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Probe {
    pub frames: usize,
    pub fps: f64,
    pub colour: VideoColour,
}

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

/// The frame count, rate and colour of a video's first video stream.
pub(super) fn probe(path: &Path, video: &VideoOptions) -> Result<Probe, String> {
    if !path.is_file() {
        return Err(format!("video {} does not exist", path.display()));
    }
    let out = Command::new(ffprobe_of(&video.ffmpeg))
        .args(["-v", "error", "-select_streams", "v:0", "-count_packets"])
        .args([
            "-show_entries",
            "stream=nb_read_packets,r_frame_rate,pix_fmt,color_space",
            "-of",
            "default=noprint_wrappers=1",
        ])
        .arg(video_arg(path))
        .output()
        .map_err(|e| format!("running ffprobe on {}: {e}", path.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let mut count = None;
    let mut fps = None;
    let mut colour = VideoColour::default();
    for line in text.lines() {
        if let Some(v) = line.strip_prefix("pix_fmt=") {
            colour.full_range_format = v.trim().starts_with("yuvj");
        } else if let Some(v) = line.strip_prefix("color_space=") {
            colour.matrix = YuvMatrix::from_ffprobe(v);
        } else if let Some(v) = line.strip_prefix("nb_read_packets=") {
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
        (true, Some(frames), Some(fps)) if frames > 0 && fps.is_finite() && fps > 0.0 => {
            Ok(Probe {
                frames,
                fps,
                colour,
            })
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn video_paths_never_read_as_options() {
        assert_eq!(video_arg(Path::new("-y.mp4")), Path::new("./-y.mp4"));
        assert_eq!(video_arg(Path::new("/v/-y.mp4")), Path::new("/v/-y.mp4"));
    }
}
