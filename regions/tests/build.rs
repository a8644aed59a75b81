//! End-to-end builds on real files: CSV/GPX traces written to temporary directories, and the
//! embedded `data/`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyd_regions::{
    build, BuildError, BuildOptions, CityTable, IdChange, MapError, Refine, RegionMap,
};

const CITIES: &str = r#"
[[city]]
code = "MIA"
name = "Miami"
country = "US"
driving_side = "right"
center = { lat = 25.77427, lon = -80.19366 }
extent = { west = -80.32, south = 25.65, east = -80.05, north = 25.86 }

[[city]]
code = "SGP"
name = "Singapore"
country = "SG"
driving_side = "left"
center = { lat = 1.29, lon = 103.85 }
extent = { west = 103.6, south = 1.2, east = 104.1, north = 1.5 }
"#;

/// Three hot spots in Miami; deterministic pseudo-random offsets of up to ~1 km.
const HOTSPOTS: [(f64, f64); 3] = [(25.82, -80.25), (25.70, -80.28), (25.72, -80.12)];

fn jitter(i: usize, salt: u64) -> f64 {
    let mut z = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ salt;
    z = (z ^ (z >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    ((z >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.02
}

fn hotspot_rows(range: std::ops::Range<usize>) -> String {
    let mut text = String::new();
    for i in range {
        let (lat, lon) = HOTSPOTS[i % 3];
        writeln!(
            text,
            "{},{},,t{}",
            lat + jitter(i, 1),
            lon + jitter(i, 2),
            i % 7
        )
        .unwrap();
    }
    text
}

struct Setup {
    _dir: tempfile::TempDir,
    root: PathBuf,
    table: CityTable,
}

impl Setup {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        std::fs::create_dir_all(root.join("traces/MIA")).unwrap();
        Setup {
            table: CityTable::from_toml(CITIES, "cities.toml").unwrap(),
            _dir: dir,
            root,
        }
    }
    fn traces(&self) -> PathBuf {
        self.root.join("traces")
    }
    fn write(&self, rel: &str, text: &str) -> PathBuf {
        let path = self.traces().join(rel);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, text).unwrap();
        path
    }
    fn build(
        &self,
        opts: &BuildOptions,
        previous: Option<&RegionMap>,
    ) -> Result<RegionMap, BuildError> {
        build(&self.table, &self.traces(), opts, previous).map(|o| o.map)
    }
}

fn opts(k: usize) -> BuildOptions {
    BuildOptions {
        k,
        ..BuildOptions::default()
    }
}

#[test]
fn two_builds_are_byte_identical() {
    let s = Setup::new();
    s.write(
        "MIA/a.csv",
        &format!("lat,lon,time,track\n{}", hotspot_rows(0..900)),
    );
    let (a, b) = (s.root.join("a.json"), s.root.join("b.json"));
    s.build(&opts(3), None).unwrap().save(&a).unwrap();
    s.build(&opts(3), None).unwrap().save(&b).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let map = RegionMap::load(&a).unwrap();
    // The city-level id (the code) comes after the regions.
    assert_eq!(map.vocabulary, ["MIA-0", "MIA-1", "MIA-2", "MIA"]);
    // Ids run north to south: the northern hot spot is MIA-0.
    let mia = map.city("MIA").unwrap();
    let lats: Vec<f64> = mia.regions.iter().map(|r| r.centroid.lat).collect();
    assert!(lats[0] > lats[1] && lats[1] > lats[2], "{lats:?}");
    assert!((lats[0] - 25.82).abs() < 0.005);
    assert_eq!(mia.regions.iter().map(|r| r.points).sum::<u64>(), 900);
    assert_eq!(map.inputs[0].file, "MIA/a.csv");
    assert_eq!(map.inputs[0].points, 900);
    // A different seed still finds the same three hot spots (same ids, same sizes).
    let other = s.build(&BuildOptions { seed: 9, ..opts(3) }, None).unwrap();
    let sizes = |m: &RegionMap| {
        m.cities[0]
            .regions
            .iter()
            .map(|r| r.points)
            .collect::<Vec<_>>()
    };
    assert_eq!(sizes(&other), sizes(&map));
    assert_ne!(other.content_hash, map.content_hash, "the seed is recorded");
}

#[test]
fn invalid_and_outside_points_are_counted_not_clustered() {
    let s = Setup::new();
    let mut csv = String::from("lat,lon\n");
    for i in 0..30 {
        let (lat, lon) = HOTSPOTS[i % 3];
        writeln!(csv, "{},{}", lat + jitter(i, 1), lon + jitter(i, 2)).unwrap();
    }
    csv.push_str("NaN,-80.2\n25.7,inf\n-inf,-80.2\n91,-80.2\n25.7,-181\n");
    csv.push_str("40.7,-74.0\n25.7,-80.4\n"); // New York and just west of the extent
    s.write("MIA/a.csv", &csv);
    s.write(
        "MIA/b.gpx",
        r#"<?xml version="1.0"?>
<gpx version="1.1" creator="t"><trk><trkseg>
<trkpt lat="nan" lon="-80.2"/><trkpt lat="25.8" lon="-80.2"/><trkpt lat="25.8" lon="200"/>
</trkseg></trk></gpx>
"#,
    );
    let map = s.build(&opts(3), None).unwrap();
    let c = map.city("MIA").unwrap().points;
    assert_eq!((c.read, c.used, c.outside, c.invalid), (40, 31, 2, 7));
    let clustered: u64 = map
        .city("MIA")
        .unwrap()
        .regions
        .iter()
        .map(|r| r.points)
        .sum();
    assert_eq!(clustered, 31);
    for r in &map.city("MIA").unwrap().regions {
        assert!(r.centroid.lat.is_finite() && r.centroid.lat < 26.0 && r.centroid.lon > -80.32);
    }
    assert_eq!(map.inputs.len(), 2);
    assert_eq!((map.inputs[0].points, map.inputs[1].points), (37, 3));
}

#[test]
fn fewer_points_than_k_names_city_and_numbers() {
    let s = Setup::new();
    s.write("MIA/a.csv", "lat,lon\n25.7,-80.2\n25.8,-80.2\nNaN,0\n");
    let err = s.build(&opts(3), None).unwrap_err().to_string();
    assert!(
        err.contains("city MIA") && err.contains("2 usable points") && err.contains("K = 3"),
        "{err}"
    );
    assert!(err.contains("invalid 1"), "{err}");
}

#[test]
fn fewer_distinct_locations_than_k_builds_the_regions_they_support() {
    let s = Setup::new();
    // 500 identical points, and the same with a second location: K-means cannot make 3 regions.
    s.write(
        "MIA/a.csv",
        &format!("lat,lon\n{}", "25.75,-80.2\n".repeat(500)),
    );
    let map = s.build(&opts(3), None).unwrap();
    let mia = map.city("MIA").unwrap();
    assert_eq!((mia.k, mia.regions.len()), (1, 1));
    assert_eq!(mia.regions[0].points, 500);
    assert!((mia.regions[0].centroid.lat - 25.75).abs() < 1e-9);
    assert_eq!(map.vocabulary, ["MIA-0", "MIA"]);
    s.write(
        "MIA/b.csv",
        &format!("lat,lon\n{}", "25.80,-80.1\n".repeat(20)),
    );
    let map = s.build(&opts(3), None).unwrap();
    let mia = map.city("MIA").unwrap();
    assert_eq!((mia.k, mia.regions.len()), (2, 2));
    let mut sizes: Vec<u64> = mia.regions.iter().map(|r| r.points).collect();
    sizes.sort();
    assert_eq!(sizes, [20, 500]);
    // Distinct centroids: no two regions at one place.
    assert!((mia.regions[0].centroid.lat - mia.regions[1].centroid.lat).abs() > 0.04);
}

#[test]
fn truncated_gpx_names_file_and_line() {
    let s = Setup::new();
    let path = s.write(
        "MIA/cut.gpx",
        "<?xml version=\"1.0\"?>\n<gpx version=\"1.0\">\n<trk><trkseg>\n<trkpt lat=\"25.8\" lon=\"-80.2\"/>\n<trkpt lat=\"25.8\"",
    );
    let err = s.build(&opts(1), None).unwrap_err().to_string();
    assert!(err.contains(&path.display().to_string()), "{err}");
    assert!(err.contains("line 5"), "{err}");
    // Not XML at all.
    std::fs::write(&path, "hello\nworld").unwrap();
    let err = s.build(&opts(1), None).unwrap_err().to_string();
    assert!(err.contains("cut.gpx: line 1"), "{err}");
}

#[test]
fn unknown_city_and_k_zero_are_errors() {
    let s = Setup::new();
    s.write(
        "MIA/a.csv",
        &format!("lat,lon,time,track\n{}", hotspot_rows(0..30)),
    );
    let err = s
        .build(
            &BuildOptions {
                cities: Some(vec!["XYZ".into()]),
                ..opts(3)
            },
            None,
        )
        .unwrap_err();
    let text = err.to_string();
    assert!(
        text.contains("unknown city code \"XYZ\"") && text.contains("MIA, SGP"),
        "{text}"
    );
    assert!(matches!(s.build(&opts(0), None), Err(BuildError::ZeroK)));
    s.write("LON/a.csv", "lat,lon\n51.5,-0.1\n");
    let text = s.build(&opts(3), None).unwrap_err().to_string();
    assert!(
        text.contains("subdirectory \"LON\" is not a city code"),
        "{text}"
    );
}

#[test]
fn unknown_schema_version_names_the_file() {
    let s = Setup::new();
    s.write(
        "MIA/a.csv",
        &format!("lat,lon,time,track\n{}", hotspot_rows(0..30)),
    );
    let path = s.root.join("future.json");
    let text = s
        .build(&opts(3), None)
        .unwrap()
        .to_json()
        .replace("anyd.regions/1", "anyd.regions/2");
    std::fs::write(&path, text).unwrap();
    let err = RegionMap::load(&path).unwrap_err();
    assert!(matches!(err, MapError::Invalid { .. }));
    let text = err.to_string();
    assert!(
        text.contains("future.json") && text.contains("unknown schema \"anyd.regions/2\""),
        "{text}"
    );
}

#[test]
fn previous_keeps_ids_when_traces_grow() {
    let s = Setup::new();
    s.write(
        "MIA/a.csv",
        &format!("lat,lon,time,track\n{}", hotspot_rows(0..600)),
    );
    let first = s.build(&opts(3), None).unwrap();
    // Twice the data; with another seed the fresh numbering could differ, the ids must not.
    s.write(
        "MIA/b.csv",
        &format!("lat,lon,time,track\n{}", hotspot_rows(600..1200)),
    );
    let out = build(
        &s.table,
        &s.traces(),
        &BuildOptions { seed: 5, ..opts(3) },
        Some(&first),
    )
    .unwrap();
    assert_eq!(out.map.vocabulary, first.vocabulary);
    for old in &first.city("MIA").unwrap().regions {
        let new = out
            .map
            .city("MIA")
            .unwrap()
            .regions
            .iter()
            .find(|r| r.id == old.id)
            .unwrap();
        assert!(
            (new.centroid.lat - old.centroid.lat).abs() < 0.002,
            "{} moved",
            old.id
        );
        assert_eq!(new.points, 2 * old.points, "{}", old.id);
    }
    for change in &out.changes {
        match change {
            IdChange::Moved { metres, .. } => assert!(*metres < 200.0, "{change:?}"),
            other => panic!("unexpected {other:?}"),
        }
    }
    assert_eq!(out.changes.len(), 3);

    // K grows: the three ids and the city-level id stay, one new id is appended.
    let grown = build(&s.table, &s.traces(), &opts(4), Some(&out.map)).unwrap();
    assert_eq!(&grown.map.vocabulary[..4], &first.vocabulary[..]);
    assert_eq!(grown.map.vocabulary[4], "MIA-3");
    assert!(grown
        .changes
        .contains(&IdChange::New { id: "MIA-3".into() }));

    // K shrinks: one id retires but keeps its vocabulary index; lookups cannot return it.
    let shrunk = build(&s.table, &s.traces(), &opts(2), Some(&grown.map)).unwrap();
    assert_eq!(shrunk.map.vocabulary, grown.map.vocabulary);
    let mia = shrunk.map.city("MIA").unwrap();
    assert_eq!(mia.regions.len(), 2);
    assert_eq!(mia.retired.len(), 2);
    for id in &mia.retired {
        assert!(mia.regions.iter().all(|r| &r.id != id));
        assert!(shrunk
            .changes
            .contains(&IdChange::Retired { id: id.clone() }));
    }
    // The result is a valid map on disk.
    let path = s.root.join("shrunk.json");
    shrunk.map.save(&path).unwrap();
    assert_eq!(RegionMap::load(&path).unwrap(), {
        let mut m = shrunk.map.clone();
        m.seal();
        m
    });
}

#[test]
fn refine_splits_a_region_with_parent_prefix() {
    let s = Setup::new();
    s.write(
        "MIA/a.csv",
        &format!("lat,lon,time,track\n{}", hotspot_rows(0..900)),
    );
    let refine = vec![Refine {
        id: "MIA-1".into(),
        k: 3,
    }];
    let map = s
        .build(
            &BuildOptions {
                refine: refine.clone(),
                ..opts(3)
            },
            None,
        )
        .unwrap();
    assert_eq!(
        map.vocabulary,
        ["MIA-0", "MIA-1", "MIA-2", "MIA-1.0", "MIA-1.1", "MIA-1.2", "MIA"]
    );
    let mia = map.city("MIA").unwrap();
    let ids: Vec<&str> = mia.regions.iter().map(|r| r.id.as_str()).collect();
    assert_eq!(
        ids,
        ["MIA-0", "MIA-1", "MIA-1.0", "MIA-1.1", "MIA-1.2", "MIA-2"]
    );
    let parent = mia.regions.iter().find(|r| r.id == "MIA-1").unwrap();
    let children: Vec<_> = mia
        .regions
        .iter()
        .filter(|r| r.parent.as_deref() == Some("MIA-1"))
        .collect();
    assert_eq!(children.len(), 3);
    assert_eq!(
        children.iter().map(|r| r.points).sum::<u64>(),
        parent.points
    );
    for c in &children {
        assert!((c.centroid.lat - parent.centroid.lat).abs() < 0.02);
    }
    // A rebuild with --previous keeps the refinement (and its ids) without asking again.
    let again = s.build(&opts(3), Some(&map)).unwrap();
    assert_eq!(again.vocabulary, map.vocabulary);
    assert_eq!(again.city("MIA").unwrap().regions.len(), 6);
    // Unknown region to refine.
    let err = s
        .build(
            &BuildOptions {
                refine: vec![Refine {
                    id: "MIA-7".into(),
                    k: 2,
                }],
                ..opts(3)
            },
            None,
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("cannot refine MIA-7"), "{err}");
}

#[test]
fn traffic_features_build_from_timed_tracks() {
    let data = anyd_io::default_data_dir();
    let table = CityTable::load(&data.join("cities.toml")).unwrap();
    let opts = BuildOptions {
        features: anyd_regions::Features::Traffic,
        cities: Some(vec!["NRU".into()]),
        ..opts(3)
    };
    let out = build(&table, &data.join("traces"), &opts, None).unwrap();
    let nru = out.map.city("NRU").unwrap();
    assert_eq!(nru.features, anyd_regions::Features::Traffic);
    assert_eq!(
        nru.regions.iter().map(|r| r.points).sum::<u64>(),
        nru.points.used
    );
    let again = build(&table, &data.join("traces"), &opts, None).unwrap();
    assert_eq!(again.map.to_json(), out.map.to_json());
}

fn default_map_path() -> PathBuf {
    anyd_io::default_data_dir().join("regions.json")
}

/// `data/regions.json` is what `anyd regions build --out data/regions.json` writes from `data/`.
#[test]
fn embedded_default_map_is_reproducible() {
    let data = anyd_io::default_data_dir();
    let path = default_map_path();
    let committed = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (run `anyd regions build --out data/regions.json`)",
            path.display()
        )
    });
    let map = RegionMap::load(&path).unwrap();
    let table = CityTable::load(&data.join("cities.toml")).unwrap();
    let rebuilt = build(&table, &data.join("traces"), &BuildOptions::default(), None).unwrap();
    assert_eq!(
        rebuilt.map.to_json(),
        committed,
        "data/regions.json is stale: rebuild it with `anyd regions build --out data/regions.json`"
    );
    // every region, and one city-level id per city
    assert_eq!(
        map.vocabulary.len(),
        map.cities
            .iter()
            .map(|c| c.regions.len() + 1)
            .sum::<usize>()
    );
    assert!(map.cities_without_city_level_id().is_empty());
    assert!(Path::new(&data.join("traces")).is_dir());
}

#[test]
fn city_level_ids_are_appended_to_an_old_vocabulary() {
    // A map from before anyd 0.2 has no city-level ids: a rebuild keeps its vocabulary's order
    // (trained models index by it) and appends the codes.
    let s = Setup::new();
    s.write(
        "MIA/a.csv",
        &format!("lat,lon,time,track\n{}", hotspot_rows(0..900)),
    );
    let mut old = s.build(&opts(3), None).unwrap();
    old.vocabulary.retain(|v| v != "MIA");
    assert!(old.check_vocabulary().is_ok());
    assert_eq!(old.cities_without_city_level_id(), ["MIA"]);
    let out = build(&s.table, &s.traces(), &opts(3), Some(&old)).unwrap();
    assert_eq!(out.map.vocabulary, ["MIA-0", "MIA-1", "MIA-2", "MIA"]);
    assert!(out.map.cities_without_city_level_id().is_empty());
}
