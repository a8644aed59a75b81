//! The fetch bbox → request tiles: parsing and checking the bbox, then cutting it along the
//! API's 1e-7° lattice into [`Tile`]s small enough for one request each.

use serde::{Deserialize, Serialize};

use super::FetchError;
use crate::coord::{valid_lat, valid_lon, LAT_LIMIT, LON_LIMIT};
use crate::map::Extent;

/// Largest bbox area, in square degrees, the API accepts in one request.
pub const MAX_REQUEST_AREA_DEG2: f64 = 0.25;

/// The API stores coordinates as integers of 1e-7 degrees; tiles are planned on that lattice.
const SCALE: f64 = 1e7;

/// Units of 1e-8 degrees per degree: tile edges lie on this finer grid.
const E8: i64 = 100_000_000;

/// Parses `west,south,east,north` in degrees (the API's `left,bottom,right,top`) and checks it.
///
/// ```
/// use anyd_regions::parse_bbox;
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
/// use anyd_regions::{check_bbox, Extent};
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
    if !valid_lon(west) || !valid_lon(east) {
        return bad(&format!(
            "longitudes must lie in -{LON_LIMIT}..={LON_LIMIT}"
        ));
    }
    if !valid_lat(south) || !valid_lat(north) {
        return bad(&format!("latitudes must lie in -{LAT_LIMIT}..={LAT_LIMIT}"));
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

/// `west,south,east,north` as the user would type it back.
pub(super) fn format_extent(b: &Extent) -> String {
    format!("{},{},{},{}", b.west, b.south, b.east, b.north)
}

/// Checks a tile side: its square within [`MAX_REQUEST_AREA_DEG2`], and at least two lattice
/// steps wide so that a tile can hold a value strictly between its edges.
pub(super) fn check_tile_size(tile_size_deg: f64) -> Result<(), FetchError> {
    let bad = |what: String| Err(FetchError::Config(what));
    if !(tile_size_deg.is_finite()
        && tile_size_deg > 0.0
        && tile_size_deg * tile_size_deg <= MAX_REQUEST_AREA_DEG2)
    {
        return bad(format!(
            "tile size {tile_size_deg}° must be positive and at most 0.5° (the API's {MAX_REQUEST_AREA_DEG2} deg² per request)"
        ));
    }
    if (tile_size_deg * SCALE).round() < 2.0 {
        return bad(
            "tile size must span at least two steps of the API's 1e-7° precision".to_string(),
        );
    }
    Ok(())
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
    /// use anyd_regions::{plan_tiles, Extent};
    /// let tiles = plan_tiles(&Extent { west: 0.0, south: 0.0, east: 0.1, north: 0.1 }, 0.5).unwrap();
    /// assert_eq!(tiles[0].page_file(3), "tile-0-page-3.gpx");
    /// ```
    pub fn page_file(&self, page: u32) -> String {
        format!("{}-page-{page}.gpx", self.name)
    }

    /// The request URL of page `page` below `base_url`.
    ///
    /// ```
    /// use anyd_regions::{plan_tiles, Extent};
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
/// use anyd_regions::{plan_tiles, Extent};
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
    check_tile_size(tile_size_deg)?;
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
    // The globe's edges in 1e-8 degrees (the limits are whole degrees).
    let (lat_limit, lon_limit) = (LAT_LIMIT as i64 * E8, LON_LIMIT as i64 * E8);
    let mut tiles = Vec::with_capacity(cols.len() * rows.len());
    for &(south, north) in &rows {
        for &(west, east) in &cols {
            let index = tiles.len();
            // Edges in 1e-8 degrees, half a lattice step outside the tile's first and last value,
            // clamped to the globe (the API rejects corners beyond it).
            let edges = [
                (west * 10 - 5).max(-lon_limit),
                (south * 10 - 5).max(-lat_limit),
                (east * 10 + 5).min(lon_limit),
                (north * 10 + 5).min(lat_limit),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::coord::valid_lat_lon;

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
                assert!(valid_lat_lon(cs, cw));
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
}
