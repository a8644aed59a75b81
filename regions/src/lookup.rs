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
//!    ([`LocalProjection`]: x = R·Δlon·cos(lat0), y = R·Δlat about the city origin), i.e. the
//!    Voronoi cell that [`export`](crate::export) draws. If that region has refinements
//!    (`parent: Some(..)`), descend: nearest among its children, recursively; the deepest wins.
//!
//! Everything is precomputed in [`RegionIndex::new`]: extents as flat degree arrays, projection
//! constants, centroids as flat metre arrays with each node's children contiguous, and per city a
//! grid over the extent (up to 128 × 128 cells) labelled with the leaf region when the whole grid
//! cell lies in that region's cell. A lookup is then a branch-free scan of the city extents, one
//! grid read and one distance; only points in grid cells that straddle a region border fall back
//! to the exact scan of the K centroids per level. The grid answer is the scan's answer: a cell is
//! labelled only if its four corners descend to the same leaf with every competing centroid at
//! least [`GRID_MARGIN_M2`] farther (in squared metres) — the difference of two squared distances
//! is linear in the point, so its minimum over a rectangle is at a corner, and regions are convex.

use std::collections::HashMap;

use serde::Serialize;

use crate::map::{LatLon, RegionMap};

pub use crate::project::EARTH_RADIUS_M;
use crate::project::{haversine_m, LocalProjection};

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
    /// The city's projection: the same one `export` and the K-means build use, so lookups,
    /// drawn cells and clusters agree to the bit.
    proj: LocalProjection,
    /// Metres per degree of longitude at the origin (only sizes the grid).
    m_per_deg_lon: f64,
    /// Centroid x/y in metres, in layout order; the top-level regions are `0 .. n_top`.
    xs: Vec<f64>,
    ys: Vec<f64>,
    nodes: Vec<Node>,
    n_top: u32,
    /// Vocabulary indices of all this city's lookup-able regions, in map order.
    regions: Vec<usize>,
    grid: Grid,
}

/// Leaf region (layout index) of each cell of a grid over the city extent, or [`Grid::MIXED`].
#[derive(Debug, Clone, Default)]
struct Grid {
    west: f64,
    south: f64,
    /// Grid cells per degree of longitude / latitude.
    per_deg_lon: f64,
    per_deg_lat: f64,
    nx: usize,
    ny: usize,
    /// Row-major, `ny × nx`.
    leaf: Vec<u16>,
}

impl Grid {
    const MIXED: u16 = u16::MAX;
    /// Cells along the longer side of the extent (in metres).
    const MAX_CELLS: usize = 128;
}

/// How much farther (squared metres) every competing centroid must be at a grid cell's corners
/// for the cell to be labelled: far above the rounding of squared distances (~1e-6 m² at 100 km).
pub const GRID_MARGIN_M2: f64 = 1.0;

/// Metres per degree of latitude (R·π/180).
const M_PER_DEG_LAT: f64 = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;

impl CityIndex {
    #[inline]
    fn project(&self, lat: f64, lon: f64) -> (f64, f64) {
        self.proj.to_xy(lat, lon)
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
        let leaf = match self.grid_leaf(lat, lon) {
            Some(leaf) => leaf,
            None => self.descend_leaf(x, y),
        };
        let node = self.nodes[leaf];
        let (dx, dy) = (x - self.xs[leaf], y - self.ys[leaf]);
        Some((node.vocab, (dx * dx + dy * dy).sqrt()))
    }

    /// The grid's label for a point, if its grid cell lies in one region (`None` outside the grid).
    #[inline]
    fn grid_leaf(&self, lat: f64, lon: f64) -> Option<usize> {
        let g = &self.grid;
        let fx = (lon - g.west) * g.per_deg_lon;
        let fy = (lat - g.south) * g.per_deg_lat;
        // Also false for NaN; the east/north edges themselves take the exact path.
        if !(fx >= 0.0 && fy >= 0.0 && fx < g.nx as f64 && fy < g.ny as f64) {
            return None;
        }
        let leaf = *g.leaf.get(fy as usize * g.nx + fx as usize)?;
        (leaf != Grid::MIXED).then_some(leaf as usize)
    }

    /// Exact descent: leaf layout index of the nearest centroid per level.
    #[inline]
    fn descend_leaf(&self, x: f64, y: f64) -> usize {
        let (mut start, mut len) = (0usize, self.n_top as usize);
        loop {
            let (i, _) = self.nearest(x, y, start, len);
            let node = self.nodes[i];
            if node.n_children == 0 {
                return i;
            }
            start = node.first_child as usize;
            len = node.n_children as usize;
        }
    }

    /// Exact descent with its margin: (leaf layout index, smallest gap between the best and second-best squared
    /// distance over the levels — infinite where a level has one region).
    #[inline]
    fn descend(&self, x: f64, y: f64) -> (usize, f64) {
        let (mut start, mut len) = (0usize, self.n_top as usize);
        let mut gap = f64::INFINITY;
        loop {
            let (i, d2) = self.nearest(x, y, start, len);
            if len > 1 {
                let second = (start..start + len)
                    .filter(|&j| j != i)
                    .map(|j| (x - self.xs[j]).powi(2) + (y - self.ys[j]).powi(2))
                    .fold(f64::INFINITY, f64::min);
                gap = gap.min(second - d2);
            }
            let node = self.nodes[i];
            if node.n_children == 0 {
                return (i, gap);
            }
            start = node.first_child as usize;
            len = node.n_children as usize;
        }
    }

    /// Label the grid over `extent` (`[w, s, e, n]`, finite, non-empty).
    fn build_grid(&mut self, e: [f64; 4]) {
        if self.n_top == 0 || self.nodes.len() >= Grid::MIXED as usize {
            return;
        }
        let (w_m, h_m) = (
            (e[2] - e[0]) * self.m_per_deg_lon.abs(),
            (e[3] - e[1]) * M_PER_DEG_LAT,
        );
        if !(w_m > 0.0 && h_m > 0.0) {
            return;
        }
        let longer = w_m.max(h_m);
        let nx =
            ((w_m / longer * Grid::MAX_CELLS as f64).ceil() as usize).clamp(1, Grid::MAX_CELLS);
        let ny =
            ((h_m / longer * Grid::MAX_CELLS as f64).ceil() as usize).clamp(1, Grid::MAX_CELLS);
        // Corner (i, j) of the grid, descended exactly.
        let corner = |i: usize, j: usize| {
            let lon = e[0] + (e[2] - e[0]) * i as f64 / nx as f64;
            let lat = e[1] + (e[3] - e[1]) * j as f64 / ny as f64;
            let (x, y) = self.project(lat, lon);
            self.descend(x, y)
        };
        let corners: Vec<(usize, f64)> = (0..=ny)
            .flat_map(|j| (0..=nx).map(move |i| (i, j)))
            .map(|(i, j)| corner(i, j))
            .collect();
        let at = |i: usize, j: usize| corners[j * (nx + 1) + i];
        let mut leaf = vec![Grid::MIXED; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let c = [at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1)];
                let same = c.iter().all(|&(l, _)| l == c[0].0);
                let clear = c.iter().all(|&(_, gap)| gap > GRID_MARGIN_M2);
                if same && clear {
                    leaf[j * nx + i] = c[0].0 as u16;
                }
            }
        }
        self.grid = Grid {
            west: e[0],
            south: e[1],
            per_deg_lon: nx as f64 / (e[2] - e[0]),
            per_deg_lat: ny as f64 / (e[3] - e[1]),
            nx,
            ny,
            leaf,
        };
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
    /// City extents (degrees), one array per side for a branch-free scan. A city that can never
    /// match (bad extent, no usable region) has an empty rectangle: west = +inf, east = -inf.
    west: Vec<f64>,
    south: Vec<f64>,
    east: Vec<f64>,
    north: Vec<f64>,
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
        const EMPTY: [f64; 4] = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut cities = Vec::with_capacity(map.cities.len());
        let (mut west, mut south, mut east, mut north) = (vec![], vec![], vec![], vec![]);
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
            west.push(ext[0]);
            south.push(ext[1]);
            east.push(ext[2]);
            north.push(ext[3]);
            cities.push(city);
        }
        Self {
            map: map.clone(),
            west,
            south,
            east,
            north,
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
        for i in 0..self.cities.len() {
            let e = [self.west[i], self.south[i], self.east[i], self.north[i]];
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
    /// # use anyd_regions::{lookup::RegionIndex, map::RegionMap};
    /// let map = RegionMap::from_json(include_str!("../../data/regions.json")).unwrap();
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
        let n = self.cities.len();
        let (w, s, e, no) = (
            &self.west[..n],
            &self.south[..n],
            &self.east[..n],
            &self.north[..n],
        );
        let mut found: Option<usize> = None;
        let mut found_d2 = f64::NAN; // computed only when a second city contains the point
        for start in (0..n).step_by(64) {
            let end = (start + 64).min(n);
            // Branch-free: a bit per city of this chunk (random points defeat branch prediction).
            let mut mask = 0u64;
            for i in start..end {
                let inside = (lon >= w[i]) & (lat >= s[i]) & (lon <= e[i]) & (lat <= no[i]);
                mask |= (inside as u64) << (i - start);
            }
            while mask != 0 {
                let i = start + mask.trailing_zeros() as usize;
                mask &= mask - 1;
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
    let nearest = LatLon {
        lat: lat.clamp(e[1], e[3]),
        lon: lon.clamp(e[0], e[2]),
    };
    haversine_m(LatLon { lat, lon }, nearest)
}

/// Lay out one city's regions as a tree with contiguous siblings (breadth-first).
fn build_city(city: &crate::map::City, vocab_index: &HashMap<String, usize>) -> CityIndex {
    let lat0 = city.origin.lat;
    let lon0 = city.origin.lon;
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
        proj: LocalProjection::new(city.origin),
        m_per_deg_lon,
        xs: Vec::new(),
        ys: Vec::new(),
        nodes: Vec::new(),
        n_top: 0,
        regions: Vec::new(),
        grid: Grid::default(),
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
    use crate::map::Region;
    use rand::{Rng, SeedableRng};

    /// The grid fast path answers exactly what the exact descent answers, and labels most cells.
    #[test]
    fn grid_agrees_with_the_exact_descent() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(4);
        let mut map = RegionMap::example();
        let e = map.cities[0].extent;
        let point = |rng: &mut rand_xoshiro::Xoshiro256PlusPlus| LatLon {
            lat: rng.gen_range(e.south..e.north),
            lon: rng.gen_range(e.west..e.east),
        };
        let mut regions: Vec<Region> = (0..10)
            .map(|i| Region {
                id: format!("MIA-{i}"),
                parent: None,
                centroid: point(&mut rng),
                points: 1,
            })
            .collect();
        for j in 0..3 {
            regions.push(Region {
                id: format!("MIA-4.{j}"),
                parent: Some("MIA-4".into()),
                centroid: point(&mut rng),
                points: 1,
            });
        }
        map.vocabulary = regions.iter().map(|r| r.id.clone()).collect();
        map.cities[0].regions = regions;
        let index = RegionIndex::new(&map);
        let city = &index.cities[0];
        let labelled = city.grid.leaf.iter().filter(|&&l| l != Grid::MIXED).count();
        assert!(
            labelled * 10 > city.grid.leaf.len() * 8,
            "{labelled} of {}",
            city.grid.leaf.len()
        );
        let mut via_grid = 0;
        for _ in 0..200_000 {
            let p = point(&mut rng);
            let (x, y) = city.project(p.lat, p.lon);
            let exact = city.descend_leaf(x, y);
            if let Some(leaf) = city.grid_leaf(p.lat, p.lon) {
                assert_eq!(leaf, exact, "{p:?}");
                via_grid += 1;
            }
            assert_eq!(
                index.lookup(p.lat, p.lon).unwrap().region,
                city.nodes[exact].vocab
            );
        }
        assert!(via_grid > 150_000, "{via_grid}");
        // Corners and edges of the extent, where the grid index is clamped or absent.
        for (lat, lon) in [
            (e.south, e.west),
            (e.north, e.east),
            (e.north, e.west),
            (e.south, e.east),
        ] {
            let (x, y) = city.project(lat, lon);
            let exact = city.nodes[city.descend_leaf(x, y)].vocab;
            assert_eq!(index.lookup(lat, lon).unwrap().region, exact);
        }
    }

    #[test]
    fn distance_to_an_extent_is_zero_inside_and_grows_outside() {
        let e = [-80.5, 25.5, -80.0, 26.0];
        assert_eq!(distance_to_extent_m(25.7, -80.2, &e), 0.0);
        let d = distance_to_extent_m(27.0, -80.2, &e); // 1° north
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
