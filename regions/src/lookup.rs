//! Fast lat/lon → region lookup over a [`RegionMap`](crate::map::RegionMap).
//!
//! CONTRACT (other crates code against these signatures; the implementation may change freely):
//! - `RegionIndex::new(&RegionMap) -> RegionIndex`
//! - `RegionIndex::lookup(&self, lat, lon) -> Option<RegionHit>`: `None` outside every city and for
//!   any non-finite / out-of-range input; never panics.
//! - `RegionIndex::lookup_within(&self, lat, lon, within_m) -> Option<RegionHit>`: as `lookup`, else
//!   the nearest city whose extent is within `within_m` metres (hit has `fallback = true`).
//! - `RegionIndex::city_region(&self, code) -> Option<RegionHit>`: the region used when only the
//!   city is known (no GPS): the region whose centroid is nearest the city's origin.
//! - `RegionHit { city: usize, region: usize /* vocabulary index */, distance_m: f64, fallback: bool }`
//!   with `RegionIndex::city_code(hit)`, `RegionIndex::region_id(hit)`, `RegionIndex::vocabulary()`.
//!
//! # How a point is assigned
//!
//! 1. **City**: the cities whose extent rectangle contains the point. Extents may overlap; then the
//!    city whose origin is nearest the point wins (ties: the earlier city in the map), so the answer
//!    never depends on anything but the map and the point.
//! 2. **Region**: the nearest top-level centroid in that city's local metric projection
//!    (x = R·Δlon·cos(lat0), y = R·Δlat about [`City::origin`](crate::map::City::origin)), i.e. the
//!    Voronoi cell that [`export`](crate::export) draws. If that region has refinements
//!    (`parent: Some(..)`), descend: nearest among its children, recursively; the deepest wins.
//!
//! Everything is precomputed in [`RegionIndex::new`]: extents as flat degree arrays, projection
//! constants, centroids as flat metre arrays with each node's children contiguous. A lookup is a
//! scan of the city extents plus a scan of one city's K centroids per level, with no allocation —
//! a linear scan beats a tree for the ~10 cities × ~10 regions of a real map.

use std::collections::HashMap;

use serde::Serialize;

use crate::map::RegionMap;

/// Mean Earth radius (IUGG), metres: the radius of the local projection and of haversine distances.
pub const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Result of a lookup.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RegionHit {
    /// Index into `RegionMap::cities`.
    pub city: usize,
    /// Index into `RegionMap::vocabulary`: the model's region input `g`.
    pub region: usize,
    /// Distance from the query point to the region's centroid, metres (in the city's projection).
    pub distance_m: f64,
    /// True when the point was outside every city and the nearest city within a radius was used.
    pub fallback: bool,
}

/// One region in a city's tree, laid out so that siblings are contiguous.
#[derive(Debug, Clone, Copy)]
struct Node {
    /// Index into the vocabulary.
    vocab: usize,
    /// Children occupy `first_child .. first_child + n_children` of the city's node arrays.
    first_child: u32,
    n_children: u32,
}

/// Precomputed lookup data of one city.
#[derive(Debug, Clone)]
struct CityIndex {
    lat0: f64,
    lon0: f64,
    /// Metres per degree of longitude at `lat0` (R·cos(lat0)·π/180).
    m_per_deg_lon: f64,
    /// Centroid x/y in metres, in layout order; the top-level regions are `0 .. n_top`.
    xs: Vec<f64>,
    ys: Vec<f64>,
    nodes: Vec<Node>,
    n_top: u32,
    /// Vocabulary indices of all this city's lookup-able regions, in map order.
    regions: Vec<usize>,
}

/// Metres per degree of latitude (R·π/180).
const M_PER_DEG_LAT: f64 = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;

impl CityIndex {
    #[inline]
    fn project(&self, lat: f64, lon: f64) -> (f64, f64) {
        (
            (lon - self.lon0) * self.m_per_deg_lon,
            (lat - self.lat0) * M_PER_DEG_LAT,
        )
    }

    /// Index (in layout order) of the nearest node among `start .. start + len`; `len > 0`.
    #[inline]
    fn nearest(&self, x: f64, y: f64, start: usize, len: usize) -> (usize, f64) {
        let xs = &self.xs[start..start + len];
        let ys = &self.ys[start..start + len];
        let mut best = 0;
        let mut best_d2 = f64::INFINITY;
        for (i, (cx, cy)) in xs.iter().zip(ys).enumerate() {
            let (dx, dy) = (x - cx, y - cy);
            let d2 = dx * dx + dy * dy;
            // Strict `<`: ties go to the earlier region, matching the Voronoi cells of `export`.
            if d2 < best_d2 {
                best_d2 = d2;
                best = i;
            }
        }
        (start + best, best_d2)
    }

    /// Nearest top-level centroid, then descend into refinements. `None` if the city has no regions.
    #[inline]
    fn assign(&self, lat: f64, lon: f64) -> Option<(usize, f64)> {
        if self.n_top == 0 {
            return None;
        }
        let (x, y) = self.project(lat, lon);
        let (mut start, mut len) = (0usize, self.n_top as usize);
        loop {
            let (i, d2) = self.nearest(x, y, start, len);
            let node = self.nodes[i];
            if node.n_children == 0 {
                return Some((node.vocab, d2.sqrt()));
            }
            start = node.first_child as usize;
            len = node.n_children as usize;
        }
    }
}

/// A lookup structure built once from a region map.
///
/// ```
/// use anyd_regions::{lookup::RegionIndex, map::RegionMap};
///
/// // Miami with two regions: MIA-0 centred at (25.85, -80.2), MIA-1 at (25.7, -80.25).
/// let index = RegionIndex::new(&RegionMap::example());
///
/// let hit = index.lookup(25.80, -80.19).unwrap();
/// assert_eq!((index.city_code(&hit), index.region_id(&hit)), ("MIA", "MIA-0"));
/// assert_eq!(hit.region, 0); // the model's region input g
/// assert!(index.lookup(40.7, -74.0).is_none()); // New York: outside every city
/// assert!(index.lookup(f64::NAN, 0.0).is_none()); // invalid input: no region, no panic
///
/// // 0.05° (~5.6 km) north of the extent: found only with a fallback radius.
/// assert!(index.lookup(26.05, -80.2).is_none());
/// let near = index.lookup_within(26.05, -80.2, 10_000.0).unwrap();
/// assert!(near.fallback && index.region_id(&near) == "MIA-0");
/// ```
#[derive(Debug, Clone)]
pub struct RegionIndex {
    map: RegionMap,
    /// City extents as `[west, south, east, north]`, for the city scan.
    extents: Vec<[f64; 4]>,
    cities: Vec<CityIndex>,
    vocab_index: HashMap<String, usize>,
    city_by_code: HashMap<String, usize>,
}

impl RegionIndex {
    /// Precompute the lookup structure of `map`.
    ///
    /// Regions whose id is not in the vocabulary, whose centroid is not finite, or whose parent is
    /// missing cannot be looked up and are left out (a valid map has none of these); a city
    /// whose extent is not a finite rectangle matches no point.
    pub fn new(map: &RegionMap) -> Self {
        let vocab_index: HashMap<String, usize> = map
            .vocabulary
            .iter()
            .enumerate()
            .map(|(i, id)| (id.clone(), i))
            .collect();
        let mut city_by_code = HashMap::new();
        for (i, city) in map.cities.iter().enumerate() {
            // First city wins for a duplicated code, as in the city scan.
            city_by_code.entry(city.code.clone()).or_insert(i);
        }
        let extents = map
            .cities
            .iter()
            .map(|c| {
                let e = c.extent;
                let ok = [e.west, e.south, e.east, e.north]
                    .iter()
                    .all(|v| v.is_finite())
                    && e.west <= e.east
                    && e.south <= e.north;
                if ok {
                    [e.west, e.south, e.east, e.north]
                } else {
                    // An empty rectangle: no point is inside it.
                    [
                        f64::INFINITY,
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                        f64::NEG_INFINITY,
                    ]
                }
            })
            .collect();
        let cities = map
            .cities
            .iter()
            .map(|c| build_city(c, &vocab_index))
            .collect();
        Self {
            map: map.clone(),
            extents,
            cities,
            vocab_index,
            city_by_code,
        }
    }

    /// The map this index was built from.
    pub fn map(&self) -> &RegionMap {
        &self.map
    }

    /// All region ids in index order (the model's one-hot `g`).
    pub fn vocabulary(&self) -> &[String] {
        &self.map.vocabulary
    }

    /// Code of the hit's city, e.g. `MIA`.
    pub fn city_code(&self, hit: &RegionHit) -> &str {
        &self.map.cities[hit.city].code
    }

    /// Id of the hit's region, e.g. `MIA-1`.
    pub fn region_id(&self, hit: &RegionHit) -> &str {
        &self.map.vocabulary[hit.region]
    }

    /// Index into `RegionMap::cities` of the city with this code.
    pub fn city_index(&self, code: &str) -> Option<usize> {
        self.city_by_code.get(code).copied()
    }

    /// Vocabulary index of a region id.
    pub fn region_index(&self, id: &str) -> Option<usize> {
        self.vocab_index.get(id).copied()
    }

    /// Vocabulary indices of the regions of city `city` (an index into `RegionMap::cities`) that a
    /// lookup can return or descend through, in map order; empty for an unknown city.
    pub fn regions_of(&self, city: usize) -> &[usize] {
        self.cities.get(city).map_or(&[], |c| &c.regions[..])
    }

    /// The region of a point: `None` outside every city and for non-finite or out-of-range
    /// coordinates (`lat` ∉ [-90, 90], `lon` ∉ [-180, 180]). Never panics.
    #[inline]
    pub fn lookup(&self, lat: f64, lon: f64) -> Option<RegionHit> {
        if !valid_lat_lon(lat, lon) {
            return None;
        }
        let city = self.containing_city(lat, lon)?;
        let (region, distance_m) = self.cities[city].assign(lat, lon)?;
        Some(RegionHit {
            city,
            region,
            distance_m,
            fallback: false,
        })
    }

    /// As [`lookup`](Self::lookup); if no city contains the point, the city whose extent is nearest
    /// (great-circle distance to the extent rectangle), provided it is within `within_m` metres,
    /// with `fallback = true`. A negative or NaN `within_m` disables the fallback.
    pub fn lookup_within(&self, lat: f64, lon: f64, within_m: f64) -> Option<RegionHit> {
        if !valid_lat_lon(lat, lon) {
            return None;
        }
        if let Some(hit) = self.lookup(lat, lon) {
            return Some(hit);
        }
        let mut best: Option<(usize, f64)> = None;
        for (i, e) in self.extents.iter().enumerate() {
            // Invalid extents are stored empty (west > east); `clamp` needs min <= max.
            if self.cities[i].n_top == 0 || e[0] > e[2] || e[1] > e[3] {
                continue;
            }
            let d = distance_to_extent_m(lat, lon, e);
            if d <= within_m && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((i, d));
            }
        }
        let (city, _) = best?;
        let (region, distance_m) = self.cities[city].assign(lat, lon)?;
        Some(RegionHit {
            city,
            region,
            distance_m,
            fallback: true,
        })
    }

    /// The region used when only the city is known (no GPS): the one a lookup of the city's origin
    /// lands in — the nearest top-level centroid to the origin, descending into refinements.
    /// `None` for an unknown code or a city without regions.
    pub fn city_region(&self, code: &str) -> Option<RegionHit> {
        let city = self.city_index(code)?;
        let origin = self.map.cities[city].origin;
        self.lookup_in_city(city, origin.lat, origin.lon)
    }

    /// The region of a point within a given city, ignoring the city's extent (how a trace point of
    /// that city is coloured, even where extents overlap). `None` for an unknown city, a city
    /// without regions, or invalid coordinates.
    pub fn lookup_in_city(&self, city: usize, lat: f64, lon: f64) -> Option<RegionHit> {
        if !valid_lat_lon(lat, lon) {
            return None;
        }
        let (region, distance_m) = self.cities.get(city)?.assign(lat, lon)?;
        Some(RegionHit {
            city,
            region,
            distance_m,
            fallback: false,
        })
    }

    /// [`lookup`](Self::lookup) of many `(lat, lon)` points, one answer per point, in order.
    pub fn lookup_many(&self, points: &[(f64, f64)]) -> Vec<Option<RegionHit>> {
        points
            .iter()
            .map(|&(lat, lon)| self.lookup(lat, lon))
            .collect()
    }

    /// Index of the city containing a (valid) point; nearest origin among overlapping ones.
    #[inline]
    fn containing_city(&self, lat: f64, lon: f64) -> Option<usize> {
        let mut found: Option<usize> = None;
        let mut found_d2 = f64::INFINITY;
        for (i, e) in self.extents.iter().enumerate() {
            if lon >= e[0] && lat >= e[1] && lon <= e[2] && lat <= e[3] {
                let c = &self.cities[i];
                if c.n_top == 0 {
                    continue;
                }
                // Cheap test first: only overlapping extents need the origin distance.
                let (x, y) = c.project(lat, lon);
                let d2 = x * x + y * y;
                if found.is_none() || d2 < found_d2 {
                    found = Some(i);
                    found_d2 = d2;
                }
            }
        }
        found
    }
}

/// Finite and within [-90, 90] × [-180, 180]; `false` for NaN.
#[inline]
fn valid_lat_lon(lat: f64, lon: f64) -> bool {
    (-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon)
}

/// Great-circle distance (m) from a point to the nearest point of an extent `[w, s, e, n]`, taken
/// as the point clamped into the rectangle (exact enough for city-sized rectangles).
fn distance_to_extent_m(lat: f64, lon: f64, e: &[f64; 4]) -> f64 {
    haversine_m(lat, lon, lat.clamp(e[1], e[3]), lon.clamp(e[0], e[2]))
}

/// Haversine distance in metres on a sphere of radius [`EARTH_RADIUS_M`].
fn haversine_m(lat1: f64, lon1: f64, lat2: f64, lon2: f64) -> f64 {
    let (p1, p2) = (lat1.to_radians(), lat2.to_radians());
    let dp = p2 - p1;
    let dl = (lon2 - lon1).to_radians();
    let a = (dp / 2.0).sin().powi(2) + p1.cos() * p2.cos() * (dl / 2.0).sin().powi(2);
    2.0 * EARTH_RADIUS_M * a.sqrt().min(1.0).asin()
}

/// Lay out one city's regions as a tree with contiguous siblings (breadth-first).
fn build_city(city: &crate::map::City, vocab_index: &HashMap<String, usize>) -> CityIndex {
    let lat0 = city.origin.lat;
    let lon0 = city.origin.lon;
    // Same operation order as `project::LocalProjection`, so both give bit-identical metres.
    let m_per_deg_lon = M_PER_DEG_LAT * lat0.to_radians().cos();

    // Regions that can be returned: id in the vocabulary, finite centroid.
    let usable: Vec<usize> = city
        .regions
        .iter()
        .enumerate()
        .filter(|(_, r)| {
            vocab_index.contains_key(&r.id)
                && r.centroid.lat.is_finite()
                && r.centroid.lon.is_finite()
        })
        .map(|(i, _)| i)
        .collect();
    let id_to_pos: HashMap<&str, usize> = usable
        .iter()
        .map(|&i| (city.regions[i].id.as_str(), i))
        .collect();
    // children[i]: indices (into city.regions) of region i's usable children, in map order.
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); city.regions.len()];
    let mut top = Vec::new();
    for &i in &usable {
        match &city.regions[i].parent {
            None => top.push(i),
            Some(p) => {
                // A self-parented region would loop forever; treat it, like an orphan, as unusable.
                if let Some(&pi) = id_to_pos.get(p.as_str()) {
                    if pi != i {
                        children[pi].push(i);
                    }
                }
            }
        }
    }

    let mut index = CityIndex {
        lat0,
        lon0,
        m_per_deg_lon,
        xs: Vec::new(),
        ys: Vec::new(),
        nodes: Vec::new(),
        n_top: 0,
        regions: Vec::new(),
    };
    if !(lat0.is_finite() && lon0.is_finite()) {
        return index;
    }
    // Breadth-first: a level's siblings are pushed together, then their children get ranges later.
    // `visited` guards against parent cycles in a malformed map.
    let mut visited = vec![false; city.regions.len()];
    let mut layout: Vec<usize> = Vec::new();
    for &i in &top {
        visited[i] = true;
        layout.push(i);
    }
    let mut head = 0;
    let mut nodes: Vec<Node> = Vec::new();
    while head < layout.len() {
        let i = layout[head];
        let first = layout.len();
        for &c in &children[i] {
            if !visited[c] {
                visited[c] = true;
                layout.push(c);
            }
        }
        nodes.push(Node {
            vocab: vocab_index[&city.regions[i].id],
            first_child: first as u32,
            n_children: (layout.len() - first) as u32,
        });
        head += 1;
    }
    for &i in &layout {
        let (x, y) = index.project(city.regions[i].centroid.lat, city.regions[i].centroid.lon);
        index.xs.push(x);
        index.ys.push(y);
    }
    index.nodes = nodes;
    index.n_top = top.len() as u32;
    let mut in_tree: Vec<usize> = layout.clone();
    in_tree.sort_unstable();
    index.regions = in_tree
        .into_iter()
        .map(|i| vocab_index[&city.regions[i].id])
        .collect();
    index
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn haversine_one_degree_of_latitude() {
        let d = haversine_m(0.0, 0.0, 1.0, 0.0);
        assert!((d - M_PER_DEG_LAT).abs() < 1e-6, "{d}");
    }

    #[test]
    fn invalid_coordinates_are_rejected() {
        for (lat, lon) in [
            (f64::NAN, 0.0),
            (0.0, f64::NAN),
            (90.000001, 0.0),
            (0.0, -180.5),
            (f64::INFINITY, f64::NEG_INFINITY),
        ] {
            assert!(!valid_lat_lon(lat, lon), "{lat}, {lon}");
        }
        assert!(valid_lat_lon(-90.0, 180.0));
    }
}
