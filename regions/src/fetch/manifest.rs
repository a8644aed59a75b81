//! The city directory on disk: `fetch.json` ([`FetchManifest`]), the page files it lists, and
//! what a resumed run takes from them.
//!
//! The page files are the truth: on resume every valid page from page 0 on is taken, up to the
//! first gap, and the manifest is rebuilt from them.

use std::collections::VecDeque;
use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::page::{page_points, parse_page};
use super::tiles::format_extent;
use super::{FetchConfig, FetchError, FetchEvent, Tile};
use crate::map::Extent;
use anyd_io::{is_atomic_temp, write_atomic};

/// Name of the manifest in each city's output directory.
pub const FETCH_MANIFEST_FILE: &str = "fetch.json";
/// Schema tag of [`FetchManifest`].
pub const FETCH_MANIFEST_SCHEMA: &str = "anyd.fetch/1";

/// The manifest `OUT/<CITY>/fetch.json`: what was asked for and which pages are on disk.
///
/// Rewritten atomically after every page, so it is always a consistent summary of the page files;
/// the page files themselves remain the truth on resume.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FetchManifest {
    /// Always [`FETCH_MANIFEST_SCHEMA`].
    pub schema: String,
    /// City code, also the directory name.
    pub city: String,
    /// The bbox asked for.
    pub bbox: Extent,
    /// Tile side used to plan the tiles.
    pub tile_size_deg: f64,
    /// Page size that decides when a tile is done.
    pub page_size: usize,
    /// API root the pages came from.
    pub base_url: String,
    /// One entry per planned tile, in plan order.
    pub tiles: Vec<TileRecord>,
    /// All tiles complete.
    pub complete: bool,
}

/// A tile of [`FetchManifest`] and its pages so far.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TileRecord {
    /// The planned tile.
    #[serde(flatten)]
    pub tile: Tile,
    /// Pages on disk, in page order, from page 0 without gaps.
    pub pages: Vec<PageRecord>,
    /// The last page held fewer than `page_size` points.
    pub complete: bool,
}

/// One page file of a tile.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PageRecord {
    /// Page number, from 0.
    pub page: u32,
    /// File name in the city directory.
    pub file: String,
    /// Track points in the page.
    pub points: usize,
}

impl FetchManifest {
    /// Reads a manifest and checks its schema tag.
    ///
    /// ```
    /// let err = anyd_regions::FetchManifest::read("/nonexistent/fetch.json".as_ref()).unwrap_err();
    /// assert!(err.to_string().contains("/nonexistent/fetch.json"));
    /// ```
    pub fn read(path: &Path) -> Result<FetchManifest, FetchError> {
        let bytes = fs::read(path).map_err(|source| FetchError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let manifest: FetchManifest =
            serde_json::from_slice(&bytes).map_err(|e| FetchError::Manifest {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?;
        if manifest.schema != FETCH_MANIFEST_SCHEMA {
            return Err(FetchError::Manifest {
                path: path.to_path_buf(),
                reason: format!(
                    "schema {:?}, expected {FETCH_MANIFEST_SCHEMA:?}",
                    manifest.schema
                ),
            });
        }
        Ok(manifest)
    }

    /// Total points in all pages on disk.
    pub fn points(&self) -> usize {
        self.tiles
            .iter()
            .flat_map(|t| &t.pages)
            .map(|p| p.points)
            .sum()
    }

    /// The manifest of a fetch about to start: its tiles planned, no page on disk yet.
    pub(super) fn planned(
        city: &str,
        bbox: &Extent,
        config: &FetchConfig,
        tiles: &[Tile],
    ) -> FetchManifest {
        FetchManifest {
            schema: FETCH_MANIFEST_SCHEMA.to_string(),
            city: city.to_string(),
            bbox: *bbox,
            tile_size_deg: config.tile_size_deg,
            page_size: config.page_size,
            base_url: config.base_url.clone(),
            tiles: tiles
                .iter()
                .map(|tile| TileRecord {
                    tile: tile.clone(),
                    pages: Vec::new(),
                    complete: false,
                })
                .collect(),
            complete: false,
        }
    }

    /// Records the next page of tile `tile`; a page with fewer than `page_size` points completes
    /// the tile. Returns whether it did.
    pub(super) fn add_page(&mut self, tile: usize, page: u32, points: usize) -> bool {
        let record = &mut self.tiles[tile];
        record.pages.push(PageRecord {
            page,
            file: record.tile.page_file(page),
            points,
        });
        record.complete = points < self.page_size;
        record.complete
    }

    /// Takes every valid page already in `dir`, tile by tile from page 0 up to the first missing
    /// or unusable one, reporting each. Returns the tiles still to fetch, each with the first
    /// page to request.
    pub(super) fn take_pages_on_disk(
        &mut self,
        dir: &Path,
        mut report: impl FnMut(FetchEvent),
    ) -> VecDeque<(Tile, u32)> {
        let mut pending = VecDeque::new();
        for index in 0..self.tiles.len() {
            let mut page = 0u32;
            loop {
                let path = dir.join(self.tiles[index].tile.page_file(page));
                let Ok(body) = fs::read(&path) else { break };
                let Ok(points) = parse_page(&body).map(|gpx| page_points(&gpx)) else {
                    break;
                };
                if points > self.page_size {
                    break;
                }
                let complete = self.add_page(index, page, points);
                report(FetchEvent::PageCached {
                    tile: index,
                    page,
                    points,
                });
                if complete {
                    report(FetchEvent::TileComplete { tile: index });
                    break;
                }
                page += 1;
            }
            if !self.tiles[index].complete {
                pending.push_back((self.tiles[index].tile.clone(), page));
            }
        }
        pending
    }

    /// Refuses to resume into a directory fetched with another bbox, tiling or page size: its
    /// pages would be mixed with the new ones under the same names.
    pub(super) fn check_same_request(
        &self,
        earlier: &FetchManifest,
        path: &Path,
    ) -> Result<(), FetchError> {
        let differs = |what: String| FetchError::Manifest {
            path: path.to_path_buf(),
            reason: format!(
                "an earlier fetch here used {what}; use another output directory or remove this one"
            ),
        };
        if earlier.city != self.city {
            return Err(differs(format!("city {}", earlier.city)));
        }
        if earlier.bbox != self.bbox {
            return Err(differs(format!("bbox {}", format_extent(&earlier.bbox))));
        }
        if earlier.tile_size_deg != self.tile_size_deg {
            return Err(differs(format!("tile size {}°", earlier.tile_size_deg)));
        }
        if earlier.page_size != self.page_size {
            return Err(differs(format!("page size {}", earlier.page_size)));
        }
        let earlier_tiles: Vec<&Tile> = earlier.tiles.iter().map(|t| &t.tile).collect();
        let tiles: Vec<&Tile> = self.tiles.iter().map(|t| &t.tile).collect();
        if earlier_tiles != tiles {
            return Err(differs("another tile plan".to_string()));
        }
        Ok(())
    }

    /// Writes the manifest atomically as pretty JSON with a trailing newline.
    pub(super) async fn write(&self, path: &Path) -> Result<(), FetchError> {
        let mut json = serde_json::to_vec_pretty(self).expect("manifest serialises");
        json.push(b'\n');
        write_file(path.to_path_buf(), json).await
    }
}

/// Removes the temp files of a killed run: never renamed, so never part of the output.
pub(super) fn remove_partial_files(dir: &Path) -> Result<(), FetchError> {
    let io_err = |source| FetchError::Io {
        path: dir.to_path_buf(),
        source,
    };
    for entry in fs::read_dir(dir).map_err(io_err)? {
        let entry = entry.map_err(io_err)?;
        let name = entry.file_name();
        if is_atomic_temp(&name.to_string_lossy()) {
            let path = entry.path();
            fs::remove_file(&path).map_err(|source| FetchError::Io { path, source })?;
        }
    }
    Ok(())
}

/// Writes a file of the city directory (a page or the manifest) atomically, off the async
/// threads.
pub(super) async fn write_file(path: PathBuf, bytes: Vec<u8>) -> Result<(), FetchError> {
    tokio::task::spawn_blocking(move || {
        write_atomic(&path, &bytes).map_err(|source| FetchError::Io { path, source })
    })
    .await
    .unwrap_or_else(|e| panic!("file writer panicked: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Replacing whole files without a temp left behind is `write_atomic`'s own test; here: a
    /// resumed run removes the temps a killed one left and keeps the whole pages.
    #[test]
    fn partial_files_of_a_killed_run_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        write_atomic(&dir.path().join("tile-0-page-0.gpx"), b"page").unwrap();
        // Temps of a killed write, under the old fixed name and under today's random one.
        for temp in [".tile-0-page-1.gpx.part", ".tile-0-page-1.gpx.Ab12Cd.part"] {
            fs::write(dir.path().join(temp), b"half").unwrap();
        }
        remove_partial_files(dir.path()).unwrap();
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names, ["tile-0-page-0.gpx"]);
    }
}
