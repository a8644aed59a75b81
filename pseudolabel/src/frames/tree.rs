//! A directory tree of images and videos, the city taken from a path component.

use std::path::Path;
use std::sync::Arc;

use super::order::{ext_of, Entry, OrderBuilder, IMAGE_EXTS, VIDEO_EXTS};
use super::FramesError;

/// Adds every image and video below `root`, in path order.
pub(super) fn walk_dir(
    root: &Path,
    city_component: usize,
    order: &mut OrderBuilder,
) -> Result<(), FramesError> {
    let mut files = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|source| FramesError::Read {
            path: dir.clone(),
            source,
        })?;
        for e in entries {
            let p = e
                .map_err(|source| FramesError::Read {
                    path: dir.clone(),
                    source,
                })?
                .path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let ext = ext_of(&p.to_string_lossy());
                if IMAGE_EXTS.contains(&ext.as_str()) || VIDEO_EXTS.contains(&ext.as_str()) {
                    files.push(p);
                }
            }
        }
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
