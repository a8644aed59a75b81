//! Public GPS traces from the OpenStreetMap API 0.6 `trackpoints` endpoint, resumable.
//!
//! `GET /api/0.6/trackpoints?bbox=left,bottom,right,top&page=N` returns one GPX 1.0 document of at
//! most 5000 points. The rules this client follows (OSM API usage policy and the endpoint's
//! limits):
//!
//! * a request's bbox may cover at most 0.25 square degrees, so larger boxes are split into
//!   [tiles](plan_tiles);
//! * pages start at 0; a tile is done when a page holds fewer points than the page size;
//! * every request names anyd and its version in its `User-Agent`;
//! * at most [`FetchConfig::max_in_flight`] requests (2) at a time, spaced to
//!   [`FetchConfig::requests_per_second`];
//! * 429, 5xx, timeouts, broken connections and truncated or malformed bodies are retried with
//!   bounded exponential backoff, honouring `Retry-After`; any other 4xx stops the fetch.
//!
//! Output, read by `anyd regions build`:
//!
//! ```text
//! OUT/<CITY>/tile-<i>-page-<n>.gpx   each page exactly as the API returned it
//! OUT/<CITY>/fetch.json              FetchManifest: bbox, tiles, pages, points, complete flags
//! ```
//!
//! Every file is written atomically ([`anyd_io::write_atomic`]), so a killed fetch
//! leaves only whole pages behind and the next run requests just the pages that are missing.
//!
//! The API returns two kinds of points, and pages keep both: identifiable and trackable traces
//! come as one `<trk>` per trace, a `<trkseg>` per recorded segment, points with `<time>`;
//! anonymous points come last, in one `<trk><trkseg>` sorted by position, without `<time>`.
//! [`parse_page`] reads a page back into [`gpx::Gpx`].
//!
//! [`fetch`] follows the data: [`config`](FetchConfig) → `tiles` (bbox → request tiles) →
//! `manifest` (what is already on disk) → `driver` (workers) → `page` (one page: request,
//! validate) → `client` (HTTP, retries, rate limit) → back to `manifest` (record, rewrite).

mod client;
mod config;
mod driver;
mod errors;
mod manifest;
mod page;
mod progress;
mod tiles;

use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

pub use client::{MAX_BODY_BYTES, MAX_RETRY_AFTER};
pub use config::{default_user_agent, FetchConfig, OSM_API};
pub use errors::{FetchError, PageError};
pub use manifest::{
    FetchManifest, PageRecord, TileRecord, FETCH_MANIFEST_FILE, FETCH_MANIFEST_SCHEMA,
};
pub use page::{page_points, parse_page, MAX_PAGE_POINTS};
pub use progress::{FetchEvent, FetchProgress};
pub use tiles::{check_bbox, parse_bbox, plan_tiles, Tile, MAX_REQUEST_AREA_DEG2};

use crate::map::Extent;
use manifest::remove_partial_files;
use progress::Progress;

/// The outcome of a [`fetch`] that finished.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FetchReport {
    pub city: String,
    /// `OUT/<CITY>`.
    pub dir: PathBuf,
    pub tiles: usize,
    /// Pages downloaded by this run.
    pub pages_fetched: usize,
    /// Pages found on disk from an earlier run.
    pub pages_cached: usize,
    /// Track points in all pages on disk.
    pub points: usize,
    /// Failed attempts that were retried.
    pub retries: u32,
}

/// Downloads all trackpoints of `bbox` into `out_dir/<city>/`, resuming from what is there.
///
/// Pages already on disk and valid are not requested again; a tile whose last page on disk holds
/// fewer than `config.page_size` points is done. An existing `fetch.json` for another bbox, tile
/// size or page size is an error rather than a silent mix. When a page fails for good, the
/// fetches in progress finish their current page, the manifest records everything on disk, and
/// the error is returned; running again continues from there.
///
/// ```no_run
/// # async fn run() -> Result<(), anyd_regions::FetchError> {
/// use anyd_regions::{fetch, parse_bbox, FetchConfig};
/// let bbox = parse_bbox("-80.32,25.65,-80.05,25.86")?;
/// let report = fetch(&FetchConfig::default(), "MIA", &bbox, "traces".as_ref(), |p| {
///     eprintln!("{}/{} tiles, {} points", p.tiles_complete, p.tiles_total, p.points_done)
/// })
/// .await?;
/// println!("{} points in {}", report.points, report.dir.display());
/// # Ok(()) }
/// ```
pub async fn fetch(
    config: &FetchConfig,
    city: &str,
    bbox: &Extent,
    out_dir: &Path,
    progress: impl FnMut(&FetchProgress),
) -> Result<FetchReport, FetchError> {
    config.validate()?;
    check_city(city)?;
    let tiles = plan_tiles(bbox, config.tile_size_deg)?;
    let dir = out_dir.join(city);
    fs::create_dir_all(&dir).map_err(|source| FetchError::Io {
        path: dir.clone(),
        source,
    })?;
    remove_partial_files(&dir)?;

    let manifest_path = dir.join(FETCH_MANIFEST_FILE);
    let mut manifest = FetchManifest::planned(city, bbox, config, &tiles);
    if manifest_path.exists() {
        manifest.check_same_request(&FetchManifest::read(&manifest_path)?, &manifest_path)?;
    }
    let mut progress = Progress::new(tiles.len(), progress);
    let pending = manifest.take_pages_on_disk(&dir, |event| progress.report(event));
    manifest.complete = pending.is_empty();
    manifest.write(&manifest_path).await?;

    driver::download_pending(
        config,
        &dir,
        pending,
        &mut manifest,
        &manifest_path,
        &mut progress,
    )
    .await?;
    manifest.complete = manifest.tiles.iter().all(|t| t.complete);
    manifest.write(&manifest_path).await?;
    Ok(FetchReport {
        city: city.to_string(),
        dir,
        tiles: tiles.len(),
        pages_fetched: progress.pages_fetched,
        pages_cached: progress.pages_cached,
        points: manifest.points(),
        retries: progress.retries,
    })
}

/// The city code names the output directory, so it must be a plain, short file name.
fn check_city(city: &str) -> Result<(), FetchError> {
    let ok = !city.is_empty()
        && city.len() <= 64
        && city
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(FetchError::City(city.to_string()))
    }
}
