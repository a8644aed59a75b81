//! A directory tree of images and videos, the city taken from a path component.

use std::path::Path;
use std::sync::Arc;

use super::order::{ext_of, Entry, OrderBuilder, IMAGE_EXTS, VIDEO_EXTS};
use super::FramesError;

/// Adds every image and video below `root`, in path order.
///
/// Symbolic links are followed (a city directory may be a link to another disk), but each
/// directory is listed once, by device and inode: a link back up the tree is skipped with a
/// warning instead of being walked until the path is too long.
pub(super) fn walk_dir(
    root: &Path,
    city_component: usize,
    order: &mut OrderBuilder,
) -> Result<(), FramesError> {
    let mut files = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    let mut listed = std::collections::HashSet::new();
    while let Some(dir) = stack.pop() {
        let meta = std::fs::metadata(&dir).map_err(|source| FramesError::Read {
            path: dir.clone(),
            source,
        })?;
        if !listed.insert(directory_key(&meta)) {
            tracing::warn!(
                "{}: skipped, a directory already listed (a symbolic link loop?)",
                dir.display()
            );
            continue;
        }
        let read_error = |source| FramesError::Read {
            path: dir.clone(),
            source,
        };
        let mut entries = std::fs::read_dir(&dir)
            .map_err(read_error)?
            .map(|e| e.map(|e| e.path()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(read_error)?;
        // Listed in name order, and walked depth first in that order: which of two paths to one
        // directory is kept does not depend on the file system's listing order.
        entries.sort();
        let mut subdirs = Vec::new();
        for p in entries {
            if p.is_dir() {
                subdirs.push(p);
            } else {
                let ext = ext_of(&p.to_string_lossy());
                if IMAGE_EXTS.contains(&ext.as_str()) || VIDEO_EXTS.contains(&ext.as_str()) {
                    files.push(p);
                }
            }
        }
        stack.extend(subdirs.into_iter().rev());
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

/// What identifies a directory however it is reached.
#[cfg(unix)]
fn directory_key(meta: &std::fs::Metadata) -> (u64, u64) {
    use std::os::unix::fs::MetadataExt;
    (meta.dev(), meta.ino())
}

/// Without inodes (not unix) no loop is detected: every directory is new.
#[cfg(not(unix))]
fn directory_key(_meta: &std::fs::Metadata) -> (u64, u64) {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    (0, NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::VideoOptions;

    #[cfg(unix)]
    #[test]
    fn a_symlink_loop_is_listed_once_and_the_walk_ends() {
        let dir = tempfile::tempdir().unwrap();
        let mia = dir.path().join("MIA");
        std::fs::create_dir_all(mia.join("day1")).unwrap();
        std::fs::write(mia.join("day1/a.png"), b"x").unwrap();
        // Two links back up the tree: walked naively, 2^40 paths before ELOOP.
        std::os::unix::fs::symlink(dir.path(), mia.join("day1/up")).unwrap();
        std::os::unix::fs::symlink(&mia, mia.join("day1/city")).unwrap();
        // A link to a directory not otherwise reached is followed.
        let other = tempfile::tempdir().unwrap();
        std::fs::write(other.path().join("b.png"), b"x").unwrap();
        std::os::unix::fs::symlink(other.path(), mia.join("linked")).unwrap();
        let video = VideoOptions::default();
        let mut order = OrderBuilder::new(&video);
        walk_dir(dir.path(), 0, &mut order).unwrap();
        let out = order.finish();
        assert!(out.iter().enumerate().all(|(i, item)| item.seq == i));
        let sources: Vec<&str> = out.iter().map(|i| i.source.as_str()).collect();
        assert_eq!(sources, ["MIA/day1/a.png", "MIA/linked/b.png"]);
    }
}
