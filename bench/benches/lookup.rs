//! lat/lon → region lookups per second over an 11-city map (the paper's cities from
//! `data/cities.toml`, K = 10 each, centroids placed deterministically inside each extent) on
//! 1 M pre-generated query points: 90 % inside a city, 10 % anywhere on Earth.
//!
//! Also writes the points and centroids to `$ANYD_BENCH_DIR` (default `target/bench-lookup/`) so
//! the scipy `cKDTree` peer (`bench/lookup_peer.py`, run both with `bench/lookup.sh`) queries
//! exactly the same points. Files: little-endian f64 pairs `(lat, lon)`.

use std::hint::black_box;
use std::path::PathBuf;

use anyd_regions::{CityTable, LatLon, Region, RegionIndex, RegionMap};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

const PAPER_CITIES: [&str; 11] = [
    "PIT", "WDC", "MIA", "ATX", "PAO", "DTW", "BOS", "SGP", "PHX", "SFO", "MTV",
];
const K: usize = 10;
const N_POINTS: usize = 1_000_000;

fn paper_map(rng: &mut Xoshiro256PlusPlus) -> RegionMap {
    let table = CityTable::load(&anyd_io::default_data_dir().join("cities.toml"))
        .expect("data/cities.toml");
    let template = RegionMap::example().cities.remove(0);
    let mut map = RegionMap::example();
    map.cities.clear();
    map.vocabulary.clear();
    for code in PAPER_CITIES {
        let entry = table
            .get(code)
            .unwrap_or_else(|| panic!("{code} not in cities.toml"));
        let e = entry.extent;
        let mut city = template.clone();
        city.code = entry.code.clone();
        city.name = entry.name.clone();
        city.extent = e;
        city.origin = entry.center;
        city.k = K;
        city.regions = (0..K)
            .map(|j| Region {
                id: format!("{code}-{j}"),
                parent: None,
                centroid: LatLon {
                    lat: rng.gen_range(e.south..e.north),
                    lon: rng.gen_range(e.west..e.east),
                },
                points: 1,
                sites: Vec::new(),
            })
            .collect();
        map.vocabulary
            .extend(city.regions.iter().map(|r| r.id.clone()));
        map.cities.push(city);
    }
    map
}

fn query_points(map: &RegionMap, rng: &mut Xoshiro256PlusPlus) -> Vec<(f64, f64)> {
    (0..N_POINTS)
        .map(|_| {
            if rng.gen_bool(0.9) {
                let e = map.cities[rng.gen_range(0..map.cities.len())].extent;
                (
                    rng.gen_range(e.south..e.north),
                    rng.gen_range(e.west..e.east),
                )
            } else {
                (rng.gen_range(-90.0..90.0), rng.gen_range(-180.0..180.0))
            }
        })
        .collect()
}

fn write_pairs(path: &PathBuf, pairs: impl Iterator<Item = (f64, f64)>) {
    let mut bytes = Vec::new();
    for (a, b) in pairs {
        bytes.extend_from_slice(&a.to_le_bytes());
        bytes.extend_from_slice(&b.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
}

fn bench_lookup(c: &mut Criterion) {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2023);
    let map = paper_map(&mut rng);
    let points = query_points(&map, &mut rng);
    let index = RegionIndex::new(&map);

    let dir = std::env::var_os("ANYD_BENCH_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/bench-lookup")
        });
    std::fs::create_dir_all(&dir).unwrap();
    write_pairs(&dir.join("points.f64"), points.iter().copied());
    write_pairs(
        &dir.join("centroids.f64"),
        map.cities
            .iter()
            .flat_map(|c| c.regions.iter().map(|r| (r.centroid.lat, r.centroid.lon))),
    );
    // The answers, for the peer's agreement check: vocabulary index, or -1 for no region.
    let answers: Vec<i64> = points
        .iter()
        .map(|&(lat, lon)| index.lookup(lat, lon).map_or(-1, |h| h.region as i64))
        .collect();
    let inside = answers.iter().filter(|&&a| a >= 0).count();
    std::fs::write(
        dir.join("answers.i64"),
        answers
            .iter()
            .flat_map(|a| a.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    eprintln!(
        "lookup bench: {} cities × K={K}, {N_POINTS} points ({inside} in a city), data in {}",
        map.cities.len(),
        dir.display()
    );

    let mut group = c.benchmark_group("lookup");
    group.throughput(Throughput::Elements(N_POINTS as u64));
    group.sample_size(20);
    group.bench_function("1M_points", |b| {
        b.iter(|| {
            let mut found = 0usize;
            for &(lat, lon) in &points {
                if let Some(hit) = index.lookup(black_box(lat), black_box(lon)) {
                    found += hit.region;
                }
            }
            black_box(found)
        })
    });
    group.bench_function("1M_points_lookup_many", |b| {
        b.iter(|| black_box(index.lookup_many(black_box(&points))))
    });
    group.finish();
}

criterion_group!(benches, bench_lookup);
criterion_main!(benches);
