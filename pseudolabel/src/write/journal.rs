//! The chunk journal of a run directory (`journal.jsonl`).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use super::{io, WriteError};
use crate::schema::JournalEntry;

/// The progress journal: one JSON line per finished chunk, appended and fsynced after the chunk's
/// files are in place. A torn last line (killed mid-append) is ignored: that chunk is redone.
pub(crate) struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Opens (creating) the journal and returns the chunks it records as finished.
    pub(crate) fn open(
        path: &Path,
    ) -> Result<(Journal, BTreeMap<usize, JournalEntry>), WriteError> {
        let mut done = BTreeMap::new();
        let mut valid_len = 0u64;
        if path.exists() {
            let text = std::fs::read(path).map_err(io(path))?;
            let mut offset = 0usize;
            for line in text.split_inclusive(|b| *b == b'\n') {
                // Only complete lines count; the tail after the last newline is a torn write.
                if !line.ends_with(b"\n") {
                    break;
                }
                if let Ok(e) = serde_json::from_slice::<JournalEntry>(&line[..line.len() - 1]) {
                    done.insert(e.chunk, e);
                }
                offset += line.len();
            }
            valid_len = offset as u64;
        }
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(path)
            .map_err(io(path))?;
        // Drop a torn tail so the next append starts on a fresh line.
        file.set_len(valid_len).map_err(io(path))?;
        let mut journal = Journal {
            path: path.to_path_buf(),
            file,
        };
        use std::io::Seek;
        journal
            .file
            .seek(std::io::SeekFrom::End(0))
            .map_err(io(path))?;
        Ok((journal, done))
    }

    /// Records a finished chunk durably.
    pub(crate) fn append(&mut self, entry: &JournalEntry) -> Result<(), WriteError> {
        let mut line = serde_json::to_vec(entry).expect("journal entries serialise");
        line.push(b'\n');
        self.file.write_all(&line).map_err(io(&self.path))?;
        self.file.sync_data().map_err(io(&self.path))
    }
}
