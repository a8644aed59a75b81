//! `RegionIndex` against hand-built maps: known points, outside, fallback radius, overlapping
//! cities, refined regions, retired ids, and a property test that no f64 input panics.

use anyd_regions::{
    haversine_m, City, Extent, LatLon, LocalProjection, Region, RegionIndex, RegionMap,
};
use proptest::prelude::*;

fn region(id: &str, parent: Option<&str>, lat: f64, lon: f64) -> Region {
    Region {
        id: id.to_string(),
        parent: parent.map(str::to_string),
        centroid: LatLon { lat, lon },
        points: 10,
        sites: Vec::new(),
    }
}

fn city(code: &str, extent: Extent, origin: LatLon, regions: Vec<Region>) -> City {
    let mut c = RegionMap::example().cities.remove(0);
    c.code = code.to_string();
    c.name = code.to_string();
    c.extent = extent;
    c.origin = origin;
    c.k = regions.iter().filter(|r| r.parent.is_none()).count();
    c.regions = regions;
    c
}

/// A map of the given cities with the vocabulary in city/region order.
fn map_of(cities: Vec<City>) -> RegionMap {
    let mut map = RegionMap::example();
    map.vocabulary = cities
        .iter()
        .flat_map(|c| c.regions.iter().map(|r| r.id.clone()))
        .collect();
    map.cities = cities;
    map
}

/// Miami with three top-level regions in a row west → east.
fn miami() -> City {
    city(
        "MIA",
        Extent {
            west: -80.5,
            south: 25.5,
            east: -80.0,
            north: 26.0,
        },
        LatLon {
            lat: 25.75,
            lon: -80.25,
        },
        vec![
            region("MIA-0", None, 25.75, -80.4),
            region("MIA-1", None, 25.75, -80.25),
            region("MIA-2", None, 25.75, -80.1),
        ],
    )
}

fn washington() -> City {
    city(
        "WAS",
        Extent {
            west: -77.12,
            south: 38.8,
            east: -76.9,
            north: 39.0,
        },
        LatLon {
            lat: 38.9,
            lon: -77.01,
        },
        vec![
            region("WAS-0", None, 38.95, -77.01),
            region("WAS-1", None, 38.85, -77.01),
        ],
    )
}

#[test]
fn known_points_land_in_known_regions() {
    let map = map_of(vec![miami(), washington()]);
    let index = RegionIndex::new(&map);
    let cases = [
        (25.76, -80.45, "MIA", "MIA-0"),
        (25.60, -80.26, "MIA", "MIA-1"),
        (25.99, -80.01, "MIA", "MIA-2"),
        (38.99, -77.0, "WAS", "WAS-0"),
        (38.81, -77.1, "WAS", "WAS-1"),
    ];
    for (lat, lon, code, id) in cases {
        let hit = index
            .lookup(lat, lon)
            .unwrap_or_else(|| panic!("{lat},{lon}"));
        assert_eq!(index.city_code(&hit), code, "{lat},{lon}");
        assert_eq!(index.region_id(&hit), id, "{lat},{lon}");
        assert_eq!(index.vocabulary()[hit.region], id);
        assert!(!hit.fallback);
    }
    // Vocabulary index is the position in the map's vocabulary, across cities.
    let hit = index.lookup(38.81, -77.1).unwrap();
    assert_eq!(hit.region, 4);
    assert_eq!(hit.city, 1);
}

#[test]
fn distance_is_projected_distance_to_the_centroid() {
    let map = map_of(vec![miami()]);
    let index = RegionIndex::new(&map);
    let (lat, lon) = (25.8, -80.23);
    let hit = index.lookup(lat, lon).unwrap();
    assert_eq!(index.region_id(&hit), "MIA-1");
    let proj = LocalProjection::new(map.cities[0].origin);
    let (x, y) = proj.to_xy(lat, lon);
    let (cx, cy) = proj.to_xy(25.75, -80.25);
    let expected = ((x - cx).powi(2) + (y - cy).powi(2)).sqrt();
    assert!(
        (hit.distance_m - expected).abs() < 1e-6,
        "{}",
        hit.distance_m
    );
    // And it is close to the great-circle distance (within 1%) at city scale.
    let gc = haversine_m(
        LatLon { lat, lon },
        LatLon {
            lat: 25.75,
            lon: -80.25,
        },
    );
    assert!((hit.distance_m - gc).abs() / gc < 0.01);
}

#[test]
fn extent_edges_are_inside_and_just_beyond_is_outside() {
    let index = RegionIndex::new(&map_of(vec![miami()]));
    assert!(index.lookup(25.5, -80.5).is_some());
    assert!(index.lookup(26.0, -80.0).is_some());
    assert!(index.lookup(26.000001, -80.2).is_none());
    assert!(index.lookup(25.7, -79.999999).is_none());
}

#[test]
fn outside_every_city_is_none() {
    let index = RegionIndex::new(&map_of(vec![miami(), washington()]));
    for (lat, lon) in [(40.7, -74.0), (0.0, 0.0), (-33.9, 151.2), (90.0, 180.0)] {
        assert_eq!(index.lookup(lat, lon), None, "{lat},{lon}");
        assert_eq!(index.lookup_within(lat, lon, 1_000.0), None, "{lat},{lon}");
    }
}

#[test]
fn fallback_picks_the_nearest_city_within_the_radius() {
    let index = RegionIndex::new(&map_of(vec![miami(), washington()]));
    // 0.02° of latitude (~2.2 km) south of Miami's extent.
    let (lat, lon) = (25.48, -80.11);
    assert!(index.lookup(lat, lon).is_none());
    assert!(index.lookup_within(lat, lon, 2_000.0).is_none());
    let hit = index.lookup_within(lat, lon, 2_300.0).unwrap();
    assert!(hit.fallback);
    assert_eq!(index.city_code(&hit), "MIA");
    assert_eq!(index.region_id(&hit), "MIA-2");
    // Inside a city, lookup_within is exactly lookup.
    assert_eq!(
        index.lookup_within(25.7, -80.3, 50_000.0),
        index.lookup(25.7, -80.3)
    );
    // Negative / NaN radius: no fallback.
    assert!(index.lookup_within(lat, lon, -1.0).is_none());
    assert!(index.lookup_within(lat, lon, f64::NAN).is_none());
    // Infinite radius: always the nearest city.
    let far = index.lookup_within(40.7, -74.0, f64::INFINITY).unwrap();
    assert_eq!(index.city_code(&far), "WAS");
}

#[test]
fn overlapping_cities_pick_the_nearest_origin() {
    // Two cities whose extents overlap on lon -80.3 .. -80.2.
    let west = city(
        "AAA",
        Extent {
            west: -80.5,
            south: 25.5,
            east: -80.2,
            north: 26.0,
        },
        LatLon {
            lat: 25.75,
            lon: -80.35,
        },
        vec![region("AAA-0", None, 25.75, -80.35)],
    );
    let east = city(
        "BBB",
        Extent {
            west: -80.3,
            south: 25.5,
            east: -80.0,
            north: 26.0,
        },
        LatLon {
            lat: 25.75,
            lon: -80.15,
        },
        vec![region("BBB-0", None, 25.75, -80.15)],
    );
    let forward = RegionIndex::new(&map_of(vec![west.clone(), east.clone()]));
    let reverse = RegionIndex::new(&map_of(vec![east, west]));
    for (lat, lon, code) in [
        (25.7, -80.29, "AAA"),
        (25.7, -80.26, "AAA"),
        (25.7, -80.24, "BBB"),
        (25.7, -80.21, "BBB"),
    ] {
        for index in [&forward, &reverse] {
            let hit = index.lookup(lat, lon).unwrap();
            assert_eq!(index.city_code(&hit), code, "{lat},{lon}");
        }
    }
}

#[test]
fn refined_regions_descend_to_the_deepest() {
    let mut mia = miami();
    // MIA-1 split north/south; MIA-1.0 (north) split again east/west.
    mia.regions.extend([
        region("MIA-1.0", Some("MIA-1"), 25.85, -80.25),
        region("MIA-1.1", Some("MIA-1"), 25.65, -80.25),
        region("MIA-1.0.0", Some("MIA-1.0"), 25.85, -80.28),
        region("MIA-1.0.1", Some("MIA-1.0"), 25.85, -80.22),
    ]);
    let map = map_of(vec![mia]);
    let index = RegionIndex::new(&map);
    let id_at = |lat, lon| {
        index
            .region_id(&index.lookup(lat, lon).unwrap())
            .to_string()
    };
    assert_eq!(id_at(25.6, -80.25), "MIA-1.1");
    assert_eq!(id_at(25.9, -80.29), "MIA-1.0.0");
    assert_eq!(id_at(25.9, -80.21), "MIA-1.0.1");
    // Top-level assignment still comes first: this point is nearer MIA-1.0.1's centroid than
    // MIA-2's, but it is in MIA-2's top-level cell.
    assert_eq!(id_at(25.85, -80.17), "MIA-2");
    // Parent ids are never returned once refined.
    for lat in [25.51, 25.6, 25.75, 25.9, 25.99] {
        let id = id_at(lat, -80.25);
        assert!(id != "MIA-1" && id != "MIA-1.0", "{id}");
    }
    // The regions of the city include parents (a lookup descends through them).
    assert_eq!(index.regions_of(0).len(), 7);
}

#[test]
fn retired_ids_are_never_returned() {
    let mut mia = miami();
    let retired = mia.regions.pop().unwrap(); // MIA-2 gone, its id kept in the vocabulary
    mia.retired.push(retired.id.clone());
    let mut map = map_of(vec![mia]);
    map.vocabulary.push(retired.id);
    assert!(map.check_vocabulary().is_ok());
    let index = RegionIndex::new(&map);
    let hit = index.lookup(25.75, -80.01).unwrap();
    assert_eq!(index.region_id(&hit), "MIA-1");
    assert_eq!(index.vocabulary().len(), 3);
}

#[test]
fn city_region_is_the_region_of_the_origin() {
    let index = RegionIndex::new(&map_of(vec![miami(), washington()]));
    let hit = index.city_region("MIA").unwrap();
    assert_eq!(index.region_id(&hit), "MIA-1");
    assert!(hit.distance_m < 1e-6);
    let hit = index.city_region("WAS").unwrap();
    assert_eq!(hit.city, 1);
    assert!(index.region_id(&hit).starts_with("WAS-"));
    assert!(index.city_region("NYC").is_none());
    assert_eq!(index.city_index("WAS"), Some(1));
    assert_eq!(index.region_index("WAS-1"), Some(4));
}

#[test]
fn lookup_many_answers_each_point_in_order() {
    let index = RegionIndex::new(&map_of(vec![miami(), washington()]));
    let points = [
        (25.76, -80.45),
        (f64::NAN, 1.0),
        (38.99, -77.0),
        (40.7, -74.0),
    ];
    let hits = index.lookup_many(&points);
    assert_eq!(hits.len(), points.len());
    for (hit, &(lat, lon)) in hits.iter().zip(&points) {
        assert_eq!(*hit, index.lookup(lat, lon));
    }
    assert!(hits[0].is_some() && hits[1].is_none() && hits[2].is_some() && hits[3].is_none());
}

#[test]
fn degenerate_maps_do_not_panic() {
    // A city without regions, one with NaN extent, one whose only region has a missing parent.
    let mut empty = miami();
    empty.regions.clear();
    let mut nan = washington();
    nan.extent.west = f64::NAN;
    let mut orphan = miami();
    orphan.code = "ORP".into();
    orphan.regions = vec![region("ORP-0.0", Some("ORP-0"), 25.7, -80.2)];
    let map = map_of(vec![empty, nan, orphan]);
    let index = RegionIndex::new(&map);
    assert!(index.lookup(25.7, -80.2).is_none());
    assert!(index.lookup(38.9, -77.0).is_none());
    assert!(index.lookup_within(25.7, -80.2, 1e9).is_none());
    assert!(index.city_region("MIA").is_none());
}

fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        any::<f64>(),
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(f64::MIN_POSITIVE / 2.0), // subnormal
        Just(-0.0),
        Just(f64::MAX),
        -90.0f64..90.0,
        -180.0f64..180.0,
        25.5f64..26.0,
        -80.5f64..-80.0,
    ]
}

/// One index for all proptest cases: building it (grids included) per case would dominate.
fn proptest_index() -> &'static RegionIndex {
    static INDEX: std::sync::OnceLock<RegionIndex> = std::sync::OnceLock::new();
    INDEX.get_or_init(|| {
        let mut mia = miami();
        mia.regions
            .push(region("MIA-1.0", Some("MIA-1"), 25.8, -80.25));
        mia.regions
            .push(region("MIA-1.1", Some("MIA-1"), 25.7, -80.25));
        RegionIndex::new(&map_of(vec![mia, washington()]))
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(10_000))]

    #[test]
    fn lookup_never_panics_on_any_f64(lat in any_f64(), lon in any_f64(), r in any_f64()) {
        let index = proptest_index();
        let valid = (-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon);
        let hit = index.lookup(lat, lon);
        let near = index.lookup_within(lat, lon, r);
        if !valid {
            prop_assert!(hit.is_none() && near.is_none());
        }
        if let Some(h) = hit {
            prop_assert!(h.distance_m.is_finite() && h.distance_m >= 0.0);
            prop_assert!(!h.fallback);
            prop_assert_eq!(near, Some(h));
            let ext = index.map().cities[h.city].extent;
            prop_assert!(ext.contains(lat, lon));
        }
        if let Some(n) = near {
            prop_assert!(n.distance_m.is_finite());
        }
        let _ = index.lookup_in_city(0, lat, lon);
        let _ = index.lookup_in_city(usize::MAX, lat, lon);
        let _ = index.lookup_many(&[(lat, lon), (lon, lat)]);
    }
}

#[test]
fn city_region_is_the_city_level_id_where_the_map_has_one() {
    let mut map = map_of(vec![miami(), washington()]);
    // Old map (no city-level ids): the region nearest the origin, flagged as not city-level.
    let old = RegionIndex::new(&map);
    let hit = old.city_region("MIA").unwrap();
    assert_eq!(old.region_id(&hit), "MIA-1");
    assert!(!old.is_city_level(&hit) && !old.has_city_level_ids());
    // With the codes in the vocabulary: the city-level id, at distance 0.
    map.vocabulary.push("MIA".into());
    map.vocabulary.push("WAS".into());
    assert!(map.check_vocabulary().is_ok());
    let index = RegionIndex::new(&map);
    assert!(index.has_city_level_ids());
    let hit = index.city_region("WAS").unwrap();
    assert_eq!(index.region_id(&hit), "WAS");
    assert_eq!(hit.region, map.vocabulary.len() - 1);
    assert_eq!((hit.city, hit.distance_m, hit.fallback), (1, 0.0, false));
    assert!(index.is_city_level(&hit));
    // A lookup never returns a city-level id: it is nobody's cell.
    let hit = index.lookup(25.76, -80.19).unwrap();
    assert!(index.region_id(&hit).starts_with("MIA-") && !index.is_city_level(&hit));
    assert!(index.city_region("NYC").is_none());
}

#[test]
fn a_vocabulary_id_of_no_city_is_refused() {
    let mut map = map_of(vec![miami()]);
    map.vocabulary.push("NYC".into());
    let err = map.check_vocabulary().unwrap_err();
    assert!(err.contains("\"NYC\" belongs to no city"), "{err}");
}

/// Splitmix64: reproducible points without a dependency the crate's lean build lacks.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The answer of a lookup written from its definition, without the index: the first city in map
/// order whose extent contains the point, replaced by a later one only if its origin is strictly
/// nearer (each city in its own projection); then the nearest top-level centroid, and the nearest
/// child per level below it, a tie going to the earlier region in map order. Returns (city,
/// vocabulary index, distance), with the index's arithmetic so distances agree to the bit.
fn brute_force(map: &RegionMap, lat: f64, lon: f64) -> Option<(usize, usize, f64)> {
    if !((-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon)) {
        return None;
    }
    let mut city: Option<(usize, f64)> = None;
    for (i, c) in map.cities.iter().enumerate() {
        if !c.extent.contains(lat, lon) {
            continue;
        }
        let (x, y) = LocalProjection::new(c.origin).to_xy(lat, lon);
        let d2 = x * x + y * y;
        if city.is_none_or(|(_, best)| d2 < best) {
            city = Some((i, d2));
        }
    }
    brute_force_in_city(map, city?.0, lat, lon)
}

fn brute_force_in_city(
    map: &RegionMap,
    city: usize,
    lat: f64,
    lon: f64,
) -> Option<(usize, usize, f64)> {
    let c = &map.cities[city];
    let proj = LocalProjection::new(c.origin);
    let (x, y) = proj.to_xy(lat, lon);
    let d2 = |r: &Region| {
        let (cx, cy) = proj.to_xy(r.centroid.lat, r.centroid.lon);
        let (dx, dy) = (x - cx, y - cy);
        dx * dx + dy * dy
    };
    let mut parent: Option<&str> = None;
    let mut found: Option<&Region> = None;
    loop {
        let mut best: Option<(&Region, f64)> = None;
        for r in c.regions.iter().filter(|r| r.parent.as_deref() == parent) {
            let d = d2(r);
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((r, d));
            }
        }
        let Some((r, _)) = best else { break };
        found = Some(r);
        parent = Some(&r.id);
    }
    let r = found?;
    let index = map.vocabulary.iter().position(|v| *v == r.id)?;
    Some((city, index, d2(r).sqrt()))
}

/// Points where the index has to be exact: on and beside every perpendicular bisector of two
/// sibling centroids (from 1e-9 m to 2 m off it, inside and beyond the grid's margin), on and
/// beside the extent edges, and on the lines of the 1° and 1/8° world grid through each extent.
fn hard_points(map: &RegionMap, rng: &mut Rng) -> Vec<(f64, f64)> {
    let mut points = Vec::new();
    for c in &map.cities {
        let proj = LocalProjection::new(c.origin);
        let e = c.extent;
        for a in &c.regions {
            for b in c
                .regions
                .iter()
                .filter(|b| b.parent == a.parent && b.id > a.id)
            {
                let (ax, ay) = proj.to_xy(a.centroid.lat, a.centroid.lon);
                let (bx, by) = proj.to_xy(b.centroid.lat, b.centroid.lon);
                let (mx, my) = ((ax + bx) / 2.0, (ay + by) / 2.0);
                let len = ((bx - ax).powi(2) + (by - ay).powi(2)).sqrt();
                let (ux, uy) = ((bx - ax) / len, (by - ay) / len);
                for _ in 0..40 {
                    let t = rng.uniform(-30_000.0, 30_000.0);
                    for off in [
                        0.0, 1e-9, -1e-9, 1e-6, -1e-6, 1e-3, -1e-3, 0.5, -0.5, 2.0, -2.0,
                    ] {
                        let p = proj.to_latlon(mx - uy * t + ux * off, my + ux * t + uy * off);
                        points.push((p.lat, p.lon));
                    }
                }
            }
        }
        for _ in 0..200 {
            let (lat, lon) = (rng.uniform(e.south, e.north), rng.uniform(e.west, e.east));
            for d in [0.0, 1e-12, -1e-12, 1e-7] {
                points.extend([
                    (e.south - d, lon),
                    (e.north + d, lon),
                    (lat, e.west - d),
                    (lat, e.east + d),
                ]);
            }
        }
        for k in 0..=80 {
            let lat = (e.south * 8.0).floor() / 8.0 + k as f64 / 8.0;
            let lon = (e.west * 8.0).floor() / 8.0 + k as f64 / 8.0;
            for d in [0.0, 1e-12, -1e-12] {
                points.push((lat + d, rng.uniform(e.west, e.east)));
                points.push((rng.uniform(e.south, e.north), lon + d));
            }
        }
    }
    points
}

/// Random points in and around every city (its extent grown by half on each side) and anywhere.
fn random_points(map: &RegionMap, rng: &mut Rng, per_city: usize) -> Vec<(f64, f64)> {
    let mut points = Vec::new();
    for c in &map.cities {
        let e = c.extent;
        let (dlat, dlon) = ((e.north - e.south) / 2.0, (e.east - e.west) / 2.0);
        for _ in 0..per_city {
            points.push((
                rng.uniform(e.south - dlat, e.north + dlat),
                rng.uniform(e.west - dlon, e.east + dlon),
            ));
        }
    }
    for _ in 0..per_city {
        points.push((rng.uniform(-90.0, 90.0), rng.uniform(-180.0, 180.0)));
    }
    points
}

fn assert_index_is_brute_force(map: &RegionMap, points: &[(f64, f64)]) {
    let index = RegionIndex::new(map);
    let (mut inside, mut near_border) = (0, 0);
    for &(lat, lon) in points {
        let want = brute_force(map, lat, lon);
        let got = index
            .lookup(lat, lon)
            .map(|h| (h.city, h.region, h.distance_m));
        assert_eq!(got, want, "lookup({lat}, {lon})");
        inside += usize::from(got.is_some());
        for city in 0..map.cities.len() {
            let got = index
                .lookup_in_city(city, lat, lon)
                .map(|h| (h.city, h.region, h.distance_m));
            let want = if (-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon) {
                brute_force_in_city(map, city, lat, lon)
            } else {
                None
            };
            assert_eq!(got, want, "lookup_in_city({city}, {lat}, {lon})");
        }
        // Second-nearest top-level centroid within 1 m of the nearest's distance: a border point.
        if let Some((city, _, _)) = want {
            let c = &map.cities[city];
            let proj = LocalProjection::new(c.origin);
            let (x, y) = proj.to_xy(lat, lon);
            let mut d: Vec<f64> = c
                .regions
                .iter()
                .filter(|r| r.parent.is_none())
                .map(|r| {
                    let (cx, cy) = proj.to_xy(r.centroid.lat, r.centroid.lon);
                    ((x - cx).powi(2) + (y - cy).powi(2)).sqrt()
                })
                .collect();
            d.sort_by(f64::total_cmp);
            near_border += usize::from(d.len() > 1 && d[1] - d[0] < 1.0);
        }
    }
    // Both kinds are there: the test would not notice a grid that is wrong only on borders.
    assert!(inside > points.len() / 5, "{inside} of {}", points.len());
    assert!(near_border > 1000, "{near_border}");
}

#[test]
fn lookup_is_the_brute_force_nearest_centroid_on_the_embedded_map() {
    let map = RegionMap::from_json(include_str!("../../data/regions.json")).unwrap();
    let mut rng = Rng(35);
    let mut points = random_points(&map, &mut rng, 20_000);
    points.extend(hard_points(&map, &mut rng));
    assert_index_is_brute_force(&map, &points);
}

#[test]
fn lookup_is_the_brute_force_nearest_centroid_with_many_regions_refinements_and_overlaps() {
    // Three overlapping cities (one inside another) with 12 top-level regions each, two of them
    // refined twice, and a far city whose extent straddles a 1° line.
    let mut rng = Rng(36);
    let mut cities = Vec::new();
    let specs = [
        ("AAA", [-80.5, 25.5, -80.0, 26.0]),
        ("BBB", [-80.2, 25.7, -79.6, 26.1]),
        ("CCC", [-80.35, 25.6, -80.15, 25.8]),
        ("DDD", [10.9, 47.9, 11.4, 48.3]),
    ];
    for (code, [w, s, e, n]) in specs {
        let extent = Extent {
            west: w,
            south: s,
            east: e,
            north: n,
        };
        let origin = LatLon {
            lat: (s + n) / 2.0,
            lon: (w + e) / 2.0,
        };
        let mut regions: Vec<Region> = (0..12)
            .map(|j| {
                region(
                    &format!("{code}-{j}"),
                    None,
                    rng.uniform(s, n),
                    rng.uniform(w, e),
                )
            })
            .collect();
        for parent in [format!("{code}-3"), format!("{code}-7")] {
            for j in 0..4 {
                let id = format!("{parent}.{j}");
                regions.push(region(
                    &id,
                    Some(&parent),
                    rng.uniform(s, n),
                    rng.uniform(w, e),
                ));
                for k in 0..3 {
                    let child = format!("{id}.{k}");
                    regions.push(region(
                        &child,
                        Some(&id),
                        rng.uniform(s, n),
                        rng.uniform(w, e),
                    ));
                }
            }
        }
        cities.push(city(code, extent, origin, regions));
    }
    let map = map_of(cities);
    let mut points = random_points(&map, &mut rng, 30_000);
    points.extend(hard_points(&map, &mut rng));
    assert_index_is_brute_force(&map, &points);
}
