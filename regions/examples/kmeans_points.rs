//! Cluster a binary points file the way `anyd regions build` clusters a city, and report wall
//! time, inertia on the raw points and peak memory as one JSON line (used by `bench/kmeans.sh`).
//!
//! ```text
//! cargo run --release -p anyd-regions --example kmeans_points -- POINTS.f64 --k 10
//! ```
//!
//! The file is little-endian f64 `lat, lon` pairs (written by `bench/kmeans_gen.py`, read the same
//! way by `bench/kmeans_sklearn.py`). Timed: reading, projection to local metres about the
//! points' mean position, and [`GridKMeans`] — the build's path minus GPX/CSV parsing.

use std::time::Instant;

use anyd_regions::{Clusterer, GridKMeans, LatLon, LocalProjection, Seeding, WeightedPoints};

fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args.next().ok_or(
        "usage: kmeans_points POINTS.f64 [--k K] [--runs N] [--seed S] [--sample N] [--grid N]",
    )?;
    let (mut k, mut runs, mut seed) = (10usize, 4usize, 0u64);
    let mut clusterer = GridKMeans::default();
    while let Some(flag) = args.next() {
        let value = args.next().ok_or(format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--k" => k = value.parse()?,
            "--runs" => runs = value.parse()?,
            "--seed" => seed = value.parse()?,
            "--sample" => clusterer.sample = value.parse()?,
            "--grid" => clusterer.grid = value.parse()?,
            "--seed-iter" => clusterer.seed_max_iter = value.parse()?,
            "--seeding" => {
                clusterer.seeding = match value.as_str() {
                    "greedy" => Seeding::GreedyPlusPlus,
                    "linfa" => Seeding::LinfaSample,
                    other => return Err(format!("--seeding {other}: greedy or linfa").into()),
                }
            }
            other => return Err(format!("unknown flag {other}").into()),
        }
    }
    let start = Instant::now();
    let bytes = std::fs::read(&path).map_err(|e| format!("{path}: {e}"))?;
    if bytes.len() % 16 != 0 {
        return Err(format!(
            "{path}: {} bytes is not a whole number of f64 pairs",
            bytes.len()
        )
        .into());
    }
    let latlon: Vec<f64> = bytes
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect();
    drop(bytes);
    let n = latlon.len() / 2;
    let (mut lat0, mut lon0) = (0.0, 0.0);
    for p in latlon.chunks_exact(2) {
        lat0 += p[0];
        lon0 += p[1];
    }
    let projection = LocalProjection::new(LatLon {
        lat: lat0 / n as f64,
        lon: lon0 / n as f64,
    });
    let mut xy = Vec::with_capacity(latlon.len());
    for p in latlon.chunks_exact(2) {
        let (x, y) = projection.to_xy(p[0], p[1]);
        xy.extend([x, y]);
    }
    drop(latlon);
    let points = WeightedPoints::new(2, xy)?;
    let read_s = start.elapsed().as_secs_f64();
    clusterer.n_runs = runs;
    let fit = clusterer.fit(&points, k, seed)?;
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "{{\"points\": {n}, \"k\": {k}, \"runs\": {runs}, \"seconds\": {seconds:.4}, \"read_project_s\": {read_s:.4}, \
         \"inertia\": {:.6e}, \"iterations\": {}, \"coreset\": {}, \"threads\": {}, \"peak_rss_mib\": {:.1}, \
         \"origin\": [{:.7}, {:.7}]}}",
        fit.inertia,
        fit.iterations,
        fit.coreset_len,
        rayon::current_num_threads(),
        peak_rss_mib().unwrap_or(f64::NAN),
        projection.origin.lat,
        projection.origin.lon,
    );
    Ok(())
}
