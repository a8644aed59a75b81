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

use crate::map::RegionMap;

/// Result of a lookup.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionHit {
    /// Index into `RegionMap::cities`.
    pub city: usize,
    /// Index into `RegionMap::vocabulary`: the model's region input `g`.
    pub region: usize,
    /// Distance from the query point to the region's centroid, metres.
    pub distance_m: f64,
    /// True when the point was outside every city and the nearest city within a radius was used.
    pub fallback: bool,
}

/// A lookup structure built once from a region map.
#[derive(Debug, Clone)]
pub struct RegionIndex {
    map: RegionMap,
}

impl RegionIndex {
    pub fn new(map: &RegionMap) -> Self {
        Self { map: map.clone() }
    }
    pub fn map(&self) -> &RegionMap {
        &self.map
    }
    pub fn vocabulary(&self) -> &[String] {
        &self.map.vocabulary
    }
    pub fn city_code(&self, hit: &RegionHit) -> &str {
        &self.map.cities[hit.city].code
    }
    pub fn region_id(&self, hit: &RegionHit) -> &str {
        &self.map.vocabulary[hit.region]
    }
    pub fn lookup(&self, _lat: f64, _lon: f64) -> Option<RegionHit> {
        unimplemented!("regions lookup: being implemented")
    }
    pub fn lookup_within(&self, _lat: f64, _lon: f64, _within_m: f64) -> Option<RegionHit> {
        unimplemented!("regions lookup: being implemented")
    }
    pub fn city_region(&self, _code: &str) -> Option<RegionHit> {
        unimplemented!("regions lookup: being implemented")
    }
}
