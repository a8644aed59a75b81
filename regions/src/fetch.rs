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
//! Every file is written atomically (temp file, fsync, rename), so a killed fetch leaves only
//! whole pages behind and the next run requests just the pages that are missing.
//!
//! The API returns two kinds of points, and pages keep both: identifiable and trackable traces
//! come as one `<trk>` per trace, a `<trkseg>` per recorded segment, points with `<time>`;
//! anonymous points come last, in one `<trk><trkseg>` sorted by position, without `<time>`.
//! [`parse_page`] reads a page back into [`gpx::Gpx`].

use std::borrow::Cow;
use std::collections::VecDeque;
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

use reqwest::StatusCode;
use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, Semaphore};
use tokio::time::Instant;

use crate::map::Extent;

/// The production OSM API.
pub const OSM_API: &str = "https://api.openstreetmap.org";
/// Points per page the trackpoints endpoint returns at most.
pub const MAX_PAGE_POINTS: usize = 5000;
/// Largest bbox area, in square degrees, the API accepts in one request.
pub const MAX_REQUEST_AREA_DEG2: f64 = 0.25;
/// Name of the manifest in each city's output directory.
pub const MANIFEST_FILE: &str = "fetch.json";
/// Schema tag of [`FetchManifest`].
pub const MANIFEST_SCHEMA: &str = "anyd.fetch/1";
/// The longest `Retry-After` honoured; a longer one is cut to this so a fetch never stalls silently.
pub const MAX_RETRY_AFTER: Duration = Duration::from_secs(15 * 60);

/// The API stores coordinates as integers of 1e-7 degrees; tiles are planned on that lattice.
const SCALE: f64 = 1e7;

/// Everything [`fetch`] needs besides the city, bbox and output directory.
///
/// ```
/// use anyd_regions::fetch::FetchConfig;
/// let config = FetchConfig::default();
/// assert_eq!(config.max_in_flight, 2);
/// assert_eq!(config.page_size, 5000);
/// assert!(config.user_agent.starts_with("anyd/"));
/// config.validate().unwrap();
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct FetchConfig {
    /// API root, without `/api/0.6` (tests point it at a local server).
    pub base_url: String,
    /// Sent with every request; the OSM usage policy asks for one naming the application.
    pub user_agent: String,
    /// Requests in flight at most (OSM asks for no more than 2).
    pub max_in_flight: usize,
    /// Requests started per second at most, retries included.
    pub requests_per_second: f64,
    /// Retries of one page after its first attempt.
    pub max_retries: u32,
    /// Backoff before the first retry; doubled for each further one.
    pub backoff_base: Duration,
    /// Longest backoff between retries (a `Retry-After` may ask for more).
    pub backoff_cap: Duration,
    /// Whole-request timeout (connect, send, read the body).
    pub timeout: Duration,
    /// Tile side in degrees; tiles are at most this wide and tall, so `tile_size_deg²` may not
    /// exceed [`MAX_REQUEST_AREA_DEG2`].
    pub tile_size_deg: f64,
    /// Points per page of the server: a page with fewer ends a tile. Only a server with another
    /// limit than OSM's 5000 (a test server) needs a different value.
    pub page_size: usize,
}

impl Default for FetchConfig {
    fn default() -> Self {
        FetchConfig {
            base_url: OSM_API.to_string(),
            user_agent: default_user_agent(),
            max_in_flight: 2,
            requests_per_second: 1.0,
            max_retries: 5,
            backoff_base: Duration::from_secs(1),
            backoff_cap: Duration::from_secs(60),
            timeout: Duration::from_secs(120),
            tile_size_deg: 0.5,
            page_size: MAX_PAGE_POINTS,
        }
    }
}

impl FetchConfig {
    /// Checks every field, naming the first bad one.
    ///
    /// ```
    /// use anyd_regions::fetch::FetchConfig;
    /// let config = FetchConfig { tile_size_deg: 0.6, ..FetchConfig::default() };
    /// assert!(config.validate().unwrap_err().to_string().contains("tile size"));
    /// ```
    pub fn validate(&self) -> Result<(), FetchError> {
        let bad = |what: &str| Err(FetchError::Config(what.to_string()));
        match reqwest::Url::parse(&self.base_url) {
            Ok(url) if matches!(url.scheme(), "http" | "https") => {}
            _ => {
                return bad(&format!(
                    "base URL {:?} is not an http(s) URL",
                    self.base_url
                ))
            }
        }
        if self.user_agent.trim().is_empty() {
            return bad("user agent is empty");
        }
        if self.max_in_flight == 0 {
            return bad("max in flight must be at least 1");
        }
        if !(self.requests_per_second.is_finite() && self.requests_per_second > 0.0) {
            return bad(&format!(
                "rate {} requests/s must be a positive number",
                self.requests_per_second
            ));
        }
        if !(self.tile_size_deg.is_finite()
            && self.tile_size_deg > 0.0
            && self.tile_size_deg * self.tile_size_deg <= MAX_REQUEST_AREA_DEG2)
        {
            return bad(&format!(
                "tile size {}° must be positive and at most 0.5° (the API's {MAX_REQUEST_AREA_DEG2} deg² per request)",
                self.tile_size_deg
            ));
        }
        if (self.tile_size_deg * SCALE).round() < 2.0 {
            return bad("tile size must span at least two steps of the API's 1e-7° precision");
        }
        if self.page_size == 0 {
            return bad("page size must be at least 1");
        }
        if self.backoff_base > self.backoff_cap {
            return bad("backoff base exceeds backoff cap");
        }
        Ok(())
    }
}

/// `anyd/<version> (+<repository>)`: who is asking, as the OSM usage policy requires.
///
/// ```
/// let ua = anyd_regions::fetch::default_user_agent();
/// assert!(ua.starts_with(&format!("anyd/{}", env!("CARGO_PKG_VERSION"))));
/// ```
pub fn default_user_agent() -> String {
    format!(
        "anyd/{} (+{})",
        env!("CARGO_PKG_VERSION"),
        env!("CARGO_PKG_REPOSITORY")
    )
}

/// Parses `west,south,east,north` in degrees (the API's `left,bottom,right,top`) and checks it.
///
/// ```
/// use anyd_regions::fetch::parse_bbox;
/// let bbox = parse_bbox("166.90,-0.56,166.98,-0.44").unwrap();
/// assert_eq!(bbox.west, 166.90);
/// assert!(parse_bbox("1,2,3").is_err());
/// assert!(parse_bbox("3,0,1,1").unwrap_err().to_string().contains("west"));
/// ```
pub fn parse_bbox(text: &str) -> Result<Extent, FetchError> {
    let bad = |reason: String| FetchError::Bbox {
        bbox: text.to_string(),
        reason,
    };
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 4 {
        return Err(bad(format!(
            "expected 4 comma-separated numbers west,south,east,north, got {}",
            parts.len()
        )));
    }
    let mut v = [0.0; 4];
    for (slot, part) in v.iter_mut().zip(&parts) {
        *slot = part
            .parse::<f64>()
            .map_err(|_| bad(format!("{part:?} is not a number")))?;
    }
    let bbox = Extent {
        west: v[0],
        south: v[1],
        east: v[2],
        north: v[3],
    };
    check_bbox(&bbox).map_err(|e| match e {
        FetchError::Bbox { reason, .. } => bad(reason),
        other => other,
    })?;
    Ok(bbox)
}

/// Checks that a bbox is finite, within WGS84 range and not empty (`west < east`, `south < north`).
///
/// ```
/// use anyd_regions::{fetch::check_bbox, map::Extent};
/// let ok = Extent { west: 10.0, south: 50.0, east: 10.5, north: 50.2 };
/// assert!(check_bbox(&ok).is_ok());
/// assert!(check_bbox(&Extent { north: 95.0, ..ok }).is_err());
/// ```
pub fn check_bbox(bbox: &Extent) -> Result<(), FetchError> {
    let bad = |reason: &str| {
        Err(FetchError::Bbox {
            bbox: format_extent(bbox),
            reason: reason.to_string(),
        })
    };
    let Extent {
        west,
        south,
        east,
        north,
    } = *bbox;
    if ![west, south, east, north].iter().all(|v| v.is_finite()) {
        return bad("coordinates must be finite numbers");
    }
    if !(-180.0..=180.0).contains(&west) || !(-180.0..=180.0).contains(&east) {
        return bad("longitudes must lie in -180..=180");
    }
    if !(-90.0..=90.0).contains(&south) || !(-90.0..=90.0).contains(&north) {
        return bad("latitudes must lie in -90..=90");
    }
    if west >= east {
        return bad(
            "west must be less than east (boxes across the antimeridian are not supported)",
        );
    }
    if south >= north {
        return bad("south must be less than north");
    }
    Ok(())
}

fn format_extent(b: &Extent) -> String {
    format!("{},{},{},{}", b.west, b.south, b.east, b.north)
}

/// One request area: a part of the fetch bbox small enough for the API.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tile {
    /// Position in [`plan_tiles`]' order (row-major from the south-west corner).
    pub index: usize,
    /// `tile-<index>`, the prefix of the tile's page files.
    pub name: String,
    /// The tile's corners, half-way between values of the API's 1e-7° lattice.
    pub bbox: Extent,
    /// `bbox` as sent in the request: `left,bottom,right,top` with 8 decimals.
    pub bbox_param: String,
}

impl Tile {
    /// File name of page `page` of this tile.
    ///
    /// ```
    /// use anyd_regions::{fetch::plan_tiles, map::Extent};
    /// let tiles = plan_tiles(&Extent { west: 0.0, south: 0.0, east: 0.1, north: 0.1 }, 0.5).unwrap();
    /// assert_eq!(tiles[0].page_file(3), "tile-0-page-3.gpx");
    /// ```
    pub fn page_file(&self, page: u32) -> String {
        format!("{}-page-{page}.gpx", self.name)
    }

    /// The request URL of page `page` below `base_url`.
    ///
    /// ```
    /// use anyd_regions::{fetch::plan_tiles, map::Extent};
    /// let tiles = plan_tiles(&Extent { west: 0.0, south: 0.0, east: 0.1, north: 0.1 }, 0.5).unwrap();
    /// assert_eq!(
    ///     tiles[0].url("https://api.openstreetmap.org/", 2),
    ///     "https://api.openstreetmap.org/api/0.6/trackpoints?bbox=-0.00000005,-0.00000005,0.10000005,0.10000005&page=2"
    /// );
    /// ```
    pub fn url(&self, base_url: &str, page: u32) -> String {
        format!(
            "{}/api/0.6/trackpoints?bbox={}&page={page}",
            base_url.trim_end_matches('/'),
            self.bbox_param
        )
    }
}

/// Splits `bbox` into tiles of at most `tile_size_deg` per side, so each request's area stays
/// within [`MAX_REQUEST_AREA_DEG2`].
///
/// The API stores points as integers of 1e-7° and selects them with an inclusive `BETWEEN` on the
/// request's corners times 1e7, computed in floating point, so a corner that is itself a lattice
/// value may land a hair on either side of it. Tiles therefore take whole columns and rows of the
/// lattice (the bbox widened outward to it) and put their edges half-way between lattice values
/// (8 decimals ending in 5): every stored point is strictly inside exactly one tile, none lost on
/// a shared edge, none returned by both neighbours. A tile spans at most `tile_size_deg × 1e7 − 1`
/// lattice values a side, so it is strictly narrower than `tile_size_deg` and its area stays
/// below the limit through the server's float arithmetic. Order is row-major from the
/// south-west; names are `tile-<index>`.
///
/// ```
/// use anyd_regions::{fetch::plan_tiles, map::Extent};
/// let tiles = plan_tiles(&Extent { west: 10.0, south: 50.0, east: 11.2, north: 50.3 }, 0.5).unwrap();
/// assert_eq!(tiles.len(), 3); // three columns, one row
/// assert_eq!(tiles[0].bbox_param, "9.99999995,49.99999995,10.39999995,50.30000005");
/// assert_eq!(tiles[1].bbox.west, 10.39999995);
/// for t in &tiles {
///     assert!((t.bbox.east - t.bbox.west) * (t.bbox.north - t.bbox.south) < 0.25);
/// }
/// ```
pub fn plan_tiles(bbox: &Extent, tile_size_deg: f64) -> Result<Vec<Tile>, FetchError> {
    check_bbox(bbox)?;
    FetchConfig {
        tile_size_deg,
        ..FetchConfig::default()
    }
    .validate()?;
    let per_tile = (tile_size_deg * SCALE).round() as i64 - 1;
    let cols = spans(
        to_lattice(bbox.west, Round::Down),
        to_lattice(bbox.east, Round::Up),
        per_tile,
    );
    let rows = spans(
        to_lattice(bbox.south, Round::Down),
        to_lattice(bbox.north, Round::Up),
        per_tile,
    );
    let mut tiles = Vec::with_capacity(cols.len() * rows.len());
    for &(south, north) in &rows {
        for &(west, east) in &cols {
            let index = tiles.len();
            // Edges in 1e-8 degrees, half a lattice step outside the tile's first and last value,
            // clamped to the globe (the API rejects corners beyond it).
            let edges = [
                (west * 10 - 5).max(-180 * E8),
                (south * 10 - 5).max(-90 * E8),
                (east * 10 + 5).min(180 * E8),
                (north * 10 + 5).min(90 * E8),
            ];
            let deg = edges.map(|e| e as f64 / E8 as f64);
            tiles.push(Tile {
                index,
                name: format!("tile-{index}"),
                bbox: Extent {
                    west: deg[0],
                    south: deg[1],
                    east: deg[2],
                    north: deg[3],
                },
                bbox_param: edges.map(e8_decimal).join(","),
            });
        }
    }
    Ok(tiles)
}

/// Units of 1e-8 degrees per degree: tile edges lie on this finer grid.
const E8: i64 = 100_000_000;

#[derive(Clone, Copy)]
enum Round {
    Down,
    Up,
}

/// Degrees to lattice units, rounding outward. A value within a rounding error of a lattice point
/// is that point: `-0.56 * 1e7` is `-5600000.000000001`, which must not widen the box.
fn to_lattice(deg: f64, round: Round) -> i64 {
    let v = deg * SCALE;
    if (v - v.round()).abs() < 1e-6 {
        return v.round() as i64;
    }
    match round {
        Round::Down => v.floor() as i64,
        Round::Up => v.ceil() as i64,
    }
}

/// Inclusive ranges covering `lo..=hi`, as few as possible with at most `side` values each, of
/// near-equal size.
fn spans(lo: i64, hi: i64, side: i64) -> Vec<(i64, i64)> {
    let count = hi - lo + 1;
    let n = (count + side - 1) / side;
    let start = |i: i64| lo + (i128::from(i) * i128::from(count) / i128::from(n)) as i64;
    (0..n).map(|i| (start(i), start(i + 1) - 1)).collect()
}

/// A value in 1e-8 degrees as the decimal sent to the API: exact, 8 decimals, no float formatting.
fn e8_decimal(v: i64) -> String {
    let sign = if v < 0 { "-" } else { "" };
    let u = v.unsigned_abs();
    format!("{sign}{}.{:08}", u / E8 as u64, u % E8 as u64)
}

/// Why a page body is not a usable trackpoints response.
#[derive(Debug, thiserror::Error)]
pub enum PageError {
    /// Not valid UTF-8 (the API always sends UTF-8).
    #[error("not UTF-8 text: {0}")]
    Encoding(#[from] std::str::Utf8Error),
    /// Not a complete GPX document: truncated, malformed XML or not GPX.
    #[error("not a complete GPX document ({bytes} bytes): {source}")]
    Gpx {
        bytes: usize,
        #[source]
        source: gpx::errors::GpxError,
    },
}

/// Parses one trackpoints page (a complete GPX document) into [`gpx::Gpx`], keeping its tracks
/// and segments as the API sent them.
///
/// The API's GPX 1.0 puts `<url>` inside `<trk>`, which GPX 1.0 allows but the `gpx` crate
/// rejects; it is read as the track's link instead.
///
/// ```
/// let page = br#"<?xml version="1.0" encoding="UTF-8"?>
/// <gpx version="1.0" creator="OpenStreetMap.org" xmlns="http://www.topografix.com/GPX/1/0">
///   <trk>
///     <name>a.gpx</name>
///     <url>https://api.openstreetmap.org/user/x/traces/1</url>
///     <trkseg>
///       <trkpt lat="-0.5464958" lon="166.9425017"><time>2018-05-09T18:13:56Z</time></trkpt>
///     </trkseg>
///   </trk>
///   <trk><trkseg><trkpt lat="-0.55" lon="166.93"/></trkseg></trk>
/// </gpx>"#;
/// let gpx = anyd_regions::fetch::parse_page(page).unwrap();
/// assert_eq!(anyd_regions::fetch::page_points(&gpx), 2);
/// assert_eq!(gpx.tracks[0].links[0].href, "https://api.openstreetmap.org/user/x/traces/1");
/// assert!(gpx.tracks[1].segments[0].points[0].time.is_none());
/// assert!(anyd_regions::fetch::parse_page(&page[..200]).is_err());
/// ```
pub fn parse_page(body: &[u8]) -> Result<gpx::Gpx, PageError> {
    let text = std::str::from_utf8(body)?;
    let text = track_urls_as_links(text);
    gpx::read(text.as_bytes()).map_err(|source| PageError::Gpx {
        bytes: body.len(),
        source,
    })
}

/// Number of track points of a page, counted across all tracks as the API's page limit counts them.
///
/// ```
/// assert_eq!(anyd_regions::fetch::page_points(&gpx::Gpx::default()), 0);
/// ```
pub fn page_points(gpx: &gpx::Gpx) -> usize {
    gpx.tracks
        .iter()
        .flat_map(|t| &t.segments)
        .map(|s| s.points.len())
        .sum()
}

/// Rewrites `<url>…</url>` inside `<trk>` as `<link href="…"/>`. An unterminated `<url>` is left
/// alone, so a truncated body still fails to parse.
fn track_urls_as_links(text: &str) -> Cow<'_, str> {
    if !text.contains("<url>") {
        return Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    let mut in_track = false;
    loop {
        let next = ["<trk>", "</trk>", "<url>"]
            .iter()
            .filter_map(|tag| rest.find(tag).map(|at| (at, *tag)))
            .min();
        let Some((at, tag)) = next else {
            out.push_str(rest);
            break;
        };
        out.push_str(&rest[..at]);
        let after = &rest[at + tag.len()..];
        match tag {
            "<url>" if in_track => match after.find("</url>") {
                Some(end) => {
                    // Element text is already escaped; only a bare quote needs escaping in an attribute.
                    let href = after[..end].trim().replace('"', "&quot;");
                    out.push_str(&format!("<link href=\"{href}\"/>"));
                    rest = &after[end + "</url>".len()..];
                    continue;
                }
                None => {
                    out.push_str(&rest[at..]);
                    break;
                }
            },
            "<trk>" => in_track = true,
            "</trk>" => in_track = false,
            _ => {}
        }
        out.push_str(tag);
        rest = after;
    }
    Cow::Owned(out)
}

/// The manifest `OUT/<CITY>/fetch.json`: what was asked for and which pages are on disk.
///
/// Rewritten atomically after every page, so it is always a consistent summary of the page files;
/// the page files themselves remain the truth on resume.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FetchManifest {
    /// Always [`MANIFEST_SCHEMA`].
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
    /// let err = anyd_regions::fetch::FetchManifest::read("/nonexistent/fetch.json".as_ref()).unwrap_err();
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
        if manifest.schema != MANIFEST_SCHEMA {
            return Err(FetchError::Manifest {
                path: path.to_path_buf(),
                reason: format!("schema {:?}, expected {MANIFEST_SCHEMA:?}", manifest.schema),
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
}

/// What happened, as reported to the progress callback of [`fetch`].
#[derive(Debug, Clone, PartialEq)]
pub enum FetchEvent {
    /// A valid page was found on disk and will not be requested.
    PageCached {
        tile: usize,
        page: u32,
        points: usize,
    },
    /// A page was downloaded, validated and written.
    PageFetched {
        tile: usize,
        page: u32,
        points: usize,
        attempts: u32,
    },
    /// A request failed in a retryable way; the next attempt follows after `delay`.
    Retrying {
        tile: usize,
        page: u32,
        attempt: u32,
        delay: Duration,
        reason: String,
    },
    /// A tile's last page is on disk.
    TileComplete { tile: usize },
}

/// An event together with running totals.
#[derive(Debug, Clone, PartialEq)]
pub struct FetchProgress {
    pub event: FetchEvent,
    pub tiles_total: usize,
    pub tiles_complete: usize,
    pub pages_done: usize,
    pub points_done: usize,
}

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

/// Everything that stops a fetch, each naming what it concerns.
#[derive(Debug, thiserror::Error)]
pub enum FetchError {
    #[error("bad bbox {bbox:?}: {reason}")]
    Bbox { bbox: String, reason: String },
    #[error("bad fetch configuration: {0}")]
    Config(String),
    #[error(
        "bad city code {0:?}: use letters, digits, '-' or '_' (it names the output directory)"
    )]
    City(String),
    #[error("building the HTTP client: {0}")]
    Client(#[source] reqwest::Error),
    /// The server refused the request for good (a 4xx other than 429).
    #[error("{tile} page {page}: GET {url}: HTTP {status}: {message}")]
    Refused {
        tile: String,
        page: u32,
        url: String,
        status: u16,
        message: String,
    },
    /// Every attempt failed in a retryable way.
    #[error("{tile} page {page}: GET {url}: gave up after {attempts} attempts; last: {last}")]
    RetriesExhausted {
        tile: String,
        page: u32,
        url: String,
        attempts: u32,
        last: String,
    },
    /// A page held more points than `page_size`: the page size does not match the server.
    #[error("{tile} page {page}: GET {url}: {points} points, more than the page size {page_size}")]
    PageTooLarge {
        tile: String,
        page: u32,
        url: String,
        points: usize,
        page_size: usize,
    },
    #[error("{}: {reason}", path.display())]
    Manifest { path: PathBuf, reason: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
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
/// # async fn run() -> Result<(), anyd_regions::fetch::FetchError> {
/// use anyd_regions::fetch::{fetch, parse_bbox, FetchConfig};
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
    mut progress: impl FnMut(&FetchProgress),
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

    let manifest_path = dir.join(MANIFEST_FILE);
    let mut manifest = FetchManifest {
        schema: MANIFEST_SCHEMA.to_string(),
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
    };
    if manifest_path.exists() {
        check_same_request(
            &FetchManifest::read(&manifest_path)?,
            &manifest,
            &manifest_path,
        )?;
    }

    let mut totals = Totals {
        tiles_total: tiles.len(),
        ..Totals::default()
    };
    let mut report_event = |totals: &Totals, event: FetchEvent| {
        progress(&FetchProgress {
            event,
            tiles_total: totals.tiles_total,
            tiles_complete: totals.tiles_complete,
            pages_done: totals.pages_done,
            points_done: totals.points_done,
        })
    };

    // The page files are the truth: take every valid page from 0 on, stop at the first gap.
    let mut pending = VecDeque::new();
    for record in &mut manifest.tiles {
        let mut page = 0u32;
        loop {
            let path = dir.join(record.tile.page_file(page));
            let Ok(body) = fs::read(&path) else { break };
            let Ok(points) = parse_page(&body).map(|gpx| page_points(&gpx)) else {
                break;
            };
            if points > config.page_size {
                break;
            }
            record.pages.push(PageRecord {
                page,
                file: record.tile.page_file(page),
                points,
            });
            totals.pages_done += 1;
            totals.points_done += points;
            totals.pages_cached += 1;
            let tile = record.tile.index;
            report_event(&totals, FetchEvent::PageCached { tile, page, points });
            if points < config.page_size {
                record.complete = true;
                totals.tiles_complete += 1;
                report_event(&totals, FetchEvent::TileComplete { tile });
                break;
            }
            page += 1;
        }
        if !record.complete {
            pending.push_back((record.tile.clone(), page));
        }
    }
    manifest.complete = pending.is_empty();
    write_manifest(&manifest_path, &manifest).await?;

    let client = reqwest::Client::builder()
        .user_agent(config.user_agent.clone())
        .timeout(config.timeout)
        .build()
        .map_err(FetchError::Client)?;
    let shared = Arc::new(Shared {
        config: config.clone(),
        client,
        dir: dir.clone(),
        queue: Mutex::new(pending),
        in_flight: Semaphore::new(config.max_in_flight),
        limiter: RateLimiter::new(config.requests_per_second),
        stop: AtomicBool::new(false),
    });
    let (tx, mut rx) = mpsc::unbounded_channel();
    let mut workers = tokio::task::JoinSet::new();
    for _ in 0..config.max_in_flight {
        let (shared, tx) = (shared.clone(), tx.clone());
        workers.spawn(async move { work(&shared, &tx).await });
    }
    drop(tx);

    // One writer for the manifest: workers report, this loop records and tells the caller.
    while let Some(event) = rx.recv().await {
        match &event {
            FetchEvent::PageFetched {
                tile, page, points, ..
            } => {
                let record = &mut manifest.tiles[*tile];
                record.pages.push(PageRecord {
                    page: *page,
                    file: record.tile.page_file(*page),
                    points: *points,
                });
                record.complete = *points < config.page_size;
                totals.pages_done += 1;
                totals.points_done += points;
                totals.pages_fetched += 1;
                write_manifest(&manifest_path, &manifest).await?;
            }
            FetchEvent::TileComplete { .. } => totals.tiles_complete += 1,
            FetchEvent::Retrying { .. } => totals.retries += 1,
            FetchEvent::PageCached { .. } => {}
        }
        report_event(&totals, event);
    }

    let mut first_error = None;
    while let Some(joined) = workers.join_next().await {
        let result = joined.unwrap_or_else(|e| panic!("fetch worker panicked: {e}"));
        if let Err(e) = result {
            first_error.get_or_insert(e);
        }
    }
    if let Some(e) = first_error {
        return Err(e);
    }
    manifest.complete = manifest.tiles.iter().all(|t| t.complete);
    write_manifest(&manifest_path, &manifest).await?;
    Ok(FetchReport {
        city: city.to_string(),
        dir,
        tiles: tiles.len(),
        pages_fetched: totals.pages_fetched,
        pages_cached: totals.pages_cached,
        points: manifest.points(),
        retries: totals.retries,
    })
}

#[derive(Debug, Default)]
struct Totals {
    tiles_total: usize,
    tiles_complete: usize,
    pages_done: usize,
    points_done: usize,
    pages_fetched: usize,
    pages_cached: usize,
    retries: u32,
}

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

/// Refuses to resume into a directory fetched with another bbox, tiling or page size: its pages
/// would be mixed with the new ones under the same names.
fn check_same_request(
    old: &FetchManifest,
    new: &FetchManifest,
    path: &Path,
) -> Result<(), FetchError> {
    let differs = |what: String| FetchError::Manifest {
        path: path.to_path_buf(),
        reason: format!(
            "an earlier fetch here used {what}; use another output directory or remove this one"
        ),
    };
    if old.city != new.city {
        return Err(differs(format!("city {}", old.city)));
    }
    if old.bbox != new.bbox {
        return Err(differs(format!("bbox {}", format_extent(&old.bbox))));
    }
    if old.tile_size_deg != new.tile_size_deg {
        return Err(differs(format!("tile size {}°", old.tile_size_deg)));
    }
    if old.page_size != new.page_size {
        return Err(differs(format!("page size {}", old.page_size)));
    }
    let old_tiles: Vec<&Tile> = old.tiles.iter().map(|t| &t.tile).collect();
    let new_tiles: Vec<&Tile> = new.tiles.iter().map(|t| &t.tile).collect();
    if old_tiles != new_tiles {
        return Err(differs("another tile plan".to_string()));
    }
    Ok(())
}

/// Leftover temp files of a killed run: never renamed, so never part of the output.
fn remove_partial_files(dir: &Path) -> Result<(), FetchError> {
    let io_err = |source| FetchError::Io {
        path: dir.to_path_buf(),
        source,
    };
    for entry in fs::read_dir(dir).map_err(io_err)? {
        let entry = entry.map_err(io_err)?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with('.') && name.ends_with(".part") {
            let path = entry.path();
            fs::remove_file(&path).map_err(|source| FetchError::Io { path, source })?;
        }
    }
    Ok(())
}

/// Writes `bytes` to `path` so that a reader (or a resumed run) sees the old file or the new one,
/// never a part: temp file in the same directory, fsync, rename, fsync of the directory.
fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.part"));
    {
        let mut file = File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
    }
    fs::rename(&tmp, path)?;
    File::open(dir)?.sync_all()
}

async fn write_file(path: PathBuf, bytes: Vec<u8>) -> Result<(), FetchError> {
    tokio::task::spawn_blocking(move || {
        write_atomic(&path, &bytes).map_err(|source| FetchError::Io { path, source })
    })
    .await
    .unwrap_or_else(|e| panic!("file writer panicked: {e}"))
}

async fn write_manifest(path: &Path, manifest: &FetchManifest) -> Result<(), FetchError> {
    let mut json = serde_json::to_vec_pretty(manifest).expect("manifest serialises");
    json.push(b'\n');
    write_file(path.to_path_buf(), json).await
}

struct Shared {
    config: FetchConfig,
    client: reqwest::Client,
    dir: PathBuf,
    /// Tiles not yet done, with the first page to request.
    queue: Mutex<VecDeque<(Tile, u32)>>,
    in_flight: Semaphore,
    limiter: RateLimiter,
    /// Set on the first fatal error: workers finish their current page and take no more.
    stop: AtomicBool,
}

/// One worker: takes tiles off the queue and fetches their pages in order (a page's point count
/// decides whether there is a next one, so pages of a tile cannot overlap).
async fn work(shared: &Shared, tx: &mpsc::UnboundedSender<FetchEvent>) -> Result<(), FetchError> {
    loop {
        let next = shared.queue.lock().expect("queue lock").pop_front();
        let Some((tile, mut page)) = next else {
            return Ok(());
        };
        loop {
            if shared.stop.load(Ordering::SeqCst) {
                return Ok(());
            }
            let result = fetch_page(shared, &tile, page, tx).await;
            let (body, points, attempts) = match result {
                Ok(Some(ok)) => ok,
                Ok(None) => return Ok(()), // stopped by another worker's error
                Err(e) => {
                    shared.stop.store(true, Ordering::SeqCst);
                    return Err(e);
                }
            };
            if let Err(e) = write_file(shared.dir.join(tile.page_file(page)), body).await {
                shared.stop.store(true, Ordering::SeqCst);
                return Err(e);
            }
            // The receiver lives until every worker is done, so sends cannot fail.
            let _ = tx.send(FetchEvent::PageFetched {
                tile: tile.index,
                page,
                points,
                attempts,
            });
            if points < shared.config.page_size {
                let _ = tx.send(FetchEvent::TileComplete { tile: tile.index });
                break;
            }
            page += 1;
        }
    }
}

/// How one attempt failed.
enum Failure {
    /// Worth another attempt; `retry_after` is the server's `Retry-After`, if any.
    Retry {
        reason: String,
        retry_after: Option<Duration>,
    },
    /// A 4xx other than 429: asking again gets the same answer.
    Refused {
        status: u16,
        message: String,
    },
    Fatal(FetchError),
}

/// Requests one page until it arrives as valid GPX or the retries run out; `None` when the
/// fetch was stopped while this page waited for a retry.
async fn fetch_page(
    shared: &Shared,
    tile: &Tile,
    page: u32,
    tx: &mpsc::UnboundedSender<FetchEvent>,
) -> Result<Option<(Vec<u8>, usize, u32)>, FetchError> {
    let config = &shared.config;
    let url = tile.url(&config.base_url, page);
    let mut attempt = 0u32;
    loop {
        attempt += 1;
        let outcome = {
            let _permit = shared.in_flight.acquire().await.expect("semaphore open");
            shared.limiter.wait().await;
            request(&shared.client, &url).await
        };
        let failure = match outcome {
            Ok(body) => match parse_page(&body) {
                Ok(gpx) => {
                    let points = page_points(&gpx);
                    if points > config.page_size {
                        return Err(FetchError::PageTooLarge {
                            tile: tile.name.clone(),
                            page,
                            url,
                            points,
                            page_size: config.page_size,
                        });
                    }
                    return Ok(Some((body, points, attempt)));
                }
                Err(e) => Failure::Retry {
                    reason: e.to_string(),
                    retry_after: None,
                },
            },
            Err(failure) => failure,
        };
        let (reason, retry_after) = match failure {
            Failure::Refused { status, message } => {
                return Err(FetchError::Refused {
                    tile: tile.name.clone(),
                    page,
                    url,
                    status,
                    message,
                })
            }
            Failure::Fatal(e) => return Err(e),
            Failure::Retry {
                reason,
                retry_after,
            } => (reason, retry_after),
        };
        if attempt > config.max_retries {
            return Err(FetchError::RetriesExhausted {
                tile: tile.name.clone(),
                page,
                url,
                attempts: attempt,
                last: reason,
            });
        }
        let delay = retry_after
            .unwrap_or_else(|| backoff(config, attempt))
            .min(MAX_RETRY_AFTER);
        tracing::debug!(%url, attempt, ?delay, %reason, "retrying");
        let _ = tx.send(FetchEvent::Retrying {
            tile: tile.index,
            page,
            attempt,
            delay,
            reason,
        });
        tokio::time::sleep(delay).await;
        // The fetch is failing anyway: do not keep retrying a page nobody will wait for.
        if shared.stop.load(Ordering::SeqCst) {
            return Ok(None);
        }
    }
}

/// `base × 2^(attempt-1)`, capped. No jitter: with at most a couple of requests in flight there is
/// no herd to spread, and fixed delays keep runs reproducible.
fn backoff(config: &FetchConfig, attempt: u32) -> Duration {
    let factor = 2u32.saturating_pow(attempt.saturating_sub(1));
    config
        .backoff_base
        .saturating_mul(factor)
        .min(config.backoff_cap)
}

/// One GET: the body of a 2xx, or how it failed.
async fn request(client: &reqwest::Client, url: &str) -> Result<Vec<u8>, Failure> {
    let response = client.get(url).send().await.map_err(|e| {
        if e.is_builder() {
            Failure::Fatal(FetchError::Config(format!("request URL {url}: {e}")))
        } else {
            Failure::Retry {
                reason: error_chain(&e),
                retry_after: None,
            }
        }
    })?;
    let status = response.status();
    let retry_after = response
        .headers()
        .get(reqwest::header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| parse_retry_after(v, SystemTime::now()));
    let body = response.bytes().await.map_err(|e| Failure::Retry {
        reason: format!("HTTP {status}, reading the body: {}", error_chain(&e)),
        retry_after: None,
    });
    if status.is_success() {
        return body.map(|b| b.to_vec());
    }
    let message = body
        .map(|b| short_message(&b))
        .unwrap_or_else(|_| String::new());
    if status == StatusCode::TOO_MANY_REQUESTS || status.is_server_error() {
        return Err(Failure::Retry {
            reason: format!("HTTP {status}: {message}"),
            retry_after,
        });
    }
    Err(Failure::Refused {
        status: status.as_u16(),
        message,
    })
}

/// The server's error text (OSM sends plain text such as "The maximum bbox size is 0.25…"), on one
/// line and bounded.
fn short_message(body: &[u8]) -> String {
    let text = String::from_utf8_lossy(body);
    let line = text.split_whitespace().collect::<Vec<_>>().join(" ");
    if line.is_empty() {
        return "(empty body)".to_string();
    }
    match line.char_indices().nth(300) {
        Some((cut, _)) => format!("{}…", &line[..cut]),
        None => line,
    }
}

/// reqwest's errors say "error sending request"; the cause (timeout, refused, reset) is below.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// `Retry-After` as delay-seconds or an HTTP date (RFC 9110 §10.2.3); a date in the past is 0.
fn parse_retry_after(value: &str, now: SystemTime) -> Option<Duration> {
    let value = value.trim();
    if let Ok(secs) = value.parse::<u64>() {
        return Some(Duration::from_secs(secs));
    }
    let at = httpdate::parse_http_date(value).ok()?;
    Some(at.duration_since(now).unwrap_or(Duration::ZERO))
}

/// Spaces request starts at least `1 / rate` apart, across all workers.
struct RateLimiter {
    interval: Duration,
    next: tokio::sync::Mutex<Option<Instant>>,
}

impl RateLimiter {
    fn new(requests_per_second: f64) -> Self {
        RateLimiter {
            interval: Duration::from_secs_f64(1.0 / requests_per_second),
            next: tokio::sync::Mutex::new(None),
        }
    }

    async fn wait(&self) {
        let at = {
            let mut next = self.next.lock().await;
            let now = Instant::now();
            let at = next.map_or(now, |n| n.max(now));
            *next = Some(at + self.interval);
            at
        };
        tokio::time::sleep_until(at).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn extent(west: f64, south: f64, east: f64, north: f64) -> Extent {
        Extent {
            west,
            south,
            east,
            north,
        }
    }

    /// The request's corners as the API reads them: floats of the decimal text.
    fn corners(tile: &Tile) -> [f64; 4] {
        let v: Vec<f64> = tile
            .bbox_param
            .split(',')
            .map(|c| c.parse().unwrap())
            .collect();
        [v[0], v[1], v[2], v[3]]
    }

    /// Whether the API returns the stored point (`lat_u`, `lon_u` in 1e-7°) for this tile: an
    /// inclusive BETWEEN on the corners times 1e7, in floating point, as `OSM.sql_for_area` does.
    fn selects(tile: &Tile, lon_u: i64, lat_u: i64) -> bool {
        let [w, s, e, n] = corners(tile).map(|c| c * SCALE);
        (s..=n).contains(&(lat_u as f64)) && (w..=e).contains(&(lon_u as f64))
    }

    #[test]
    fn every_stored_point_is_selected_by_exactly_one_tile() {
        for (bbox, side) in [
            (extent(-80.32, 25.65, -80.05, 25.86), 0.5),
            (extent(-1.0, -1.0, 1.0, 1.0), 0.5),
            (extent(166.9, -0.56, 166.98, -0.44), 0.045),
            (extent(10.0, 50.0, 10.0000009, 50.0000005), 0.0000003),
            (extent(-180.0, -90.0, -179.9, -89.9), 0.05),
        ] {
            let tiles = plan_tiles(&bbox, side).unwrap();
            let w = to_lattice(bbox.west, Round::Down);
            let e = to_lattice(bbox.east, Round::Up);
            let s = to_lattice(bbox.south, Round::Down);
            let n = to_lattice(bbox.north, Round::Up);
            for (i, t) in tiles.iter().enumerate() {
                assert_eq!(t.index, i);
                assert_eq!(t.name, format!("tile-{i}"));
                let [cw, cs, ce, cn] = corners(t);
                assert_eq!(
                    [cw, cs, ce, cn],
                    [t.bbox.west, t.bbox.south, t.bbox.east, t.bbox.north]
                );
                let area = (ce - cw) * (cn - cs);
                assert!(area < MAX_REQUEST_AREA_DEG2, "{t:?}: {area}");
                assert!(ce - cw < side && cn - cs < side, "{t:?} wider than {side}");
                assert!((-180.0..=180.0).contains(&cw) && (-90.0..=90.0).contains(&cs));
            }
            // Every lattice column and row boundary of the plan, and one step beyond each: the
            // points there are where a float-rounded edge would lose or double a point.
            let probes = |lo: i64, hi: i64, edges: Vec<f64>| {
                let mut v: Vec<i64> = vec![lo - 1, lo, hi, hi + 1];
                for edge in edges {
                    let u = (edge * SCALE).round() as i64;
                    v.extend([u - 2, u - 1, u, u + 1, u + 2]);
                }
                v.sort();
                v.dedup();
                v
            };
            let lons = probes(
                w,
                e,
                tiles
                    .iter()
                    .flat_map(|t| [t.bbox.west, t.bbox.east])
                    .collect(),
            );
            let lats = probes(
                s,
                n,
                tiles
                    .iter()
                    .flat_map(|t| [t.bbox.south, t.bbox.north])
                    .collect(),
            );
            for &lon in &lons {
                for &lat in &lats {
                    let hits = tiles.iter().filter(|t| selects(t, lon, lat)).count();
                    let inside = (w..=e).contains(&lon) && (s..=n).contains(&lat);
                    assert_eq!(
                        hits,
                        usize::from(inside),
                        "point ({lon}, {lat}) in {hits} tiles"
                    );
                }
            }
        }
    }

    #[test]
    fn tiles_use_as_few_requests_as_the_limit_allows() {
        // 1.2° × 0.3° at 0.5°: three columns, one row.
        let tiles = plan_tiles(&extent(10.0, 50.0, 11.2, 50.3), 0.5).unwrap();
        assert_eq!(tiles.len(), 3);
        assert_eq!(
            tiles
                .iter()
                .map(|t| t.bbox_param.as_str())
                .collect::<Vec<_>>(),
            [
                "9.99999995,49.99999995,10.39999995,50.30000005",
                "10.39999995,49.99999995,10.79999995,50.30000005",
                "10.79999995,49.99999995,11.20000005,50.30000005",
            ]
        );
        // A box that fits is one request, widened by half a lattice step.
        let one = plan_tiles(&extent(-80.32, 25.65, -80.05, 25.86), 0.5).unwrap();
        assert_eq!(one.len(), 1);
        assert_eq!(
            one[0].bbox_param,
            "-80.32000005,25.64999995,-80.04999995,25.86000005"
        );
        // At the edge of the globe the corners are clamped to it.
        let corner = plan_tiles(&extent(-180.0, -90.0, -179.9, -89.9), 0.5).unwrap();
        assert_eq!(
            corner[0].bbox_param,
            "-180.00000000,-90.00000000,-179.89999995,-89.89999995"
        );
    }

    #[test]
    fn bbox_errors_name_the_problem() {
        let msg = |s: &str| parse_bbox(s).unwrap_err().to_string();
        assert!(msg("1,2,3").contains("expected 4"));
        assert!(msg("a,2,3,4").contains("\"a\" is not a number"));
        assert!(msg("5,0,4,1").contains("west must be less than east"));
        assert!(msg("0,1,1,0").contains("south must be less than north"));
        assert!(msg("0,0,181,1").contains("longitudes"));
        assert!(msg("0,-91,1,1").contains("latitudes"));
        assert!(msg("0,0,inf,1").contains("finite"));
        assert!(msg("5,0,4,1").contains("\"5,0,4,1\""));
    }

    #[test]
    fn config_rejects_tiles_over_the_area_limit() {
        let config = FetchConfig {
            tile_size_deg: 0.51,
            ..FetchConfig::default()
        };
        assert!(config.validate().is_err());
        assert!(FetchConfig {
            requests_per_second: 0.0,
            ..FetchConfig::default()
        }
        .validate()
        .is_err());
        assert!(FetchConfig {
            base_url: "ftp://x".into(),
            ..FetchConfig::default()
        }
        .validate()
        .unwrap_err()
        .to_string()
        .contains("ftp://x"));
    }

    #[test]
    fn retry_after_reads_seconds_and_dates() {
        let now = SystemTime::UNIX_EPOCH + Duration::from_secs(1_700_000_000);
        assert_eq!(parse_retry_after("7", now), Some(Duration::from_secs(7)));
        let later = httpdate::fmt_http_date(now + Duration::from_secs(30));
        assert_eq!(
            parse_retry_after(&later, now),
            Some(Duration::from_secs(30))
        );
        let earlier = httpdate::fmt_http_date(now - Duration::from_secs(30));
        assert_eq!(parse_retry_after(&earlier, now), Some(Duration::ZERO));
        assert_eq!(parse_retry_after("soon", now), None);
    }

    #[test]
    fn backoff_doubles_up_to_the_cap() {
        let config = FetchConfig {
            backoff_base: Duration::from_millis(100),
            backoff_cap: Duration::from_millis(500),
            ..FetchConfig::default()
        };
        let delays: Vec<u128> = (1..=5).map(|a| backoff(&config, a).as_millis()).collect();
        assert_eq!(delays, [100, 200, 400, 500, 500]);
        assert_eq!(backoff(&config, 1000), Duration::from_millis(500));
    }

    #[test]
    fn track_urls_become_links_only_inside_tracks() {
        let text =
            "<gpx><trk><url>https://a/b?x=1&amp;y=\"2\"</url><trkseg/></trk><url>root</url></gpx>";
        assert_eq!(
            track_urls_as_links(text),
            "<gpx><trk><link href=\"https://a/b?x=1&amp;y=&quot;2&quot;\"/><trkseg/></trk><url>root</url></gpx>"
        );
        let cut = "<gpx><trk><url>https://a/b";
        assert_eq!(track_urls_as_links(cut), cut);
    }

    #[test]
    fn api_track_urls_parse_although_the_gpx_crate_rejects_them() {
        let page = br#"<gpx version="1.0" creator="OpenStreetMap.org" xmlns="http://www.topografix.com/GPX/1/0">
  <trk><name>a.gpx</name><desc>d</desc><url>https://api.openstreetmap.org/user/u/traces/9</url>
    <trkseg><trkpt lat="1.0" lon="2.0"><time>2018-05-04T13:34:29Z</time></trkpt></trkseg>
  </trk>
</gpx>"#;
        assert!(
            gpx::read(&page[..]).is_err(),
            "gpx now reads <url> in <trk>: drop the rewrite"
        );
        let gpx = parse_page(page).unwrap();
        assert_eq!(gpx.tracks[0].name.as_deref(), Some("a.gpx"));
        assert_eq!(
            gpx.tracks[0].links[0].href,
            "https://api.openstreetmap.org/user/u/traces/9"
        );
    }

    #[test]
    fn truncated_and_malformed_pages_are_rejected() {
        let page = br#"<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.0" creator="OpenStreetMap.org" xmlns="http://www.topografix.com/GPX/1/0">
  <trk>
    <trkseg>
      <trkpt lat="-0.5510315" lon="166.9343456">
        <time>2018-05-04T13:34:29Z</time>
      </trkpt>
    </trkseg>
  </trk>
</gpx>
"#;
        assert_eq!(page_points(&parse_page(page).unwrap()), 1);
        for cut in [10, 100, page.len() / 2, page.len() - 8] {
            assert!(parse_page(&page[..cut]).is_err(), "cut at {cut} parsed");
        }
        assert!(parse_page(b"<html>502 Bad Gateway</html>").is_err());
        assert!(parse_page(&[0xff, 0xfe]).is_err());
    }

    #[test]
    fn atomic_write_replaces_whole_files_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tile-0-page-0.gpx");
        write_atomic(&path, b"first").unwrap();
        write_atomic(&path, b"second").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"second");
        fs::write(dir.path().join(".tile-0-page-1.gpx.part"), b"half").unwrap();
        remove_partial_files(dir.path()).unwrap();
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names, ["tile-0-page-0.gpx"]);
    }
}
