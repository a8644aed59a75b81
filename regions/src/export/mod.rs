//! Region maps people look at: a city's region cells as GeoJSON ([`geojson`]) and as a PNG
//! picture ([`png`]), like the paper's Miami/Washington figure.
//!
//! A region's cell is the set of points [`RegionIndex::lookup`](crate::lookup::RegionIndex::lookup)
//! assigns to it: the Voronoi cell of its centroid among its siblings, in the city's local metric
//! projection, clipped to the city extent (top-level regions) or to the parent's cell
//! (refinements). [`cells`] computes them exactly by intersecting half-planes; the projection is
//! affine per axis, so a cell that is a convex polygon in metres is the same polygon in lon/lat.

mod cells;
mod geojson;
mod png;

pub use cells::{cells_of, city_cells, RegionCell};
pub use geojson::{city_geojson, geojson_of, GeoJsonOptions};
pub use png::{png_of, render_png, PngOptions};

use crate::city::UnknownCity;
use crate::map::{LatLon, RegionMap};

/// Why a region map could not be exported. Every variant names the city or setting at fault.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    UnknownCity(#[from] UnknownCity),
    #[error("city {code}: no regions to draw (the map has no usable region for it)")]
    NoRegions { code: String },
    #[error("city {code}: extent is not a finite west <= east, south <= north rectangle")]
    BadExtent { code: String },
    #[error("image size {size} px: must be between {min} and {max}")]
    Size { size: u32, min: u32, max: u32 },
    #[error("encoding the PNG: {0}")]
    Png(String),
}

/// Index of the city with `code` in `map`, or an error listing the codes the map has.
///
/// ```
/// use anyd_regions::{city_position, RegionMap};
/// let map = RegionMap::example();
/// assert_eq!(city_position(&map, "MIA").unwrap(), 0);
/// let err = city_position(&map, "XXX").unwrap_err().to_string();
/// assert_eq!(err, "unknown city \"XXX\": the map has MIA");
/// ```
pub fn city_position(map: &RegionMap, code: &str) -> Result<usize, ExportError> {
    map.cities
        .iter()
        .position(|c| c.code == code)
        .ok_or_else(|| UnknownCity::of_map(map, code).into())
}

/// An sRGB colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Rgb(pub u8, pub u8, pub u8);

impl Rgb {
    /// `#rrggbb`, as GeoJSON styling properties want it.
    pub fn hex(self) -> String {
        format!("#{:02x}{:02x}{:02x}", self.0, self.1, self.2)
    }
}

/// Tableau 10 then its light variants: qualitative, so neighbouring indices look unrelated.
const PALETTE: [Rgb; 20] = [
    Rgb(0x1f, 0x77, 0xb4),
    Rgb(0xff, 0x7f, 0x0e),
    Rgb(0x2c, 0xa0, 0x2c),
    Rgb(0xd6, 0x27, 0x28),
    Rgb(0x94, 0x67, 0xbd),
    Rgb(0x8c, 0x56, 0x4b),
    Rgb(0xe3, 0x77, 0xc2),
    Rgb(0x7f, 0x7f, 0x7f),
    Rgb(0xbc, 0xbd, 0x22),
    Rgb(0x17, 0xbe, 0xcf),
    Rgb(0xae, 0xc7, 0xe8),
    Rgb(0xff, 0xbb, 0x78),
    Rgb(0x98, 0xdf, 0x8a),
    Rgb(0xff, 0x98, 0x96),
    Rgb(0xc5, 0xb0, 0xd5),
    Rgb(0xc4, 0x9c, 0x94),
    Rgb(0xf7, 0xb6, 0xd2),
    Rgb(0xc7, 0xc7, 0xc7),
    Rgb(0xdb, 0xdb, 0x8d),
    Rgb(0x9e, 0xda, 0xe5),
];

/// The colour of the `i`-th cell of a city: the 20-colour qualitative palette, then hues spaced
/// by the golden angle (distinct for any count, if less distinguishable).
///
/// ```
/// use anyd_regions::{palette_colour, Rgb};
/// assert_eq!(palette_colour(0), Rgb(0x1f, 0x77, 0xb4));
/// assert_ne!(palette_colour(3), palette_colour(13));
/// assert_ne!(palette_colour(20), palette_colour(21));
/// ```
pub fn palette_colour(i: usize) -> Rgb {
    if let Some(&c) = PALETTE.get(i) {
        return c;
    }
    let hue = ((i - PALETTE.len()) as f64 * 137.507_764) % 360.0;
    hsv_to_rgb(hue, 0.65, 0.85)
}

fn hsv_to_rgb(h: f64, s: f64, v: f64) -> Rgb {
    let c = v * s;
    let x = c * (1.0 - ((h / 60.0) % 2.0 - 1.0).abs());
    let m = v - c;
    let (r, g, b) = match (h / 60.0) as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let to_u8 = |v: f64| ((v + m) * 255.0).round().clamp(0.0, 255.0) as u8;
    Rgb(to_u8(r), to_u8(g), to_u8(b))
}

/// Trace points of one city grouped by the cell they fall in: `groups[i]` holds the points of
/// `cells[i]`. Points outside the city extent or with invalid coordinates are dropped.
/// Per cell, whether it is its region's first: a region drawn with several centroids
/// (`Region::sites`) has a cell per centroid, and its trace points, GeoJSON traces feature and
/// legend row go with the first.
pub(crate) fn first_of_region(cells: &[RegionCell]) -> Vec<bool> {
    let mut seen = std::collections::HashSet::new();
    cells.iter().map(|c| seen.insert(c.region)).collect()
}

pub(crate) fn group_points(
    index: &crate::lookup::RegionIndex,
    city: usize,
    cells: &[RegionCell],
    points: &[LatLon],
) -> Vec<Vec<LatLon>> {
    let extent = index.map().cities[city].extent;
    let by_region: std::collections::HashMap<usize, usize> = cells
        .iter()
        .enumerate()
        .zip(first_of_region(cells))
        .filter(|&(_, first)| first)
        .map(|((i, c), _)| (c.region, i))
        .collect();
    let mut groups = vec![Vec::new(); cells.len()];
    for p in points {
        if !extent.contains(p.lat, p.lon) {
            continue;
        }
        if let Some(hit) = index.lookup_in_city(city, p.lat, p.lon) {
            if let Some(&i) = by_region.get(&hit.region) {
                groups[i].push(*p);
            }
        }
    }
    groups
}
