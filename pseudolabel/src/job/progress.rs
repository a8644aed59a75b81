//! Progress of a run: a bar on a terminal, a log line every few seconds otherwise.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::Progress;

/// Shows how far the run is (frames of the whole shard, finished chunks included).
pub(super) struct ProgressReporter {
    bar: Option<indicatif::ProgressBar>,
    log: bool,
    total: usize,
    state: Mutex<Counts>,
}

struct Counts {
    /// Frames done, those of chunks finished before this invocation included.
    done: usize,
    /// Frames that failed in this invocation.
    failed: usize,
    started: Instant,
    last_log: Instant,
    /// Frames already done when this invocation started.
    already: usize,
}

impl ProgressReporter {
    pub(super) fn new(mode: Progress, total: usize, already: usize) -> ProgressReporter {
        let terminal = std::io::stderr().is_terminal();
        let bar = (mode == Progress::Auto && terminal).then(|| {
            let bar = indicatif::ProgressBar::new(total as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} frames {per_sec} ETA {eta} {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar.set_position(already as u64);
            bar
        });
        let log = mode == Progress::Log || (mode == Progress::Auto && !terminal);
        let now = Instant::now();
        ProgressReporter {
            bar,
            log,
            total,
            state: Mutex::new(Counts {
                done: already,
                failed: 0,
                started: now,
                last_log: now,
                already,
            }),
        }
    }

    /// `frames` more are done, `failed` of them failed.
    pub(super) fn advance(&self, frames: usize, failed: usize) {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.done += frames;
        s.failed += failed;
        let ok_ratio = if s.done > s.already {
            1.0 - s.failed as f64 / (s.done - s.already) as f64
        } else {
            1.0
        };
        if let Some(bar) = &self.bar {
            bar.set_position(s.done as u64);
            bar.set_message(format!("{:.1}% decoded ok", ok_ratio * 100.0));
        } else if self.log && s.last_log.elapsed() >= Duration::from_secs(5) {
            let rate = (s.done - s.already) as f64 / s.started.elapsed().as_secs_f64().max(1e-9);
            let eta = (self.total - s.done) as f64 / rate.max(1e-9);
            tracing::info!(
                "{}/{} frames, {rate:.1} frames/s, ETA {eta:.0} s, {} failed",
                s.done,
                self.total,
                s.failed
            );
            s.last_log = Instant::now();
        }
    }

    pub(super) fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
