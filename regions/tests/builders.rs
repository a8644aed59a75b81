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

/// Timed tracks along east-west streets 150 m apart over x in [-1500, 1500] m: slow (6 m/s) west
/// of x = 0 and fast (18 m/s) east of it, a point every 2 s, and three times as many tracks in
/// the west: where the traces are dense says nothing of where the driving changes.
fn two_speeds() -> String {
    let mut text = String::from("time,lat,lon,track\n");
    let mut track = 0;
    for street in 0..12 {
        let y = -825.0 + street as f64 * 150.0;
        for (x0, v, copies) in [(-1500.0, 6.0, 3), (0.0, 18.0, 1)] {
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
    let speed = BuildOptions {
        builder: Builder::SpeedCells(SpeedCells {
            classes: 2,
            ..SpeedCells::default()
        }),
        ..BuildOptions::default()
    };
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
