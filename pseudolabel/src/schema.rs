//! The records the crate writes, in one place: what a run directory and its outputs hold.
//!
//! - `chunks/*.jsonl`, `labels.jsonl`, `rejected.jsonl`: [`LabelRecord`] (and `labels.parquet`,
//!   `rejected.parquet`, the same rows); `chunks/*.failed.jsonl`, `failed.jsonl`: [`FailedRecord`];
//! - `journal.jsonl`: [`JournalEntry`], one per finished chunk;
//! - `run.json`: [`RunManifest`], the identity a resumed run or a merge is checked against;
//! - `summary.json`: [`Summary`] ([`CityCounts`], [`Throughput`], [`CalibrationReport`]).
//!
//! Field order is file order: serde writes the fields as declared.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::convention::WAYPOINTS;
use crate::filter::{Calibration, Filter};
use crate::interface::Interface;
use crate::metrics::RiskRow;
use crate::pixels::JpegDecoding;

/// `schema` of `run.json`.
pub const RUN_SCHEMA: &str = "anyd.pseudolabel-run/1";

/// `schema` of `summary.json`.
pub const SUMMARY_SCHEMA: &str = "anyd.pseudolabel-summary/1";

/// One pseudo-label: a (frame, command) with the ensemble's mean waypoints and their variance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRecord {
    /// Position of the frame in the job's work order (manifest order, videos expanded).
    pub seq: usize,
    /// Frame id (`MIA-000123`, `MIA-0#35`).
    pub id: String,
    /// The input as written in the source (`MIA/MIA-000123.jpg`, `MIA-0.mp4#35`).
    pub source: String,
    pub city: String,
    /// Region id and its index in the vocabulary (the model's `region` input).
    pub region: String,
    pub region_index: usize,
    /// `gps` (looked up from lat/lon), `city` (no GPS: the city-level id) or `city_gps_outside`
    /// (GPS outside every city of the map: the city-level id); with a map that has no city-level
    /// ids (before anyd 0.2), `city_origin` / `city_origin_gps_outside` (the region nearest the
    /// city's origin).
    pub region_source: String,
    /// The branch: `left`, `forward` or `right`.
    pub command: String,
    /// The command the frame was recorded with, when the source says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recorded_command: Option<String>,
    /// m/s; `speed_imputed` when the source had none and the configured default was used.
    pub speed: f32,
    pub speed_imputed: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp: Option<f64>,
    /// Ensemble mean `[x, y]` per waypoint, metres, ego frame.
    pub waypoints: [[f32; 2]; WAYPOINTS],
    /// Per waypoint: variance of x + variance of y across members, m².
    pub variance: [f32; WAYPOINTS],
    /// Mean of `variance` (the filter's confidence score).
    pub score: f32,
    pub max_variance: f32,
    /// `sha256:` of each member model.
    pub models: Vec<String>,
}

/// A frame or video that could not be labelled, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailedRecord {
    /// Position of the frame in the job's work order.
    pub seq: usize,
    pub id: String,
    pub source: String,
    pub city: String,
    pub reason: String,
}

/// One finished chunk, as recorded in the journal.
///
/// The two hashes let a resumed run or a merge prove that the chunk files are still the ones that
/// were written (a truncated or edited chunk is redone, never silently short). Journals written
/// before they existed have none; their chunks are checked by record counts alone.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct JournalEntry {
    pub chunk: usize,
    /// Work items in the chunk.
    pub items: usize,
    /// Label records (three per labelled frame).
    pub records: usize,
    pub failed: usize,
    /// sha256 of the chunk's label file (`NNNNNN.jsonl`), hex.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub records_sha256: Option<String>,
    /// sha256 of the chunk's failure file (`NNNNNN.failed.jsonl`), hex.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failed_sha256: Option<String>,
}

/// Identity of a run directory: resuming with other inputs or settings is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunManifest {
    /// [`RUN_SCHEMA`].
    pub schema: String,
    /// sha256 over everything below except `shard` (equal across the shards of one job).
    pub job: String,
    pub shard: String,
    /// Items in the whole (unsharded) work order, and the hash of their ids in order.
    pub total_items: usize,
    pub work_order_sha256: String,
    /// `--columns` of CSV manifests (field → column), which the ids above do not show; absent when
    /// none were named.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub columns: BTreeMap<String, String>,
    /// Items of this shard.
    pub items: usize,
    pub chunk_size: usize,
    pub batch_size: usize,
    pub default_speed: f32,
    pub sample_rate: f64,
    /// Absent when exact (the default).
    #[serde(default, skip_serializing_if = "is_exact")]
    pub jpeg_decoding: JpegDecoding,
    /// [`PREPROCESSING_VERSION`](crate::PREPROCESSING_VERSION) of the binary that started the run (0: before it was recorded),
    /// so a run is never finished with other pixels than it started with.
    #[serde(default)]
    pub preprocessing: u32,
    pub models: Vec<String>,
    /// The ensemble's `[interface]`: it changes what the same model files are fed and how their
    /// output is read. Absent for models of anyd's convention.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interface: Option<Interface>,
    pub region_map_hash: String,
}

impl RunManifest {
    /// sha256 over everything but `job`, `shard` and `items`: the same for every shard of a job.
    pub(crate) fn job_hash(&self) -> String {
        let mut m = self.clone();
        m.job = String::new();
        m.shard = String::new();
        m.items = 0;
        format!(
            "sha256:{}",
            hex::encode(Sha256::digest(serde_json::to_vec(&m).expect("serialises")))
        )
    }

    /// The fields that differ from `now`, each as `field: <value here> before, <value> now`.
    pub(crate) fn describe_diff(&self, now: &RunManifest) -> String {
        let (va, vb) = (
            serde_json::to_value(self).unwrap(),
            serde_json::to_value(now).unwrap(),
        );
        let mut diffs = Vec::new();
        if let (Some(oa), Some(ob)) = (va.as_object(), vb.as_object()) {
            // Both sides' keys: a setting left at its default is absent from the file.
            let keys: std::collections::BTreeSet<&String> = oa.keys().chain(ob.keys()).collect();
            let show = |v: Option<&serde_json::Value>| {
                v.map_or("(default)".to_string(), |v| v.to_string())
            };
            for k in keys {
                if k != "job" && oa.get(k) != ob.get(k) {
                    diffs.push(format!(
                        "{k}: {} before, {} now",
                        show(oa.get(k)),
                        show(ob.get(k))
                    ));
                }
            }
        }
        diffs.join("; ")
    }
}

fn is_exact(d: &JpegDecoding) -> bool {
    *d == JpegDecoding::Exact
}

/// Counts of one city in the summary.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CityCounts {
    /// Frames labelled (each gives one label per command).
    pub frames: usize,
    pub kept: usize,
    pub rejected: usize,
    pub failed: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub threshold: Option<f32>,
    pub score_quantiles: BTreeMap<String, f64>,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// [`SUMMARY_SCHEMA`].
    pub schema: String,
    pub filter: Filter,
    /// Score threshold used (None for a per-city fraction: see each city).
    pub threshold: Option<f32>,
    pub frames: usize,
    pub labels: usize,
    pub kept: usize,
    pub rejected: usize,
    pub failed: usize,
    pub cities: BTreeMap<String, CityCounts>,
    pub score_quantiles: BTreeMap<String, f64>,
    /// What `--calibrate` found on the labelled frames.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationReport>,
    /// The ensemble's `[calibration]` (its default filter), when the run's models have one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ensemble_calibration: Option<Calibration>,
    /// What a user should know about the result, e.g. scores far outside the calibration's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    pub models: Vec<String>,
    pub region_map_hash: String,
    /// How JPEG frames were decoded (`exact`: the training code's pixels).
    pub jpeg_decoding: JpegDecoding,
    /// [`PREPROCESSING_VERSION`](crate::PREPROCESSING_VERSION) of the binary that made the labels.
    pub preprocessing: u32,
    pub shards: Vec<String>,
    /// Of the invocation that wrote this file (frames processed now, not skipped as finished).
    pub throughput: Throughput,
}

/// Timing of one invocation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Throughput {
    pub frames: usize,
    pub seconds: f64,
    pub frames_per_s: f64,
    pub resumed_chunks: usize,
}

/// What `--calibrate` found on the labelled frames: the risk–coverage table of their labels and the
/// row whose threshold was chosen (none when no threshold reaches the target ADE).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct CalibrationReport {
    pub chosen: Option<RiskRow>,
    /// Labelled labels scored.
    pub labels: usize,
    pub risk_coverage: Vec<RiskRow>,
}

impl Serialize for CalibrationReport {
    /// Written through a `serde_json::Value`, as `summary.json` always has been, so its bytes stay
    /// the same: keys in name order, and thresholds (`f32`) written as the `f64` they widen to
    /// (0.1 is `0.10000000149011612`). A derived `Serialize` would write other bytes.
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serde_json::json!({
            "labels": self.labels,
            "chosen": self.chosen,
            "risk_coverage": self.risk_coverage,
        })
        .serialize(serializer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(chosen: bool) -> CalibrationReport {
        let row = |threshold: f32, kept: usize| RiskRow {
            threshold,
            coverage: kept as f64 / 4.0,
            kept,
            ade: 0.1 * kept as f64,
            fde: 0.3,
        };
        CalibrationReport {
            chosen: chosen.then(|| row(0.1, 2)),
            labels: 4,
            risk_coverage: vec![row(0.05, 1), row(0.1, 2), row(0.7, 4)],
        }
    }

    fn summary(calibration: Option<CalibrationReport>) -> Summary {
        Summary {
            schema: SUMMARY_SCHEMA.into(),
            filter: Filter::Calibrate {
                labelled: "truth.jsonl".into(),
                target_ade: 0.25,
            },
            threshold: calibration
                .as_ref()
                .and_then(|c| c.chosen)
                .map(|r| r.threshold),
            frames: 2,
            labels: 6,
            kept: 2,
            rejected: 4,
            failed: 0,
            cities: BTreeMap::new(),
            score_quantiles: BTreeMap::from([("p50".to_string(), 0.2)]),
            calibration,
            ensemble_calibration: None,
            warnings: vec![],
            models: vec!["sha256:00".into()],
            region_map_hash: "sha256:11".into(),
            jpeg_decoding: JpegDecoding::Exact,
            preprocessing: 2,
            shards: vec!["0/1".into()],
            throughput: Throughput::default(),
        }
    }

    #[test]
    fn a_calibration_report_is_written_as_summary_json_always_wrote_it() {
        for r in [report(true), report(false)] {
            // What `summary.json` held before the report had a type.
            let untyped = serde_json::json!({
                "labels": r.labels,
                "chosen": r.chosen,
                "risk_coverage": r.risk_coverage,
            });
            assert_eq!(
                serde_json::to_vec_pretty(&r).unwrap(),
                serde_json::to_vec_pretty(&untyped).unwrap()
            );
        }
        let text = serde_json::to_string(&report(true)).unwrap();
        assert!(
            text.starts_with(
                r#"{"chosen":{"ade":0.2,"coverage":0.5,"fde":0.3,"kept":2,"threshold":0.10000000149011612},"labels":4,"#
            ),
            "{text}"
        );
    }

    #[test]
    fn a_summary_reads_back_what_it_wrote() {
        for calibration in [Some(report(true)), Some(report(false)), None] {
            let s = summary(calibration);
            let text = serde_json::to_string_pretty(&s).unwrap();
            assert_eq!(serde_json::from_str::<Summary>(&text).unwrap(), s, "{text}");
        }
    }
}
