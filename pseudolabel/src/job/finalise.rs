//! Finalising: the chunks of one or more run directories (a run, or the shards of a merge) → the
//! filter's decision → `labels.jsonl`, `rejected.jsonl`, `failed.jsonl`, their Parquet copies,
//! `histogram.png` and `summary.json`.
//!
//! Filtering happens here, over the scores stored with every chunk record, so a fraction sees all
//! scores and another filter only redoes this step. The chunks are read twice (facts, then
//! copying), so memory holds a few numbers per label, not the labels.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyd_io::AtomicFile;

use super::chunks::{for_each_line, parse_line};
use super::{run_dir, PipelineError};
use crate::convention::COMMANDS;
use crate::eval;
use crate::filter::{self, Calibration, Decision, Filter};
use crate::metrics::{self, Scored};
use crate::schema::{
    CalibrationReport, CityCounts, FailedRecord, LabelRecord, RunManifest, Summary, Throughput,
    SUMMARY_SCHEMA,
};
use crate::write::{self, FooterMetadata, WriteError};

/// Builds the final outputs of one or more run directories (shards) into `out`.
pub(super) fn finalise(
    dirs: &[PathBuf],
    out: &Path,
    filter: &Filter,
    ensemble_calibration: Option<&Calibration>,
    throughput: Throughput,
    n_chunks: &[usize],
    manifest: &RunManifest,
) -> Result<Summary, PipelineError> {
    let mut scan = Scan::read(dirs, n_chunks, filter)?;
    let decision = filter::decide(
        filter,
        &scan.labels,
        &scan.cities,
        Some(&mut scan.calibration),
    )?;
    write_label_files(dirs, n_chunks, out, &decision)?;
    write_parquet_copies(out, filter, &decision, manifest)?;

    let mut cities = BTreeMap::new();
    let mut per_city_scores: Vec<write::CityScores> = Vec::new();
    for (c, name) in scan.cities.iter().enumerate() {
        let idx: Vec<usize> = (0..scan.labels.len())
            .filter(|&i| scan.labels[i].1 as usize == c)
            .collect();
        let kept = idx.iter().filter(|&&i| decision.keep[i]).count();
        let scores: Vec<f32> = idx.iter().map(|&i| scan.labels[i].0).collect();
        let threshold = decision
            .city_thresholds
            .iter()
            .find(|(n, _)| n == name)
            .and_then(|(_, t)| *t);
        cities.insert(
            name.clone(),
            CityCounts {
                frames: scan.city_frames[c],
                kept,
                rejected: idx.len() - kept,
                failed: scan.failed[c],
                threshold,
                score_quantiles: score_quantiles(scores.clone()),
            },
        );
        per_city_scores.push(write::CityScores {
            city: name.clone(),
            scores,
            kept,
            rejected: idx.len() - kept,
            threshold: threshold.or(decision.threshold),
        });
    }
    per_city_scores.sort_by(|a, b| a.city.cmp(&b.city));
    let kept = decision.keep.iter().filter(|k| **k).count();
    let score_quantiles = score_quantiles(scan.labels.iter().map(|l| l.0).collect());
    let warnings: Vec<String> = ensemble_calibration
        .zip(score_quantiles.get("p50"))
        .and_then(|(c, median)| c.warning(*median))
        .into_iter()
        .collect();
    let calibration = decision
        .calibration
        .as_ref()
        .map(|(table, chosen)| CalibrationReport {
            chosen: *chosen,
            labels: scan.calibration.len(),
            risk_coverage: table.clone(),
        });
    let summary = Summary {
        schema: SUMMARY_SCHEMA.into(),
        filter: filter.clone(),
        threshold: decision.threshold,
        frames: scan.frames,
        labels: scan.labels.len(),
        kept,
        rejected: scan.labels.len() - kept,
        failed: scan.failed.iter().sum(),
        cities,
        score_quantiles,
        calibration,
        ensemble_calibration: ensemble_calibration.cloned(),
        warnings,
        models: manifest.models.clone(),
        region_map_hash: manifest.region_map_hash.clone(),
        jpeg_decoding: manifest.jpeg_decoding,
        preprocessing: manifest.preprocessing,
        shards: dirs
            .iter()
            .map(|d| shard_of(d).unwrap_or_default())
            .collect(),
        throughput,
    };
    write_figures(out, &per_city_scores, &summary)?;
    write::write_atomic(&out.join("summary.json"), &write::pretty_json(&summary))?;
    Ok(summary)
}

/// `histogram.png`, `kept_by_city.png`, and with a calibration `risk_coverage.png` (a run without
/// one removes an earlier run's, which would describe another filter).
fn write_figures(
    out: &Path,
    cities: &[write::CityScores],
    summary: &Summary,
) -> Result<(), PipelineError> {
    write::write_atomic(&out.join("histogram.png"), &write::histogram_png(cities)?)?;
    write::write_atomic(
        &out.join("kept_by_city.png"),
        &write::kept_by_city_png(cities)?,
    )?;
    let risk_coverage = out.join("risk_coverage.png");
    match &summary.calibration {
        Some(c) => {
            let target = match &summary.filter {
                Filter::Calibrate { target_ade, .. } => Some(*target_ade),
                _ => None,
            };
            let title = format!(
                "Risk–coverage of the {} labels of labelled frames (--calibrate)",
                c.labels
            );
            let png =
                write::risk_coverage_png(&c.risk_coverage, c.chosen.as_ref(), target, &title)?;
            write::write_atomic(&risk_coverage, &png)?;
        }
        None => match std::fs::remove_file(&risk_coverage) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(write::io(&risk_coverage)(e).into()),
        },
    }
    Ok(())
}

/// Per-label facts the filter and summary need, gathered in one pass over the chunks.
struct Scan {
    /// `(score, city index)` per label, in record order.
    labels: Vec<(f32, u32)>,
    cities: Vec<String>,
    city_frames: Vec<usize>,
    failed: Vec<usize>,
    /// The labels of `--calibrate`'s labelled frames, scored against their truth.
    calibration: Vec<Scored>,
    frames: usize,
}

impl Scan {
    fn read(dirs: &[PathBuf], n_chunks: &[usize], filter: &Filter) -> Result<Scan, PipelineError> {
        let truth = match filter {
            Filter::Calibrate { labelled, .. } => Some(eval::load_truth(labelled)?),
            _ => None,
        };
        let mut city_index: HashMap<String, u32> = HashMap::new();
        let mut scan = Scan {
            labels: vec![],
            cities: vec![],
            city_frames: vec![],
            failed: vec![],
            calibration: vec![],
            frames: 0,
        };
        let mut city_of = |scan: &mut Scan, city: &str| -> u32 {
            *city_index.entry(city.to_string()).or_insert_with(|| {
                scan.cities.push(city.to_string());
                scan.city_frames.push(0);
                scan.failed.push(0);
                (scan.cities.len() - 1) as u32
            })
        };
        for_each_line(dirs, n_chunks, |line| {
            if line.failed {
                let f: FailedRecord = parse_line(&line)?;
                let c = city_of(&mut scan, &f.city);
                scan.failed[c as usize] += 1;
                return Ok(());
            }
            let r: LabelRecord = parse_line(&line)?;
            let c = city_of(&mut scan, &r.city);
            if r.command == COMMANDS[0] {
                scan.city_frames[c as usize] += 1;
                scan.frames += 1;
            }
            if let Some(t) = truth.as_ref().and_then(|t| t.get(&r.id)) {
                if let Some(ci) = COMMANDS.iter().position(|x| *x == r.command) {
                    let (a, f) = metrics::ade_fde(&r.waypoints, &t.paths[ci]);
                    scan.calibration.push((r.score, a, f));
                }
            }
            scan.labels.push((r.score, c));
            Ok(())
        })?;
        Ok(scan)
    }
}

/// Copies every chunk line to `labels.jsonl`, `rejected.jsonl` or `failed.jsonl`, as written: the
/// final files are byte for byte the chunks' records.
fn write_label_files(
    dirs: &[PathBuf],
    n_chunks: &[usize],
    out: &Path,
    decision: &Decision,
) -> Result<(), PipelineError> {
    let create = |name: &str| {
        let path = out.join(name);
        AtomicFile::create(&path)
            .map(|file| (file, path.clone()))
            .map_err(|source| WriteError::Io { path, source })
    };
    let mut labels = create("labels.jsonl")?;
    let mut rejected = create("rejected.jsonl")?;
    let mut failed = create("failed.jsonl")?;
    let mut at = 0usize;
    for_each_line(dirs, n_chunks, |line| {
        let (file, path) = if line.failed {
            &mut failed
        } else {
            at += 1;
            if decision.keep[at - 1] {
                &mut labels
            } else {
                &mut rejected
            }
        };
        file.write_all(line.text.as_bytes())
            .and_then(|()| file.write_all(b"\n"))
            .map_err(|source| WriteError::Io {
                path: path.clone(),
                source,
            })
    })?;
    for (file, path) in [labels, rejected, failed] {
        file.commit()
            .map_err(|source| WriteError::Io { path, source })?;
    }
    Ok(())
}

/// `labels.parquet` and `rejected.parquet`, streamed from the finished JSONL: the same rows in the
/// same order, the same bytes on resume.
fn write_parquet_copies(
    out: &Path,
    filter: &Filter,
    decision: &Decision,
    manifest: &RunManifest,
) -> Result<(), PipelineError> {
    let mut footer = FooterMetadata {
        subset: String::new(),
        filter: serde_json::to_string(filter).expect("filters serialise"),
        threshold: decision.threshold,
        city_thresholds: decision.city_thresholds.clone(),
        region_map_hash: manifest.region_map_hash.clone(),
        models: manifest.models.clone(),
        jpeg_decoding: manifest.jpeg_decoding.to_string(),
        preprocessing: manifest.preprocessing,
    };
    for (name, subset) in [("labels", "kept"), ("rejected", "rejected")] {
        footer.subset = subset.into();
        write::jsonl_to_parquet(
            &out.join(format!("{name}.jsonl")),
            &out.join(format!("{name}.parquet")),
            &footer,
        )?;
    }
    Ok(())
}

/// The summary's score quantiles: min, p10, p25, p50, p75, p90, p99, max (none without scores).
fn score_quantiles(mut scores: Vec<f32>) -> BTreeMap<String, f64> {
    scores.sort_by(|a, b| a.total_cmp(b));
    let mut q = BTreeMap::new();
    if !scores.is_empty() {
        for (name, p) in [
            ("min", 0.0),
            ("p10", 0.1),
            ("p25", 0.25),
            ("p50", 0.5),
            ("p75", 0.75),
            ("p90", 0.9),
            ("p99", 0.99),
            ("max", 1.0),
        ] {
            q.insert(name.to_string(), quantile(&scores, p));
        }
    }
    q
}

/// Quantiles (linear interpolation between order statistics) of sorted values.
fn quantile(sorted: &[f32], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let frac = pos - lo as f64;
    sorted[lo] as f64 * (1.0 - frac) + sorted[hi] as f64 * frac
}

/// The shard a run directory holds, from its `run.json`.
fn shard_of(dir: &Path) -> Option<String> {
    let (_, manifest) = run_dir::read_manifest(dir).ok()?;
    manifest.ok().map(|m| m.shard)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantile_interpolates_between_order_statistics() {
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.5), 3.0);
        assert_eq!(quantile(&[1.0, 2.0], 0.25), 1.25);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
