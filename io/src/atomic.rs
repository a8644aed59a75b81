//! The one atomic file write of the workspace: a reader (or a resumed run) sees the old file or
//! the new one, never a part of it.
//!
//! The bytes go to a temporary file in the target's directory (so the final rename never crosses
//! a file system), which is fsynced, renamed over the target, and then the directory is fsynced
//! so the rename itself survives a power cut. The temporary file is opened with `O_EXCL` under a
//! random name (`.{name}.XXXXXX.part`), so a symlink planted at a guessable name is never
//! followed, and two writers of the same target never share a temporary file.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use tempfile::NamedTempFile;

/// The buffer between the writer and the temporary file (lines of JSON are small).
const BUFFER_BYTES: usize = 1 << 16;

/// Whether `name` is a temporary file left by a killed [`write_atomic`] or [`AtomicFile`]: it
/// was never renamed, so it never became part of any output and can be removed.
///
/// ```
/// use anyd_io::is_atomic_temp;
/// assert!(is_atomic_temp(".regions.json.x1Yz9a.part"));
/// assert!(!is_atomic_temp("regions.json"));
/// ```
pub fn is_atomic_temp(name: &str) -> bool {
    name.starts_with('.') && name.ends_with(".part")
}

/// Writes `bytes` to `path` atomically: temporary file, fsync, rename, fsync of the directory.
/// On an error the temporary file is removed and `path` is as it was.
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// let path = dir.path().join("fetch.json");
/// anyd_io::write_atomic(&path, b"{}\n").unwrap();
/// assert_eq!(std::fs::read(&path).unwrap(), b"{}\n");
/// ```
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut file = AtomicFile::create(path)?;
    file.write_all(bytes)?;
    file.commit()
}

/// A file written through a temporary name and put in place by [`commit`](Self::commit);
/// dropped without a commit, it removes its temporary file and leaves the target untouched.
/// Writes are buffered.
///
/// ```
/// use std::io::Write;
/// let dir = tempfile::tempdir().unwrap();
/// let path = dir.path().join("labels.jsonl");
/// let mut out = anyd_io::AtomicFile::create(&path).unwrap();
/// writeln!(out, "{{\"seq\":0}}").unwrap();
/// assert!(!path.exists(), "nothing is visible before the commit");
/// out.commit().unwrap();
/// assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\"seq\":0}\n");
/// ```
#[derive(Debug)]
pub struct AtomicFile {
    path: PathBuf,
    out: BufWriter<NamedTempFile>,
}

impl AtomicFile {
    /// Opens a new temporary file next to `path`; nothing is visible at `path` until
    /// [`commit`](Self::commit).
    pub fn create(path: &Path) -> io::Result<AtomicFile> {
        let name = path.file_name().ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("{} does not name a file", path.display()),
            )
        })?;
        let mut builder = tempfile::Builder::new();
        let prefix = format!(".{}.", name.to_string_lossy());
        builder.prefix(&prefix).suffix(".part");
        // Same mode as `File::create` (0o666 less the umask), not tempfile's private 0o600:
        // the committed file is an ordinary output.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            builder.permissions(std::fs::Permissions::from_mode(0o666));
        }
        let temp = builder.tempfile_in(directory_of(path))?;
        Ok(AtomicFile {
            path: path.to_path_buf(),
            out: BufWriter::with_capacity(BUFFER_BYTES, temp),
        })
    }

    /// The target path, where the file appears on [`commit`](Self::commit).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The temporary file being written.
    pub fn temp_path(&self) -> &Path {
        self.out.get_ref().path()
    }

    /// Flushes, fsyncs, renames the temporary file over the target and fsyncs the directory.
    /// On an error the temporary file is removed and the target is as it was.
    pub fn commit(self) -> io::Result<()> {
        let AtomicFile { path, out } = self;
        let temp = out.into_inner().map_err(io::IntoInnerError::into_error)?;
        temp.as_file().sync_all()?;
        temp.persist(&path).map_err(|e| e.error)?;
        File::open(directory_of(&path))?.sync_all()
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.out.write(buf)
    }

    fn write_all(&mut self, buf: &[u8]) -> io::Result<()> {
        self.out.write_all(buf)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

/// The directory a relative bare name (`regions.json`) lives in is `.`, not the empty path.
fn directory_of(path: &Path) -> &Path {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn no_temp_file_is_left_after_a_commit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.json");
        write_atomic(&path, b"old").unwrap();
        write_atomic(&path, b"new").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"new");
        assert_eq!(names(dir.path()), ["out.json"]);
    }

    #[test]
    fn a_dropped_file_removes_its_temp_and_leaves_the_target() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.json");
        fs::write(&path, b"old").unwrap();
        let mut file = AtomicFile::create(&path).unwrap();
        file.write_all(&[b'x'; 3 * BUFFER_BYTES]).unwrap();
        let temp = file.temp_path().to_path_buf();
        assert!(temp.exists());
        let temp_name = temp.file_name().unwrap().to_string_lossy().into_owned();
        assert!(temp_name.starts_with(".out.json.") && is_atomic_temp(&temp_name));
        drop(file);
        assert!(!temp.exists());
        assert_eq!(fs::read(&path).unwrap(), b"old");
        assert_eq!(names(dir.path()), ["out.json"]);
    }

    #[cfg(unix)]
    #[test]
    fn a_planted_symlink_is_never_written_through() {
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim");
        fs::write(&victim, b"precious").unwrap();
        // The names a predictable writer would use: `.out.json.part`, `.out.json.tmp-{pid}`,
        // `out.json.tmp`.
        let path = dir.path().join("out.json");
        for planted in [
            ".out.json.part".to_string(),
            format!(".out.json.tmp-{}", std::process::id()),
            "out.json.tmp".to_string(),
        ] {
            std::os::unix::fs::symlink(&victim, dir.path().join(planted)).unwrap();
        }
        write_atomic(&path, b"new").unwrap();
        let mut file = AtomicFile::create(&path).unwrap();
        file.write_all(b"newer").unwrap();
        file.commit().unwrap();
        assert_eq!(fs::read(&victim).unwrap(), b"precious");
        assert_eq!(fs::read(&path).unwrap(), b"newer");
        assert!(!fs::symlink_metadata(&path)
            .unwrap()
            .file_type()
            .is_symlink());
    }

    #[cfg(unix)]
    #[test]
    fn the_committed_file_has_the_mode_of_an_ordinary_file() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let atomic = dir.path().join("atomic");
        let plain = dir.path().join("plain");
        write_atomic(&atomic, b"x").unwrap();
        fs::write(&plain, b"x").unwrap();
        let mode = |p: &Path| fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&atomic), mode(&plain));
    }

    #[test]
    fn a_bare_relative_name_is_written_in_the_current_directory() {
        assert_eq!(directory_of(Path::new("regions.json")), Path::new("."));
        assert_eq!(directory_of(Path::new("a/regions.json")), Path::new("a"));
    }
}
