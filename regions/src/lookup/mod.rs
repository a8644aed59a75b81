//! Fast lat/lon → region lookup over a [`RegionMap`](crate::map::RegionMap).
//!
//! CONTRACT (other crates code against these signatures; the implementation may change freely):
//! - `RegionIndex::new(&RegionMap) -> RegionIndex`
//! - `RegionIndex::lookup(&self, lat, lon) -> Option<RegionHit>`: `None` outside every city and for
//!   any non-finite / out-of-range input; never panics.
//! - `RegionIndex::lookup_within(&self, lat, lon, within_m) -> Option<RegionHit>`: as `lookup`, else
//!   the nearest city whose extent is within `within_m` metres (hit has `fallback = true`).
//! - `RegionIndex::city_region(&self, code) -> Option<RegionHit>`: the region used when only the
//!   city is known (no GPS): the city-level id (the code itself) where the vocabulary has it,
//!   else (maps from before anyd 0.2) the region whose centroid is nearest the city's origin;
//!   `RegionIndex::is_city_level(hit)` tells which.
//! - `RegionHit { city: usize, region: usize /* vocabulary index */, distance_m: f64, fallback: bool }`
//!   with `RegionIndex::city_code(hit)`, `RegionIndex::region_id(hit)`, `RegionIndex::vocabulary()`.
//!
//! # How a point is assigned
//!
//! 1. **City**: the cities whose extent rectangle contains the point. Extents may overlap; then the
//!    city whose origin is nearest the point wins (ties: the earlier city in the map), so the answer
//!    never depends on anything but the map and the point.
//! 2. **Region**: the nearest top-level centroid in that city's local metric projection
//!    ([`LocalProjection`](crate::project::LocalProjection): x = R·Δlon·cos(lat0), y = R·Δlat about the city origin), i.e. the
//!    Voronoi cell that [`city_cells`](crate::city_cells) draws. If that region has refinements
//!    (`parent: Some(..)`), descend: nearest among its children, recursively; the deepest wins.
//!
//! Everything is precomputed in [`RegionIndex::new`]: extents as flat degree arrays, a 1° grid
//! over the globe naming the cities whose extent meets each cell (per 1/8° sub-cell where several
//! do), projection constants,
//! centroids as flat metre arrays with each node's children contiguous, and per city a grid over
//! the extent (up to 128 × 128 cells). A grid cell that lies wholly in one leaf region's cell is
//! labelled with that leaf; a cell on a border lists the top-level regions that can be nearest
//! somewhere in it (usually two). A lookup is then one world-grid read and one or two extent
//! tests, one city-grid read and one distance (a few on borders); only points outside the city
//! grid (its east and north edges) scan all K centroids per level. The grid answer is the scan's
//! answer: the difference of two squared distances is linear in the point, so its minimum over a
//! rectangle is at a corner; a cell is labelled only if its four corners descend to the same leaf
//! with every competing centroid at least [`GRID_MARGIN_M2`] farther (in squared metres), and a
//! region is left out of a border cell's list only if another is nearer by that margin at all
//! four corners. Lists keep the map's order, so ties break as in the scan.
//!
//! `mod.rs` holds the cross-city part (which city, fallbacks, the public API); `world_grid` the
//! cities per cell of the globe; `city_index` one city's region tree and grid.

mod city_index;
mod world_grid;

use std::collections::HashMap;

use serde::Serialize;

use crate::coord::valid_lat_lon;
use crate::map::{LatLon, RegionMap};
use crate::project::haversine_m;
use city_index::{build_city, CityIndex};
use world_grid::{Cities, WorldGrid};

pub use city_index::GRID_MARGIN_M2;

/// The positions the lookup compares among sibling `regions` (in the lookup's order), as
/// (index into `regions`, position): every region's centroid, then the finite `sites` of the
/// top-level ones, in the same order. The nearest position wins and ties go to the earlier one, so
/// the lookup and the drawn cells (`export`) agree by both taking this order.
pub(crate) fn lookup_positions(regions: &[&crate::map::Region]) -> Vec<(usize, LatLon)> {
    let centroids = regions.iter().enumerate().map(|(k, r)| (k, r.centroid));
    let sites = regions
        .iter()
        .enumerate()
        .filter(|(_, r)| r.parent.is_none())
        .flat_map(|(k, r)| r.sites.iter().map(move |&s| (k, s)))
        .filter(|(_, s)| s.is_finite());
    centroids.chain(sites).collect()
}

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

/// A lookup structure built once from a region map.
///
/// ```
/// use anyd_regions::{RegionIndex, RegionMap};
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
    /// City extents `[west, south, east, north]` (degrees). A city that can never match (bad
    /// extent, no usable region) has an empty rectangle: west = +inf, east = -inf.
    extents: Vec<[f64; 4]>,
    cities: Vec<CityIndex>,
    /// The cities whose extent meets each 1° cell (1/8° sub-cell) of the globe.
    world: WorldGrid,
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
        const EMPTY: [f64; 4] = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut cities = Vec::with_capacity(map.cities.len());
        let mut extents = Vec::with_capacity(map.cities.len());
        for c in &map.cities {
            let e = c.extent;
            let ok = [e.west, e.south, e.east, e.north]
                .iter()
                .all(|v| v.is_finite())
                && e.west <= e.east
                && e.south <= e.north;
            let mut city = build_city(c, &vocab_index);
            let ext = if ok && city.n_top > 0 {
                let ext = [e.west, e.south, e.east, e.north];
                city.build_grid(ext);
                ext
            } else {
                EMPTY
            };
            extents.push(ext);
            cities.push(city);
        }
        let world = WorldGrid::new(extents.iter().copied());
        Self {
            map: map.clone(),
            extents,
            cities,
            world,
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
        for i in 0..self.cities.len() {
            let e = self.extents[i];
            // Cities that can never match have an empty extent (west > east); `clamp` needs
            // min <= max anyway.
            if e[0] > e[2] || e[1] > e[3] {
                continue;
            }
            let d = distance_to_extent_m(lat, lon, &e);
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

    /// The region used when only the city is known (no GPS, or GPS outside the map): the city's
    /// city-level id (its code, e.g. `MIA`, the parent of its neighbourhoods), with
    /// `distance_m = 0`. Models trained with region dropout know what to do with it.
    ///
    /// A map without city-level ids (written before anyd 0.2) gets the old answer: the region a
    /// lookup of the city's origin lands in, an arbitrary neighbourhood the frame may never have
    /// been in; [`is_city_level`](Self::is_city_level) tells the two apart, and callers say so.
    /// `None` for an unknown code, or a city without regions and city-level id.
    ///
    /// ```
    /// # use anyd_regions::{RegionIndex, RegionMap};
    /// let map = RegionMap::from_json(include_str!("../../../data/regions.json")).unwrap();
    /// let index = RegionIndex::new(&map);
    /// let hit = index.city_region("MIA").unwrap();
    /// assert_eq!(index.region_id(&hit), "MIA");
    /// assert!(index.is_city_level(&hit));
    /// ```
    pub fn city_region(&self, code: &str) -> Option<RegionHit> {
        let city = self.city_index(code)?;
        if let Some(&region) = self.vocab_index.get(code) {
            return Some(RegionHit {
                city,
                region,
                distance_m: 0.0,
                fallback: false,
            });
        }
        let origin = self.map.cities[city].origin;
        self.lookup_in_city(city, origin.lat, origin.lon)
    }

    /// Whether the hit is a city-level id (from [`city_region`](Self::city_region)) rather than
    /// a neighbourhood.
    pub fn is_city_level(&self, hit: &RegionHit) -> bool {
        self.map.vocabulary[hit.region] == self.map.cities[hit.city].code
    }

    /// The `region_source` of a [`city_region`](Self::city_region) hit, as `anyd pseudolabel` and
    /// `anyd serve` record it: `city` / `city_gps_outside` for a city-level id, `city_origin` /
    /// `city_origin_gps_outside` for the old fallback (a map without city-level ids).
    pub fn city_source(&self, hit: &RegionHit, gps_outside: bool) -> &'static str {
        match (self.is_city_level(hit), gps_outside) {
            (true, false) => "city",
            (true, true) => "city_gps_outside",
            (false, false) => "city_origin",
            (false, true) => "city_origin_gps_outside",
        }
    }

    /// Whether every city of the map has its city-level id in the vocabulary.
    pub fn has_city_level_ids(&self) -> bool {
        self.map
            .cities
            .iter()
            .all(|c| self.vocab_index.contains_key(&c.code))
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
        match self.world.cities(lat, lon) {
            Cities::None => None,
            Cities::One(i) => self.extent_contains(i, lat, lon).then_some(i),
            Cities::Many(list) => self.nearest_origin(list, lat, lon),
        }
    }

    #[inline]
    fn extent_contains(&self, i: usize, lat: f64, lon: f64) -> bool {
        let [w, s, e, n] = self.extents[i];
        (lon >= w) & (lat >= s) & (lon <= e) & (lat <= n)
    }

    /// Among the cities `list` (ascending), the first containing the point, replaced by a later
    /// one only if its origin is strictly nearer: the answer of a scan of all cities in map order.
    fn nearest_origin(&self, list: &[u32], lat: f64, lon: f64) -> Option<usize> {
        let mut found: Option<usize> = None;
        let mut found_d2 = f64::NAN; // computed only when a second city contains the point
        for &i in list {
            let i = i as usize;
            if !self.extent_contains(i, lat, lon) {
                continue;
            }
            let Some(f) = found else {
                found = Some(i);
                continue;
            };
            let origin_d2 = |c: usize| {
                let (x, y) = self.cities[c].project(lat, lon);
                x * x + y * y
            };
            if found_d2.is_nan() {
                found_d2 = origin_d2(f);
            }
            let d2 = origin_d2(i);
            if d2 < found_d2 {
                found = Some(i);
                found_d2 = d2;
            }
        }
        found
    }
}

/// Great-circle distance (m) from a point to the nearest point of an extent `[w, s, e, n]`, taken
/// as the point clamped into the rectangle (exact enough for city-sized rectangles).
fn distance_to_extent_m(lat: f64, lon: f64, e: &[f64; 4]) -> f64 {
    let nearest = LatLon {
        lat: lat.clamp(e[1], e[3]),
        lon: lon.clamp(e[0], e[2]),
    };
    haversine_m(LatLon { lat, lon }, nearest)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::project::M_PER_DEG_LAT;

    #[test]
    fn distance_to_an_extent_is_zero_inside_and_grows_outside() {
        let e = [-80.5, 25.5, -80.0, 26.0];
        assert_eq!(distance_to_extent_m(25.7, -80.2, &e), 0.0);
        let d = distance_to_extent_m(27.0, -80.2, &e); // 1° north
        assert!((d - M_PER_DEG_LAT).abs() < 1e-6, "{d}");
    }
}
