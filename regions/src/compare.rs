//! `anyd regions sweep --maps`: which of several region maps tells the most about how people
//! drive, from the traces alone.
//!
//! A region map is worth conditioning a driving model on where the driving differs between its
//! regions. The *speed information* of a map in a city is how many bits per timed trace point
//! knowing the point's region saves in coding its speed (1 m/s bins), against the city's own
//! speed distribution: H(speed) − H(speed | region). It is estimated held out: the
//! distributions are fitted on every other track segment (a track split by a gap over 60 s is
//! two segments, which may fall on both sides) and scored on the others, both ways, so a map of
//! many small regions pays for their noisy distributions, and more regions win only where they
//! hold driving of their own. No model is trained and no label is read; the score
//! ranks maps of the same traces (maps built from other traces score on these just the same).

use std::path::Path;

use rayon::prelude::*;
use serde::Serialize;

use crate::build::{read_city_traces, select_cities, BuildError};
use crate::city::CityTable;
use crate::features::{
    projected_positions, speed_bin, speed_log_p, speeds_and_headings, SPEED_BINS,
};
use crate::lookup::RegionIndex;
use crate::map::RegionMap;
use crate::project::LocalProjection;
use anyd_io::ColumnMap;

/// What `sweep --maps` reads besides the maps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CompareOptions {
    /// Cities (codes); `None` = every city with a trace directory.
    pub cities: Option<Vec<String>>,
    /// CSV columns named explicitly (`--columns`); other fields by alias.
    pub columns: ColumnMap,
    /// As [`BuildOptions::allow_incomplete`](crate::BuildOptions::allow_incomplete).
    pub allow_incomplete: bool,
}

/// One map in one city.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapScore {
    /// The map's name as given (its file name on the command line).
    pub map: String,
    pub city: String,
    /// The map's regions in the city that hold a timed point.
    pub regions: usize,
    /// Timed points scored (a point needs a speed, and a region of the map's city).
    pub points: usize,
    /// Held-out speed information, bits per timed point (see the module docs); `None` where the
    /// map lacks the city, or where the city's timed points are not on two segments at least
    /// (nothing to hold out).
    pub bits: Option<f64>,
}

/// Scores each of `maps` (name, map) in each city: one row per city (table order) and map
/// (given order).
///
/// ```
/// use anyd_io::default_data_dir;
/// use anyd_regions::{build, compare_maps, BuildOptions, CityTable, CompareOptions};
/// let data = default_data_dir();
/// let table = CityTable::load(&data.join("cities.toml")).unwrap();
/// let only = |k| BuildOptions { k, cities: Some(vec!["MIA".into()]), ..Default::default() };
/// let one = build(&table, &data.join("traces"), &only(1), None).unwrap().map;
/// let three = build(&table, &data.join("traces"), &only(3), None).unwrap().map;
/// let opts = CompareOptions { cities: Some(vec!["MIA".into()]), ..Default::default() };
/// let rows = compare_maps(&table, &data.join("traces"), &[("k1".into(), one), ("k3".into(), three)], &opts).unwrap();
/// assert_eq!(rows.len(), 2);
/// assert_eq!(rows[0].bits, Some(0.0)); // one region: the city's own distribution
/// assert!(rows[1].bits.unwrap() > 0.0); // the three areas drive apart
/// ```
pub fn compare_maps(
    table: &CityTable,
    traces_dir: &Path,
    maps: &[(String, RegionMap)],
    opts: &CompareOptions,
) -> Result<Vec<MapScore>, BuildError> {
    let codes = select_cities(table, traces_dir, opts.cities.as_deref())?;
    let indexes: Vec<RegionIndex> = maps.iter().map(|(_, m)| RegionIndex::new(m)).collect();
    let per_city: Vec<Vec<MapScore>> = codes
        .par_iter()
        .map(|code| -> Result<Vec<MapScore>, BuildError> {
            let (entry, traces) = read_city_traces(
                table,
                traces_dir,
                code,
                &opts.columns,
                opts.allow_incomplete,
            )?;
            let xy = projected_positions(&traces, &LocalProjection::new(entry.center)).map_err(
                |source| BuildError::Cluster {
                    city: code.clone(),
                    source,
                },
            )?;
            let (speeds, _) = speeds_and_headings(&traces, &xy);
            // Per timed point: its speed bin, its fold (segment parity) and where it is.
            let mut timed = Vec::new();
            let mut i = 0;
            for (s, segment) in traces.segments.iter().enumerate() {
                for p in segment {
                    if speeds[i].is_finite() {
                        timed.push((speed_bin(speeds[i]), s % 2, p.lat, p.lon));
                    }
                    i += 1;
                }
            }
            Ok(maps
                .iter()
                .zip(&indexes)
                .map(|((name, _), index)| {
                    // A map without the city scores nothing there.
                    let (regions, points, bits) = match index.city_index(code) {
                        None => (0, 0, None),
                        Some(city) => {
                            let points: Vec<(usize, usize, usize)> = timed
                                .iter()
                                .filter_map(|&(bin, fold, lat, lon)| {
                                    let hit = index.lookup_in_city(city, lat, lon)?;
                                    Some((bin, fold, hit.region))
                                })
                                .collect();
                            let (regions, bits) = speed_information(&points);
                            (regions, points.len(), bits)
                        }
                    };
                    MapScore {
                        map: name.clone(),
                        city: code.clone(),
                        regions,
                        points,
                        bits,
                    }
                })
                .collect())
        })
        .collect::<Result<_, _>>()?;
    Ok(per_city.into_iter().flatten().collect())
}

/// The regions among `points` (speed bin, fold 0 or 1, region) and their held-out speed
/// information in bits per point (`None` unless both folds hold points).
fn speed_information(points: &[(usize, usize, usize)]) -> (usize, Option<f64>) {
    let mut regions: Vec<usize> = points.iter().map(|p| p.2).collect();
    regions.sort_unstable();
    regions.dedup();
    let slot = |r: usize| regions.binary_search(&r).expect("a region of the points");
    // Counts per fold: the city's (row 0) and each region's (row 1 + slot).
    let rows = 1 + regions.len();
    let mut counts = [vec![0.0; rows * SPEED_BINS], vec![0.0; rows * SPEED_BINS]];
    for &(bin, fold, r) in points {
        counts[fold][bin] += 1.0;
        counts[fold][(1 + slot(r)) * SPEED_BINS + bin] += 1.0;
    }
    let log_p = |fitted: &[f64], row: usize, bin: usize| -> f64 {
        speed_log_p(&fitted[row * SPEED_BINS..(row + 1) * SPEED_BINS], bin) / std::f64::consts::LN_2
    };
    let saved: f64 = points
        .iter()
        .map(|&(bin, fold, r)| {
            let fitted = &counts[1 - fold];
            log_p(fitted, 1 + slot(r), bin) - log_p(fitted, 0, bin)
        })
        .sum();
    let both_folds = (0..2).all(|f| points.iter().any(|p| p.1 == f));
    (
        regions.len(),
        both_folds.then(|| saved / points.len() as f64),
    )
}

/// Per city, the map of the most speed information, and over all cities the map of the most
/// on average ([`mean_bits`]: points-weighted, among the cities every map has a score in):
/// `(per city, overall)`. A tie goes to the map given first (maps of the same regions score the same).
///
/// ```
/// use anyd_regions::{best_map, MapScore};
/// let row = |map: &str, city: &str, bits| MapScore { map: map.into(), city: city.into(),
///     regions: 3, points: 100, bits: Some(bits) };
/// let rows = [row("a", "MIA", 0.2), row("b", "MIA", 0.3), row("a", "PIT", 0.5), row("b", "PIT", 0.1)];
/// let (cities, overall) = best_map(&rows);
/// assert_eq!(cities, vec![("MIA".to_string(), "b".to_string()), ("PIT".to_string(), "a".to_string())]);
/// assert_eq!(overall.as_deref(), Some("a"));
/// ```
pub fn best_map(rows: &[MapScore]) -> (Vec<(String, String)>, Option<String>) {
    let mut cities: Vec<&str> = Vec::new();
    for r in rows {
        if !cities.contains(&r.city.as_str()) {
            cities.push(&r.city);
        }
    }
    let best = |scores: Vec<(&str, f64)>| {
        scores
            .into_iter()
            .reduce(|a, b| if b.1 > a.1 { b } else { a })
            .map(|(m, _)| m.to_string())
    };
    let per_city = cities
        .iter()
        .filter_map(|&city| {
            let scores = rows
                .iter()
                .filter(|r| r.city == city)
                .filter_map(|r| Some((r.map.as_str(), r.bits?)))
                .collect();
            best(scores).map(|m| (city.to_string(), m))
        })
        .collect();
    let means = mean_bits(rows);
    let overall = best(
        means
            .iter()
            .filter_map(|(m, bits)| Some((m.as_str(), (*bits)?)))
            .collect(),
    );
    (per_city, overall)
}

/// Each map's speed information over all cities, in the order the maps were given: the
/// points-weighted mean of its bits among the cities where every map has a score (so that every
/// map is averaged over the same points), or `None` where there is no such city. [`best_map`]
/// picks the highest of these.
///
/// ```
/// use anyd_regions::{mean_bits, MapScore};
/// let row = |map: &str, city: &str, points, bits| MapScore { map: map.into(), city: city.into(),
///     regions: 3, points, bits };
/// // DEN has no score for b, so both maps are averaged over MIA and PIT alone
/// let rows = [row("a", "MIA", 100, Some(0.2)), row("b", "MIA", 100, Some(0.3)),
///     row("a", "PIT", 300, Some(0.6)), row("b", "PIT", 300, Some(0.1)),
///     row("a", "DEN", 50, Some(0.9)), row("b", "DEN", 50, None)];
/// let means = mean_bits(&rows);
/// assert_eq!(means[0].0, "a");
/// assert!((means[0].1.unwrap() - 0.5).abs() < 1e-12 && (means[1].1.unwrap() - 0.15).abs() < 1e-12);
/// ```
pub fn mean_bits(rows: &[MapScore]) -> Vec<(String, Option<f64>)> {
    let mut maps: Vec<&str> = Vec::new();
    for r in rows {
        if !maps.contains(&r.map.as_str()) {
            maps.push(&r.map);
        }
    }
    let unscored: Vec<&str> = rows
        .iter()
        .filter(|r| r.bits.is_none())
        .map(|r| r.city.as_str())
        .collect();
    maps.iter()
        .map(|&m| {
            let (mut bits, mut points) = (0.0, 0usize);
            for r in rows
                .iter()
                .filter(|r| r.map == m && !unscored.contains(&r.city.as_str()))
            {
                bits += r.bits.unwrap_or(0.0) * r.points as f64;
                points += r.points;
            }
            (m.to_string(), (points > 0).then(|| bits / points as f64))
        })
        .collect()
}

/// The rows as an aligned text table.
///
/// ```
/// use anyd_regions::{format_compare_table, MapScore};
/// let row = MapScore { map: "paper.json".into(), city: "MIA".into(), regions: 3, points: 900,
///     bits: Some(0.1234) };
/// assert!(format_compare_table(&[row]).contains("paper.json"));
/// ```
pub fn format_compare_table(rows: &[MapScore]) -> String {
    let width = rows.iter().map(|r| r.map.len()).max().unwrap_or(3).max(3);
    let mut out = format!(
        "{:<6} {:<width$} {:>7} {:>9} {:>9}\n",
        "city", "map", "regions", "points", "bits/pt"
    );
    for r in rows {
        let bits = r
            .bits
            .map_or_else(|| "-".to_string(), |b| format!("{b:.4}"));
        out.push_str(&format!(
            "{:<6} {:<width$} {:>7} {:>9} {:>9}\n",
            r.city, r.map, r.regions, r.points, bits
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_region_that_drives_apart_saves_bits_and_one_that_does_not_saves_none() {
        // Two regions, slow (bin 5) and fast (bin 20), in both folds.
        let mut points = Vec::new();
        for i in 0..400 {
            points.push((if i % 2 == 0 { 5 } else { 20 }, (i / 2) % 2, i % 2));
        }
        let (regions, bits) = speed_information(&points);
        let bits = bits.unwrap();
        assert_eq!(regions, 2);
        // Nearly one bit (which of two speeds), less what the bins' prior takes.
        assert!(bits > 0.8 && bits < 1.0, "{bits}");
        // The same speeds in regions drawn across them: nothing saved, and a little lost (the
        // prior weighs more on a region's fewer points): many regions pay for themselves only
        // where they drive apart.
        let across: Vec<_> = points
            .iter()
            .enumerate()
            .map(|(i, &(b, f, _))| (b, f, (i / 4) % 2))
            .collect();
        let bits = speed_information(&across).1.unwrap();
        assert!(bits < 0.0 && bits > -0.2, "{bits}");
        // Nothing to hold out: no score.
        assert_eq!(speed_information(&[]), (0, None));
        let one_fold: Vec<_> = points.iter().filter(|p| p.1 == 0).copied().collect();
        assert_eq!(speed_information(&one_fold), (2, None));
    }
}
