//! Reading the chunk files back: every line of one or more run directories (the shards of a job)
//! in work order, as finalising and merging need them.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::run_dir;
use crate::write::WriteError;

/// One line of a run's chunk files.
pub(super) struct Line {
    pub(super) seq: usize,
    /// From a `.failed.jsonl` file.
    pub(super) failed: bool,
    pub(super) text: String,
    pub(super) origin: PathBuf,
}

pub(super) fn parse_line<T: for<'de> Deserialize<'de>>(line: &Line) -> Result<T, WriteError> {
    serde_json::from_str(&line.text).map_err(|e| WriteError::Parse {
        path: line.origin.clone(),
        line: 0,
        problem: format!("record {}: {e}", line.seq),
    })
}

/// The lines of one run directory's chunks, in work order (labels and failures interleaved by seq).
struct DirStream<'a> {
    dir: &'a Path,
    n_chunks: usize,
    next_chunk: usize,
    buf: VecDeque<Line>,
}

impl DirStream<'_> {
    fn fill(&mut self) -> Result<(), WriteError> {
        #[derive(Deserialize)]
        struct Seq {
            seq: usize,
        }
        while self.buf.is_empty() && self.next_chunk < self.n_chunks {
            let chunk = self.next_chunk;
            self.next_chunk += 1;
            let mut lines = Vec::new();
            for (path, failed) in [
                (run_dir::chunk_records(self.dir, chunk), false),
                (run_dir::chunk_failed(self.dir, chunk), true),
            ] {
                let text = std::fs::read_to_string(&path).map_err(|source| WriteError::Read {
                    path: path.clone(),
                    source,
                })?;
                for (i, l) in text.lines().enumerate().filter(|(_, l)| !l.is_empty()) {
                    let seq = serde_json::from_str::<Seq>(l)
                        .map_err(|e| WriteError::Parse {
                            path: path.clone(),
                            line: i + 1,
                            problem: e.to_string(),
                        })?
                        .seq;
                    lines.push(Line {
                        seq,
                        failed,
                        text: l.to_string(),
                        origin: path.clone(),
                    });
                }
            }
            // Stable: the three command records of a frame keep their order.
            lines.sort_by_key(|l| l.seq);
            self.buf.extend(lines);
        }
        Ok(())
    }
}

/// Calls `f` on every chunk line of the directories, merged in work order (shards interleave).
pub(super) fn for_each_line(
    dirs: &[PathBuf],
    n_chunks: &[usize],
    mut f: impl FnMut(Line) -> Result<(), WriteError>,
) -> Result<(), WriteError> {
    let mut streams: Vec<DirStream> = dirs
        .iter()
        .zip(n_chunks)
        .map(|(dir, &n)| DirStream {
            dir,
            n_chunks: n,
            next_chunk: 0,
            buf: Default::default(),
        })
        .collect();
    loop {
        let mut best: Option<(usize, usize)> = None;
        for (i, s) in streams.iter_mut().enumerate() {
            s.fill()?;
            if let Some(l) = s.buf.front() {
                if best.is_none_or(|(_, seq)| l.seq < seq) {
                    best = Some((i, l.seq));
                }
            }
        }
        let Some((i, _)) = best else { return Ok(()) };
        let line = streams[i].buf.pop_front().expect("peeked");
        f(line)?;
    }
}
