//! Region cells: the exact polygons a lookup assigns to each region.

use geo::{Coord, LineString, Polygon};

use super::{city_position, palette_colour, ExportError, Rgb};
use crate::city::UnknownCity;
use crate::lookup::{lookup_positions, RegionIndex};
use crate::map::{LatLon, Region, RegionMap};
use crate::project::LocalProjection;

/// The cell of one region a lookup can return (a leaf: top-level, or the deepest refinement).
#[derive(Debug, Clone, PartialEq)]
pub struct RegionCell {
    /// Index into `RegionMap::cities`.
    pub city: usize,
    /// Index into `RegionMap::vocabulary` (the model's region input `g`).
    pub region: usize,
    pub id: String,
    pub parent: Option<String>,
    /// 0 for a top-level region, 1 for a refinement of one, …
    pub depth: usize,
    /// The centroid whose Voronoi cell this is: the region's own, or one of its `sites` (a
    /// region of several centroids has one cell per centroid, all with the region's colour).
    pub centroid: LatLon,
    /// Trace points the build assigned to the region.
    pub points: u64,
    /// Fill colour: the palette colour of the region's position in the city's list.
    pub colour: Rgb,
    /// The cell in lon/lat (x = lon, y = lat): convex, exterior ring closed and counter-clockwise
    /// (the RFC 7946 right-hand rule), no holes.
    pub polygon: Polygon<f64>,
    /// The same ring in the city's projection (x east, y north, metres), open (not closed).
    pub ring_xy: Vec<(f64, f64)>,
}

/// The cells of city `code` of `map`, in region order (siblings together), one per region a
/// lookup can return; a region whose cell is empty (its centroid duplicates an earlier sibling's,
/// or lies so far outside the extent that no point of the extent is nearest to it) has none.
///
/// ```
/// use anyd_regions::{city_cells, RegionMap};
/// use geo::Area;
/// let map = RegionMap::example();
/// let cells = city_cells(&map, "MIA").unwrap();
/// assert_eq!(cells.len(), 2);
/// // The cells tile the extent (0.5° × 0.5°).
/// let area: f64 = cells.iter().map(|c| c.polygon.signed_area()).sum();
/// assert!((area - 0.25).abs() < 1e-12);
/// ```
pub fn city_cells(map: &RegionMap, code: &str) -> Result<Vec<RegionCell>, ExportError> {
    let city = city_position(map, code)?;
    cells_of(&RegionIndex::new(map), city)
}

/// As [`city_cells`], with an index already built and the city by position.
pub fn cells_of(index: &RegionIndex, city: usize) -> Result<Vec<RegionCell>, ExportError> {
    let map = index.map();
    let Some(c) = map.cities.get(city) else {
        return Err(UnknownCity::of_map(map, &format!("#{city}")).into());
    };
    let e = c.extent;
    let finite = [e.west, e.south, e.east, e.north, c.origin.lat, c.origin.lon]
        .iter()
        .all(|v| v.is_finite());
    if !finite || e.west > e.east || e.south > e.north {
        return Err(ExportError::BadExtent {
            code: c.code.clone(),
        });
    }
    // The regions the lookup uses, in map order (the lookup breaks ties by this order too).
    let regions: Vec<(usize, &Region)> = index
        .regions_of(city)
        .iter()
        .filter_map(|&g| {
            let id = &map.vocabulary[g];
            c.regions.iter().find(|r| &r.id == id).map(|r| (g, r))
        })
        .collect();
    if regions.is_empty() {
        return Err(ExportError::NoRegions {
            code: c.code.clone(),
        });
    }
    let proj = LocalProjection::new(c.origin);
    let (xw, ys) = proj.to_xy(e.south, e.west);
    let (xe, yn) = proj.to_xy(e.north, e.east);
    let rect = vec![(xw, ys), (xe, ys), (xe, yn), (xw, yn)];
    // One entry per centroid and site, in the lookup's order (its ties go to the earlier entry).
    let listed: Vec<&Region> = regions.iter().map(|&(_, r)| r).collect();
    let regions: Vec<(usize, &Region, LatLon)> = lookup_positions(&listed)
        .into_iter()
        .map(|(k, at)| (regions[k].0, regions[k].1, at))
        .collect();
    let sites: Vec<(f64, f64)> = regions
        .iter()
        .map(|(_, _, at)| proj.to_xy(at.lat, at.lon))
        .collect();
    let top: Vec<usize> = (0..regions.len())
        .filter(|&i| regions[i].1.parent.is_none())
        .collect();

    let mut out = Vec::new();
    let mut split = Split {
        regions: &regions,
        sites: &sites,
        out: &mut out,
    };
    split.run(&rect, &top, 0);

    let to_lonlat = |(x, y): (f64, f64)| {
        // Edges of the extent come out of the clipping exactly; snap them back to the extent's
        // own degrees so the round trip through the projection adds no error at the border.
        let ll = proj.to_latlon(x, y);
        let lon = if x == xw {
            e.west
        } else if x == xe {
            e.east
        } else {
            ll.lon.clamp(e.west, e.east)
        };
        let lat = if y == ys {
            e.south
        } else if y == yn {
            e.north
        } else {
            ll.lat.clamp(e.south, e.north)
        };
        Coord { x: lon, y: lat }
    };
    let mut colour_of: Vec<usize> = Vec::new();
    Ok(out
        .into_iter()
        .map(|(i, depth, ring_xy)| {
            let (g, r, at) = regions[i];
            let n = colour_of.iter().position(|&c| c == g).unwrap_or_else(|| {
                colour_of.push(g);
                colour_of.len() - 1
            });
            let mut coords: Vec<Coord<f64>> = ring_xy.iter().copied().map(to_lonlat).collect();
            coords.push(coords[0]);
            RegionCell {
                city,
                region: g,
                id: r.id.clone(),
                parent: r.parent.clone(),
                depth,
                centroid: at,
                points: r.points,
                colour: palette_colour(n),
                polygon: Polygon::new(LineString::new(coords), vec![]),
                ring_xy,
            }
        })
        .collect())
}

/// A finished leaf cell: (position in the region list, depth, ring in metres).
type LeafRing = (usize, usize, Vec<(f64, f64)>);

/// Recursive Voronoi split: cells of `siblings` within `parent`, then their children within them.
struct Split<'a, 'r> {
    regions: &'a [(usize, &'r Region, LatLon)],
    sites: &'a [(f64, f64)],
    out: &'a mut Vec<LeafRing>,
}

impl Split<'_, '_> {
    fn run(&mut self, parent: &[(f64, f64)], siblings: &[usize], depth: usize) {
        for (k, &a) in siblings.iter().enumerate() {
            let mut cell = parent.to_vec();
            for (l, &b) in siblings.iter().enumerate() {
                if l == k || cell.is_empty() {
                    continue;
                }
                let (pa, pb) = (self.sites[a], self.sites[b]);
                let normal = (pb.0 - pa.0, pb.1 - pa.1);
                if normal == (0.0, 0.0) {
                    // Same centroid twice: the lookup gives every point to the earlier one.
                    if l < k {
                        cell.clear();
                    }
                    continue;
                }
                // Points nearer `a` than `b`: normal·p <= normal·midpoint.
                let mid = ((pa.0 + pb.0) / 2.0, (pa.1 + pb.1) / 2.0);
                let offset = normal.0 * mid.0 + normal.1 * mid.1;
                cell = clip_half_plane(&cell, normal, offset);
            }
            if cell.len() < 3 || ring_area(&cell) <= 1e-6 {
                continue;
            }
            let children: Vec<usize> = (0..self.regions.len())
                .filter(|&j| self.regions[j].1.parent.as_deref() == Some(&self.regions[a].1.id))
                .collect();
            if children.is_empty() {
                self.out.push((a, depth, cell));
            } else {
                self.run(&cell, &children, depth + 1);
            }
        }
    }
}

/// Sutherland–Hodgman: the part of convex polygon `ring` where `n·p <= offset`. Keeps orientation.
fn clip_half_plane(ring: &[(f64, f64)], n: (f64, f64), offset: f64) -> Vec<(f64, f64)> {
    let side = |p: (f64, f64)| n.0 * p.0 + n.1 * p.1 - offset;
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(ring.len() + 1);
    let mut push = |p: (f64, f64)| {
        // Drop repeated vertices (a clip line through a vertex yields it twice).
        if out.last() != Some(&p) {
            out.push(p);
        }
    };
    for i in 0..ring.len() {
        let p = ring[i];
        let q = ring[(i + 1) % ring.len()];
        let (fp, fq) = (side(p), side(q));
        if fp <= 0.0 {
            push(p);
        }
        if (fp <= 0.0) != (fq <= 0.0) {
            let t = fp / (fp - fq);
            push((p.0 + t * (q.0 - p.0), p.1 + t * (q.1 - p.1)));
        }
    }
    if out.len() > 1 && out.first() == out.last() {
        out.pop();
    }
    out
}

/// Shoelace area of an open ring (positive when counter-clockwise).
fn ring_area(ring: &[(f64, f64)]) -> f64 {
    let mut twice = 0.0;
    for i in 0..ring.len() {
        let (p, q) = (ring[i], ring[(i + 1) % ring.len()]);
        twice += p.0 * q.1 - q.0 * p.1;
    }
    twice / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipping_a_square_in_half() {
        let square = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)];
        let left = clip_half_plane(&square, (1.0, 0.0), 1.0);
        assert_eq!(left, [(0.0, 0.0), (1.0, 0.0), (1.0, 2.0), (0.0, 2.0)]);
        assert_eq!(ring_area(&left), 2.0);
        // A line through two vertices: the diagonal half, no repeated vertex.
        let lower = clip_half_plane(&square, (-1.0, 1.0), 0.0);
        assert_eq!(ring_area(&lower), 2.0);
        assert_eq!(lower.len(), 3, "{lower:?}");
        assert!(clip_half_plane(&square, (1.0, 0.0), -1.0).is_empty());
    }
}
