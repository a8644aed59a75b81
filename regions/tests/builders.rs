//! The map builders of `anyd regions build --builder` (issue 36) on synthetic traces: the sweep
//! builder applies `sweep`'s criterion, speed-cells draws its regions where the driving changes
//! rather than where the traces are dense, and the default stays the paper's K-means.

use std::fmt::Write as _;
use std::path::Path;
use std::sync::LazyLock;

use anyd_regions::{
    best_k, build, sweep, BuildOptions, Builder, CityTable, Features, LocalProjection, RegionIndex,
    SpeedCells, SweepOptions,
};

/// The library's own city table (`data/cities.toml`); every trace here is Miami's.
fn cities() -> CityTable {
    CityTable::load(&anyd_io::default_data_dir().join("cities.toml")).unwrap()
}

/// Metres → degrees about Miami's centre, by the map's own projection.
fn latlon(x: f64, y: f64) -> (f64, f64) {
    static MIAMI: LazyLock<LocalProjection> =
        LazyLock::new(|| LocalProjection::new(cities().get("MIA").unwrap().center));
    let p = MIAMI.to_latlon(x, y);
    (p.lat, p.lon)
}

/// Four blobs of 150 untimed points, 3 km apart (a deterministic spiral of up to 300 m).
fn blobs() -> String {
    let mut text = String::from("lat,lon\n");
    for (cx, cy) in [
        (-3000.0, -3000.0),
        (3000.0, -3000.0),
        (-3000.0, 3000.0),
        (3000.0, 3000.0),
    ] {
        for i in 0..150 {
            let (a, r) = (i as f64 * 2.4, 300.0 * (i as f64 / 150.0).sqrt());
            let (lat, lon) = latlon(cx + r * a.cos(), cy + r * a.sin());
            writeln!(text, "{lat},{lon}").unwrap();
        }
    }
    text
}

/// Timed tracks along 12 east-west streets 150 m apart, one point every 2 s, in bands 1.5 km
/// wide: per band its west edge (m), speed (m/s) and how many tracks drive each street.
fn banded_tracks(bands: &[(f64, f64, usize)]) -> String {
    let mut text = String::from("time,lat,lon,track\n");
    let mut track = 0;
    for street in 0..12 {
        let y = -825.0 + street as f64 * 150.0;
        for &(x0, v, copies) in bands {
            for copy in 0..copies {
                let (mut x, mut t) = (x0 + 5.0 + copy as f64 * 3.0, 0.0);
                while x < x0 + 1500.0 {
                    let (lat, lon) = latlon(x, y);
                    writeln!(text, "{t},{lat},{lon},{track}").unwrap();
                    x += 2.0 * v;
                    t += 2.0;
                }
                track += 1;
            }
        }
    }
    text
}

/// Slow (6 m/s) west of x = 0 and fast (18 m/s) east of it over x in [-1500, 1500] m, three times
/// as many tracks in the west: where the traces are dense says nothing of where the driving changes.
fn two_speeds() -> String {
    banded_tracks(&[(-1500.0, 6.0, 3), (0.0, 18.0, 1)])
}

/// Three bands over x in [-2250, 2250] m: slow (6 m/s) in the west and the east, fast (18 m/s) in
/// the middle.
fn slow_fast_slow() -> String {
    banded_tracks(&[(-2250.0, 6.0, 1), (-750.0, 18.0, 1), (750.0, 6.0, 1)])
}

/// `make` (speed-cells or a builder on its cells) with two speed classes.
fn two_classes(make: fn(SpeedCells) -> Builder) -> BuildOptions {
    BuildOptions {
        builder: make(SpeedCells {
            classes: 2,
            ..SpeedCells::default()
        }),
        ..BuildOptions::default()
    }
}

fn setup(csv: &str) -> (tempfile::TempDir, CityTable) {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("MIA")).unwrap();
    std::fs::write(dir.path().join("MIA/t.csv"), csv).unwrap();
    (dir, cities())
}

#[test]
fn kmeans_sweep_builds_the_k_that_sweep_picks() {
    let (dir, table) = setup(&blobs());
    let ks = vec![2, 3, 4, 5, 6];
    let opts = BuildOptions {
        builder: Builder::KMeansSweep {
            ks: ks.clone(),
            silhouette_sample: 2000,
        },
        ..BuildOptions::default()
    };
    let out = build(&table, dir.path(), &opts, None).unwrap();
    assert_eq!(out.map.cities[0].k, 4, "four blobs, four regions");
    let chosen = &out.chosen_k[0];
    assert_eq!((chosen.city.as_str(), chosen.k), ("MIA", 4));
    let scores = &chosen.scores;
    assert_eq!(scores.iter().map(|s| s.0).collect::<Vec<_>>(), ks);
    // `anyd regions sweep` scores the same Ks the same way, so its pick is the build's.
    let rows = sweep(
        &table,
        dir.path(),
        &SweepOptions {
            ks: ks.clone(),
            ..SweepOptions::default()
        },
    )
    .unwrap();
    let pairs: Vec<_> = rows.iter().map(|r| (r.k, r.silhouette)).collect();
    assert_eq!(&pairs, scores);
    assert_eq!(best_k(&pairs), Some(4));
    // The default builder is untouched: K-means with the given K, nothing chosen.
    let plain = build(&table, dir.path(), &BuildOptions::default(), None).unwrap();
    assert_eq!((plain.map.cities[0].k, plain.chosen_k.len()), (3, 0));
}

fn region_at(index: &RegionIndex, x: f64, y: f64) -> usize {
    let (lat, lon) = latlon(x, y);
    index.lookup(lat, lon).unwrap().region
}

#[test]
fn speed_cells_follow_the_driving_where_kmeans_follows_the_traces() {
    let (dir, table) = setup(&two_speeds());
    let speed = two_classes(Builder::SpeedCells);
    let out = build(&table, dir.path(), &speed, None).unwrap();
    let mia = &out.map.cities[0];
    assert_eq!(
        mia.features,
        Features::Traffic,
        "its regions come from speeds"
    );
    let index = RegionIndex::new(&out.map);
    // Every probe west of the border lands in a region of the west, every probe east of it in a
    // region of the east: no region straddles x = 0 (200 m of slack for the cells).
    let west: Vec<usize> = (0..12)
        .map(|i| region_at(&index, -1400.0 + 100.0 * i as f64, 75.0))
        .collect();
    let east: Vec<usize> = (0..12)
        .map(|i| region_at(&index, 250.0 + 100.0 * i as f64, 75.0))
        .collect();
    assert!(west.iter().all(|r| !east.contains(r)), "{west:?} {east:?}");
    // Two halves, each a rectangle: one centroid each, though the west holds 3x the points.
    assert_eq!(mia.k, 2, "{:?}", mia.regions);
    // K-means on positions with as many regions puts its border where the points are: at the
    // middle of the mass, ~500 m into the slow half, so slow and fast probes share a region.
    let kmeans = BuildOptions {
        k: mia.k,
        ..BuildOptions::default()
    };
    let km = build(&table, dir.path(), &kmeans, None).unwrap();
    let km_index = RegionIndex::new(&km.map);
    let shared = (0..12).any(|i| {
        let w = region_at(&km_index, -1400.0 + 100.0 * i as f64, 75.0);
        (0..12).any(|j| region_at(&km_index, 250.0 + 100.0 * j as f64, 75.0) == w)
    });
    assert!(shared, "k-means follows the points, not the speeds");
    // The same traces give the same bytes.
    let again = build(&table, dir.path(), &speed, None).unwrap();
    assert_eq!(again.map.to_json(), out.map.to_json());
}

#[test]
fn speed_cells_needs_a_point_and_builds_from_one() {
    let (dir, table) = setup("lat,lon\n25.77,-80.19\n");
    let opts = BuildOptions {
        builder: Builder::SpeedCells(SpeedCells::default()),
        ..BuildOptions::default()
    };
    let out = build(&table, Path::new(dir.path()), &opts, None).unwrap();
    assert_eq!(out.map.cities[0].k, 1);
}

#[test]
fn speed_classes_join_the_areas_that_drive_alike() {
    classes_join_the_areas_that_drive_alike(Builder::SpeedClasses);
}

#[test]
fn area_classes_join_the_areas_that_drive_alike() {
    classes_join_the_areas_that_drive_alike(Builder::AreaClasses);
}

#[test]
fn speed_likelihood_joins_the_areas_that_drive_alike() {
    classes_join_the_areas_that_drive_alike(Builder::SpeedLikelihood);
}

/// `make` (a builder joining speed-cells areas by class) on two slow bands 1.5 km apart with a fast one between.
fn classes_join_the_areas_that_drive_alike(make: fn(SpeedCells) -> Builder) {
    let (dir, table) = setup(&slow_fast_slow());
    let classes = two_classes(make);
    let out = build(&table, dir.path(), &classes, None).unwrap();
    let mia = &out.map.cities[0];
    assert_eq!(mia.k, 2, "one region per speed class: {:?}", mia.regions);
    let index = RegionIndex::new(&out.map);
    let probes = |x0: f64| -> Vec<usize> {
        (0..10)
            .map(|i| region_at(&index, x0 + 100.0 + 130.0 * i as f64, 75.0))
            .collect()
    };
    let (west, middle, east) = (probes(-2250.0), probes(-750.0), probes(750.0));
    // Both slow bands are one region, 1.5 km apart; the fast band between them is the other.
    let slow = west[0];
    assert!(
        west.iter().chain(&east).all(|&r| r == slow),
        "{west:?} {east:?}"
    );
    assert!(middle.iter().all(|&r| r != slow), "{middle:?}");
    let slow_region = mia
        .regions
        .iter()
        .find(|r| out.map.region_index(&r.id) == Some(slow))
        .unwrap();
    assert!(
        !slow_region.sites.is_empty(),
        "two bands apart need two centroids at least"
    );
    // The file keeps the sites: written, read back and checked, it looks up the same.
    let text = out.map.to_json();
    assert!(text.contains("\"sites\""));
    let loaded = anyd_regions::RegionMap::from_json(&text).unwrap();
    let again = RegionIndex::new(&loaded);
    assert_eq!(region_at(&again, 1500.0, 75.0), slow);
    assert_eq!(
        build(&table, dir.path(), &classes, None)
            .unwrap()
            .map
            .to_json(),
        text
    );
    // The lookup is the nearest of all centroids and sites (the grid included): a dense scan.
    let proj = LocalProjection::new(mia.origin);
    let all: Vec<(usize, (f64, f64))> = mia
        .regions
        .iter()
        .flat_map(|r| {
            let g = out.map.region_index(&r.id).unwrap();
            std::iter::once(r.centroid)
                .chain(r.sites.iter().copied())
                .map(move |c| (g, proj.to_xy(c.lat, c.lon)))
        })
        .collect();
    for i in 0..60 {
        for j in 0..20 {
            let (x, y) = (-2400.0 + 80.0 * i as f64, -950.0 + 100.0 * j as f64);
            let d2 = |c: (f64, f64)| (c.0 - x).powi(2) + (c.1 - y).powi(2);
            let (best, second) = all.iter().fold((f64::MAX, f64::MAX), |(b, s), &(_, c)| {
                let d = d2(c);
                if d < b {
                    (d, b)
                } else {
                    (b, s.min(d))
                }
            });
            if second - best < 1.0 {
                continue; // on a border: either answer is the lookup's tie-break
            }
            let want = all.iter().find(|&&(_, c)| d2(c) == best).unwrap().0;
            assert_eq!(region_at(&index, x, y), want, "at ({x}, {y})");
        }
    }
    // Drawn: one cell per centroid, a region's cells in its one colour, tiling the extent.
    let cells = anyd_regions::city_cells(&out.map, "MIA").unwrap();
    assert_eq!(cells.len(), all.len());
    let slow_cells: Vec<_> = cells.iter().filter(|c| c.region == slow).collect();
    assert!(slow_cells.len() >= 2);
    assert!(slow_cells.iter().all(|c| c.colour == slow_cells[0].colour));
    assert!(cells
        .iter()
        .filter(|c| c.region != slow)
        .all(|c| c.colour != slow_cells[0].colour));
    // A region of several centroids cannot be refined: the build says which and why.
    let refine = BuildOptions {
        refine: vec![anyd_regions::Refine {
            id: slow_region.id.clone(),
            k: 2,
        }],
        ..classes.clone()
    };
    let err = build(&table, dir.path(), &refine, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&slow_region.id) && err.contains("several centroids"),
        "{err}"
    );
}

#[test]
fn a_map_refuses_sites_on_a_refined_region() {
    let mut map = anyd_regions::RegionMap::example();
    let mut child = map.cities[0].regions[0].clone();
    child.id = "MIA-0.0".into();
    child.parent = Some("MIA-0".into());
    map.cities[0].regions.push(child);
    map.vocabulary.push("MIA-0.0".into());
    map.cities[0].regions[0].sites = vec![map.cities[0].regions[1].centroid];
    let err = anyd_regions::RegionMap::from_json(&map.to_json())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("\"MIA-0\" has sites and a refinement \"MIA-0.0\""),
        "{err}"
    );
    map.cities[0].regions[0].sites.clear();
    map.cities[0].regions[2].sites = vec![map.cities[0].regions[1].centroid];
    let err = anyd_regions::RegionMap::from_json(&map.to_json())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("\"MIA-0.0\" refines \"MIA-0\" and has sites"),
        "{err}"
    );
}

#[test]
fn a_region_of_several_centroids_is_drawn_and_exported_as_one() {
    let (dir, table) = setup(&slow_fast_slow());
    let classes = two_classes(Builder::SpeedClasses);
    let map = build(&table, dir.path(), &classes, None).unwrap().map;
    let traces: Vec<anyd_regions::LatLon> = slow_fast_slow()
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            anyd_regions::LatLon {
                lat: f[1],
                lon: f[2],
            }
        })
        .collect();
    let fc = anyd_regions::city_geojson(
        &map,
        "MIA",
        Some(&traces),
        anyd_regions::GeoJsonOptions::default(),
    )
    .unwrap();
    let kinds = |kind: &str| -> Vec<serde_json::Value> {
        fc["features"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|f| f["properties"]["kind"] == kind)
            .cloned()
            .collect()
    };
    let (cells, traces_features) = (kinds("cell"), kinds("traces"));
    assert!(cells.len() > 2, "a cell per centroid");
    // One traces feature per region, holding every point inside the extent.
    assert_eq!(traces_features.len(), 2);
    let held: u64 = traces_features
        .iter()
        .map(|f| f["properties"]["trace_points"].as_u64().unwrap())
        .sum();
    assert_eq!(held as usize, traces.len());
    let png = anyd_regions::render_png(&map, "MIA", Some(&traces), Default::default()).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 1000);
}
