//! The batch job: work order → chunks of decoded frames (thread pool) → batched ensemble
//! inference → chunk files + journal → filtered outputs.
//!
//! Crash safety: chunk `n` always holds the same frames (the work order is deterministic), each
//! finished chunk is renamed into place before the journal records it, and the final files are
//! assembled from the chunks in order. A run killed at any moment and started again with the same
//! arguments skips finished chunks and produces byte-identical outputs.

use std::collections::{BTreeMap, HashMap};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyd_regions::columns::ColumnMap;
use anyd_regions::lookup::RegionIndex;
use anyd_regions::map::RegionMap;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::ensemble::{self, Ensemble, EnsembleOptions};
use crate::eval::{self, Scored};
use crate::filter::{self, Calibration, Filter};
use crate::frames::{self, FrameKind, Source, VideoOptions, WorkItem};
use crate::model::{ModelError, COMMANDS};
use crate::pixels::JpegDecoding;
use crate::shard::Shard;
use crate::video::VideoStreams;
use crate::write::{
    self, AtomicFile, FailedRecord, Journal, JournalEntry, LabelRecord, WriteError,
};

/// Errors that stop a job (per-frame problems go to `failed.jsonl` instead).
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Frames(#[from] frames::FramesError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Filter(#[from] filter::FilterError),
    #[error("region map {path}: {problem}")]
    RegionMap { path: PathBuf, problem: String },
    #[error("{0}")]
    Config(String),
}

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Progress {
    /// A bar on a terminal, periodic log lines otherwise.
    #[default]
    Auto,
    Log,
    Quiet,
}

/// Everything a run needs; `anyd pseudolabel run` flags map one to one onto these fields.
#[derive(Debug, Clone, PartialEq)]
pub struct RunConfig {
    /// Model files, or one directory / `ensemble.toml`.
    pub models: Vec<PathBuf>,
    pub sources: Vec<Source>,
    /// Columns of CSV manifests named explicitly (`--columns`); other fields by alias.
    pub columns: ColumnMap,
    /// The `regions.json` the models were trained on.
    pub region_map: PathBuf,
    pub out: PathBuf,
    pub filter: Filter,
    /// Frames per inference batch.
    pub batch_size: usize,
    /// Frames per chunk (the unit of resumption).
    pub chunk_size: usize,
    /// Decode/resize threads.
    pub decode_threads: usize,
    /// How ONNX Runtime runs the members (threads, spinning, members side by side).
    pub ensemble: EnsembleOptions,
    /// Speed (m/s) used when a frame has none; such labels say `speed_imputed`.
    pub default_speed: f32,
    /// How JPEG frames are decoded before the resize ([`JpegDecoding::Exact`]: the training
    /// code's pixels).
    pub jpeg_decoding: JpegDecoding,
    pub video: VideoOptions,
    pub shard: Shard,
    pub progress: Progress,
}

impl RunConfig {
    /// The embedded default: models in `data/models`, the sample frames and videos, `data/regions.json`.
    ///
    /// ```
    /// let c = anyd_pseudolabel::RunConfig::with_defaults("out".into());
    /// assert!(c.models[0].ends_with("models"));
    /// assert_eq!(c.batch_size, 32);
    /// ```
    pub fn with_defaults(out: PathBuf) -> RunConfig {
        let data = anyd_regions::default_data_dir();
        RunConfig {
            models: vec![data.join("models")],
            sources: vec![
                Source::Manifest(data.join("frames").join("manifest.jsonl")),
                Source::Manifest(data.join("videos").join("manifest.jsonl")),
            ],
            columns: ColumnMap::default(),
            region_map: data.join("regions.json"),
            out,
            filter: Filter::Calibrated,
            batch_size: 32,
            chunk_size: 256,
            decode_threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2),
            ensemble: EnsembleOptions::default(),
            default_speed: 8.0,
            jpeg_decoding: JpegDecoding::Exact,
            video: VideoOptions::default(),
            shard: Shard::default(),
            progress: Progress::Auto,
        }
    }
}

/// Identity of a run directory: resuming with other inputs or settings is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunManifest {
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
    /// [`PREPROCESSING_VERSION`] of the binary that started the run (0: before it was recorded),
    /// so a run is never finished with other pixels than it started with.
    #[serde(default)]
    pub preprocessing: u32,
    pub models: Vec<String>,
    /// The ensemble's `[interface]`: it changes what the same model files are fed and how their
    /// output is read. Absent for models of anyd's convention.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interface: Option<crate::interface::Interface>,
    pub region_map_hash: String,
}

/// Version of the frames → pixels path (decoding, resizing, video conversion): bumped whenever a
/// change gives any frame other model inputs. 0: not recorded (older binaries: PIL-exact RGB and
/// grayscale JPEGs and PNGs, ffmpeg-scaled video frames, CMYK JPEGs through the image crate);
/// 2: video frames decoded at full size and resized like images, PIL-exact CMYK JPEGs.
pub const PREPROCESSING_VERSION: u32 = 2;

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
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration: Option<serde_json::Value>,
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
    /// [`PREPROCESSING_VERSION`] of the binary that made the labels.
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

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    pub summary: Summary,
    pub out: PathBuf,
}

impl RunReport {
    /// True when some frames failed (the CLI exits with the "partial" code).
    pub fn partial(&self) -> bool {
        self.summary.failed > 0
    }
}

const RUN_SCHEMA: &str = "anyd.pseudolabel-run/1";

/// Loads and checks the region map and the ensemble, before any frame is read.
pub fn load_models(config: &RunConfig) -> Result<(RegionMap, Ensemble), PipelineError> {
    let map = RegionMap::load(&config.region_map).map_err(|e| PipelineError::RegionMap {
        path: config.region_map.clone(),
        problem: e.to_string(),
    })?;
    let ensemble = Ensemble::open(&config.models, &config.ensemble)?;
    ensemble.region_inputs(&map)?;
    Ok((map, ensemble))
}

/// Runs (or resumes) a pseudo-labelling job and writes its outputs to `config.out`.
pub fn run(config: &RunConfig) -> Result<RunReport, PipelineError> {
    if config.batch_size == 0
        || config.chunk_size == 0
        || config.decode_threads == 0
        || config.ensemble.intra_threads == Some(0)
    {
        return Err(PipelineError::Config(
            "batch size, chunk size, decode threads and ONNX Runtime threads must be at least 1"
                .into(),
        ));
    }
    if !config.default_speed.is_finite() {
        return Err(PipelineError::Config(format!(
            "default speed {} is not a number",
            config.default_speed
        )));
    }
    let started = Instant::now();
    let (map, ensemble) = load_models(config)?;
    let calibration = ensemble::calibration_of(&config.models)?;
    let filter = config.filter.resolve(calibration.as_ref());
    match (&config.filter, &calibration) {
        (Filter::Calibrated, Some(c)) => tracing::info!(
            "filter: the ensemble's calibrated threshold, score <= {} m² (target ADE {} m{})",
            c.max_variance,
            c.target_ade,
            if c.source.is_empty() { String::new() } else { format!(", {}", c.source) }
        ),
        (Filter::Calibrated, None) => tracing::warn!(
            "filter: the ensemble has no [calibration] in its ensemble.toml, so the lowest-variance \
             half of this run's labels is kept, whatever their scores; calibrate it \
             (python -m anyd_train.export --calibration) or pass --max-variance / --calibrate"
        ),
        _ => {}
    }
    tracing::info!(
        "ONNX Runtime: {}; batch size {}, decode threads {}, JPEG decoding {}",
        ensemble.options().describe(),
        config.batch_size,
        config.decode_threads,
        config.jpeg_decoding
    );
    let all = frames::work_order(&config.sources, &config.video, &config.columns)?;
    let total_items = all.len();
    let mut ids = Sha256::new();
    for item in &all {
        ids.update(item.id.as_bytes());
        ids.update(b"\n");
    }
    let work_order_sha256 = format!("sha256:{}", hex::encode(ids.finalize()));
    let items: Vec<WorkItem> = all
        .into_iter()
        .filter(|i| config.shard.contains(&i.id))
        .collect();

    let mut manifest = RunManifest {
        schema: RUN_SCHEMA.into(),
        job: String::new(),
        shard: config.shard.to_string(),
        total_items,
        work_order_sha256,
        columns: config.columns.to_map(),
        items: items.len(),
        chunk_size: config.chunk_size,
        batch_size: config.batch_size,
        default_speed: config.default_speed,
        sample_rate: config.video.sample_rate,
        jpeg_decoding: config.jpeg_decoding,
        preprocessing: PREPROCESSING_VERSION,
        models: ensemble.spec().model_hashes(),
        interface: ensemble.spec().interface.clone(),
        region_map_hash: map.content_hash.clone(),
    };
    manifest.job = job_hash(&manifest);
    let out = &config.out;
    std::fs::create_dir_all(out.join("chunks")).map_err(|source| WriteError::Io {
        path: out.join("chunks"),
        source,
    })?;
    let run_json = out.join("run.json");
    if run_json.exists() {
        let text = std::fs::read_to_string(&run_json).map_err(|source| WriteError::Io {
            path: run_json.clone(),
            source,
        })?;
        let previous: RunManifest = serde_json::from_str(&text).map_err(|e| {
            PipelineError::Config(format!(
                "{}: not a run manifest ({e}); use an empty --out",
                run_json.display()
            ))
        })?;
        if previous != manifest {
            return Err(PipelineError::Config(format!(
                "{} holds a run with other inputs or settings ({}); resume with the same arguments or use another --out",
                out.display(),
                describe_manifest_diff(&previous, &manifest)
            )));
        }
    } else {
        write::atomic_write(&run_json, &pretty(&manifest))?;
    }

    let (mut journal, done) = Journal::open(&out.join("journal.jsonl"))?;
    let n_chunks = items.len().div_ceil(config.chunk_size);
    let pending: Vec<usize> = (0..n_chunks)
        .filter(|c| {
            !(done.contains_key(c)
                && write::chunk_records_path(out, *c).is_file()
                && write::chunk_failed_path(out, *c).is_file())
        })
        .collect();
    let resumed_chunks = n_chunks - pending.len();
    if resumed_chunks > 0 {
        tracing::info!(
            "resuming {}: {resumed_chunks} of {n_chunks} chunks already finished",
            out.display()
        );
    }

    let index = RegionIndex::new(&map);
    if let Some(warning) = map.city_level_warning() {
        tracing::warn!("{warning}");
    }
    let stats = process(
        config,
        &ensemble,
        &index,
        &items,
        &pending,
        &mut journal,
        n_chunks,
    )?;
    let elapsed = started.elapsed().as_secs_f64();
    let throughput = Throughput {
        frames: stats.frames,
        seconds: elapsed,
        frames_per_s: if elapsed > 0.0 {
            stats.frames as f64 / elapsed
        } else {
            0.0
        },
        resumed_chunks,
    };
    let summary = finalise(
        std::slice::from_ref(out),
        out,
        &filter,
        calibration.as_ref(),
        throughput,
        &[n_chunks],
        &manifest,
    )?;
    Ok(RunReport {
        summary,
        out: out.clone(),
    })
}

fn pretty<T: Serialize>(v: &T) -> Vec<u8> {
    let mut b = serde_json::to_vec_pretty(v).expect("serialises");
    b.push(b'\n');
    b
}

fn job_hash(m: &RunManifest) -> String {
    let mut m = m.clone();
    m.job = String::new();
    m.shard = String::new();
    m.items = 0;
    format!(
        "sha256:{}",
        hex::encode(Sha256::digest(serde_json::to_vec(&m).expect("serialises")))
    )
}

fn describe_manifest_diff(a: &RunManifest, b: &RunManifest) -> String {
    let (va, vb) = (
        serde_json::to_value(a).unwrap(),
        serde_json::to_value(b).unwrap(),
    );
    let mut diffs = Vec::new();
    if let (Some(oa), Some(ob)) = (va.as_object(), vb.as_object()) {
        // Both sides' keys: a setting left at its default is absent from the file.
        let keys: std::collections::BTreeSet<&String> = oa.keys().chain(ob.keys()).collect();
        let show =
            |v: Option<&serde_json::Value>| v.map_or("(default)".to_string(), |v| v.to_string());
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

/// A decoded frame ready for the ensemble.
struct Prepared {
    item: usize,
    pixels: Vec<f32>,
    speed: f32,
    speed_imputed: bool,
    region: usize,
    region_source: &'static str,
}

/// A batch of one chunk, decoded.
struct Batch {
    chunk: usize,
    last_of_chunk: bool,
    items: usize,
    ready: Vec<Prepared>,
    failed: Vec<(usize, String)>,
}

struct ProcessStats {
    frames: usize,
}

fn region_of(item: &WorkItem, index: &RegionIndex) -> Result<(usize, &'static str), String> {
    // Without GPS (or outside the map) the city-level id; a map without city-level ids (before
    // anyd 0.2) gives the region nearest the city's origin, and the source says so.
    let city = |outside: bool| {
        index
            .city_region(&item.city)
            .map(|hit| (hit.region, index.city_source(&hit, outside)))
    };
    if let (Some(lat), Some(lon)) = (item.lat, item.lon) {
        if let Some(hit) = index.lookup(lat, lon) {
            return Ok((hit.region, "gps"));
        }
        return city(true).ok_or_else(|| {
            format!(
                "GPS {lat},{lon} is outside the region map and city {:?} is not in it",
                item.city
            )
        });
    }
    city(false).ok_or_else(|| {
        format!(
            "city {:?} is not in the region map and the frame has no GPS",
            item.city
        )
    })
}

fn decode_batch(
    items: &[WorkItem],
    range: std::ops::Range<usize>,
    size: (usize, usize),
    config: &RunConfig,
    index: &RegionIndex,
    streams: &VideoStreams,
) -> (Vec<Prepared>, Vec<(usize, String)>) {
    // Units of decoding work: single images, or runs of consecutive frames of one video (read from
    // that video's ffmpeg process, which stays open for the next batch).
    let mut units: Vec<Vec<usize>> = Vec::new();
    for i in range {
        let same_video = match (&items[i].kind, units.last().and_then(|u| u.last())) {
            (FrameKind::VideoFrame { video, .. }, Some(&prev)) => {
                matches!(&items[prev].kind, FrameKind::VideoFrame { video: pv, .. } if Arc::ptr_eq(pv, video))
            }
            _ => false,
        };
        if same_video {
            units.last_mut().unwrap().push(i);
        } else {
            units.push(vec![i]);
        }
    }
    type Decoded = Vec<(usize, Result<Vec<f32>, String>)>;
    let decoded: Vec<Decoded> = units
        .par_iter()
        .map(|unit| match &items[unit[0]].kind {
            FrameKind::Image { dir } => {
                let path = dir.join(&items[unit[0]].source);
                vec![(
                    unit[0],
                    frames::load_image(&path, size, config.jpeg_decoding),
                )]
            }
            FrameKind::Broken { reason } => vec![(unit[0], Err(reason.clone()))],
            FrameKind::VideoFrame { video, .. } => {
                let indices: Vec<usize> = unit
                    .iter()
                    .map(|&i| match &items[i].kind {
                        FrameKind::VideoFrame { index, .. } => *index,
                        _ => unreachable!(),
                    })
                    .collect();
                unit.iter()
                    .copied()
                    .zip(streams.read(video, &indices, size))
                    .collect()
            }
        })
        .collect();
    let mut ready = Vec::new();
    let mut failed = Vec::new();
    for (i, result) in decoded.into_iter().flatten() {
        let item = &items[i];
        let outcome = result.and_then(|pixels| {
            let (region, region_source) = region_of(item, index)?;
            let (speed, speed_imputed) = match item.speed {
                Some(s) if s.is_finite() => (s as f32, false),
                Some(s) => return Err(format!("speed {s} is not a number")),
                None => (config.default_speed, true),
            };
            Ok(Prepared {
                item: i,
                pixels,
                speed,
                speed_imputed,
                region,
                region_source,
            })
        });
        match outcome {
            Ok(p) => ready.push(p),
            Err(reason) => failed.push((i, reason)),
        }
    }
    (ready, failed)
}

fn process(
    config: &RunConfig,
    ensemble: &Ensemble,
    index: &RegionIndex,
    items: &[WorkItem],
    pending: &[usize],
    journal: &mut Journal,
    n_chunks: usize,
) -> Result<ProcessStats, PipelineError> {
    let size = ensemble.spec().input_size;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(config.decode_threads)
        .thread_name(|i| format!("anyd-decode-{i}"))
        .build()
        .map_err(|e| {
            PipelineError::Config(format!(
                "starting {} decode threads: {e}",
                config.decode_threads
            ))
        })?;
    let total = items.len();
    let already: usize = (0..n_chunks)
        .filter(|c| !pending.contains(c))
        .map(|c| chunk_len(c, config.chunk_size, total))
        .sum();
    let progress = ProgressReporter::new(config.progress, total, already);
    let models = ensemble.spec().model_hashes();
    // Records name the map's region ids; the models get their own encoding of each region.
    let vocabulary = &index.map().vocabulary;
    let region_inputs = ensemble.region_inputs(index.map())?;
    let pause = std::env::var("ANYD_PSEUDOLABEL_CHUNK_PAUSE_MS")
        .ok()
        .and_then(|v| v.parse::<u64>().ok());
    let mut frames_done = 0usize;
    let streams = VideoStreams::new(&config.video);

    std::thread::scope(|scope| -> Result<(), PipelineError> {
        // Bounded: at most two decoded batches wait for the inference thread, so memory does not
        // grow with the manifest.
        let (tx, rx) = sync_channel::<Batch>(2);
        let pool = &pool;
        let streams = &streams;
        let producer = scope.spawn(move || {
            for &chunk in pending {
                let start = chunk * config.chunk_size;
                let end = (start + config.chunk_size).min(total);
                let mut b = start;
                while b < end {
                    let e = (b + config.batch_size).min(end);
                    let (ready, failed) =
                        pool.install(|| decode_batch(items, b..e, size, config, index, streams));
                    let batch = Batch {
                        chunk,
                        last_of_chunk: e == end,
                        items: e - b,
                        ready,
                        failed,
                    };
                    if tx.send(batch).is_err() {
                        return; // the consumer stopped on an error
                    }
                    b = e;
                }
            }
        });

        let mut records: Vec<LabelRecord> = Vec::new();
        let mut failed: Vec<FailedRecord> = Vec::new();
        let mut chunk_items = 0usize;
        let mut pixels: Vec<f32> = Vec::new();
        for batch in rx {
            chunk_items += batch.items;
            pixels.clear();
            let speed: Vec<f32> = batch.ready.iter().map(|p| p.speed).collect();
            let region: Vec<i64> = batch
                .ready
                .iter()
                .map(|p| region_inputs[p.region])
                .collect();
            for p in &batch.ready {
                pixels.extend_from_slice(&p.pixels);
            }
            let stats = ensemble.predict_batch(&pixels, &speed, &region)?;
            // Records in work order: merge ready and failed by item index.
            let mut ready = batch.ready.iter().zip(stats).peekable();
            let mut bad = batch.failed.iter().peekable();
            let mut failed_now = 0usize;
            loop {
                let take_ready = match (ready.peek(), bad.peek()) {
                    (Some((p, _)), Some((f, _))) => p.item < *f,
                    (Some(_), None) => true,
                    (None, Some(_)) => false,
                    (None, None) => break,
                };
                if take_ready {
                    let (p, s) = ready.next().unwrap();
                    let item = &items[p.item];
                    for (c, command) in COMMANDS.iter().enumerate() {
                        let b = &s.branches[c];
                        records.push(LabelRecord {
                            seq: item.seq,
                            id: item.id.clone(),
                            source: item.source.clone(),
                            city: item.city.to_string(),
                            region: vocabulary[p.region].clone(),
                            region_index: p.region,
                            region_source: p.region_source.to_string(),
                            command: command.to_string(),
                            recorded_command: item.command.as_deref().map(str::to_string),
                            speed: p.speed,
                            speed_imputed: p.speed_imputed,
                            timestamp: item.timestamp,
                            waypoints: b.mean,
                            variance: b.variance,
                            score: b.score,
                            max_variance: b.max_variance,
                            models: models.clone(),
                        });
                    }
                } else {
                    let (i, reason) = bad.next().unwrap();
                    let item = &items[*i];
                    failed.push(FailedRecord {
                        seq: item.seq,
                        id: item.id.clone(),
                        source: item.source.clone(),
                        city: item.city.to_string(),
                        reason: reason.clone(),
                    });
                    failed_now += 1;
                }
            }
            frames_done += batch.items;
            progress.advance(batch.items, failed_now);
            if batch.last_of_chunk {
                write::atomic_write(
                    &write::chunk_records_path(&config.out, batch.chunk),
                    &write::jsonl(&records),
                )?;
                write::atomic_write(
                    &write::chunk_failed_path(&config.out, batch.chunk),
                    &write::jsonl(&failed),
                )?;
                journal.append(&JournalEntry {
                    chunk: batch.chunk,
                    items: chunk_items,
                    records: records.len(),
                    failed: failed.len(),
                })?;
                records.clear();
                failed.clear();
                chunk_items = 0;
                if let Some(ms) = pause {
                    std::thread::sleep(Duration::from_millis(ms));
                }
            }
        }
        producer.join().expect("the decode thread does not panic");
        Ok(())
    })?;
    progress.finish();
    Ok(ProcessStats {
        frames: frames_done,
    })
}

fn chunk_len(chunk: usize, chunk_size: usize, total: usize) -> usize {
    let start = chunk * chunk_size;
    (start + chunk_size).min(total).saturating_sub(start)
}

struct ProgressReporter {
    bar: Option<indicatif::ProgressBar>,
    log: bool,
    total: usize,
    state: std::sync::Mutex<(usize, usize, Instant, Instant, usize)>,
}

impl ProgressReporter {
    fn new(mode: Progress, total: usize, already: usize) -> ProgressReporter {
        let terminal = std::io::stderr().is_terminal();
        let bar = (mode == Progress::Auto && terminal).then(|| {
            let bar = indicatif::ProgressBar::new(total as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} frames {per_sec} ETA {eta} {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar.set_position(already as u64);
            bar
        });
        let log = mode == Progress::Log || (mode == Progress::Auto && !terminal);
        let now = Instant::now();
        ProgressReporter {
            bar,
            log,
            total,
            state: std::sync::Mutex::new((already, 0, now, now, already)),
        }
    }

    fn advance(&self, frames: usize, failed: usize) {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.0 += frames;
        s.1 += failed;
        let ok_ratio = if s.0 > s.4 {
            1.0 - s.1 as f64 / (s.0 - s.4) as f64
        } else {
            1.0
        };
        if let Some(bar) = &self.bar {
            bar.set_position(s.0 as u64);
            bar.set_message(format!("{:.1}% decoded ok", ok_ratio * 100.0));
        } else if self.log && s.3.elapsed() >= Duration::from_secs(5) {
            let rate = (s.0 - s.4) as f64 / s.2.elapsed().as_secs_f64().max(1e-9);
            let eta = (self.total - s.0) as f64 / rate.max(1e-9);
            tracing::info!(
                "{}/{} frames, {rate:.1} frames/s, ETA {eta:.0} s, {} failed",
                s.0,
                self.total,
                s.1
            );
            s.3 = Instant::now();
        }
    }

    fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// Per-label facts the filter and summary need, gathered in one pass over the chunks.
struct Scan {
    labels: Vec<(f32, u32)>,
    cities: Vec<String>,
    city_frames: Vec<usize>,
    failed: Vec<usize>,
    calibration: Vec<Scored>,
    frames: usize,
}

/// Builds the final outputs of one or more run directories (shards) into `out`.
fn finalise(
    dirs: &[PathBuf],
    out: &Path,
    filter: &Filter,
    ensemble_calibration: Option<&Calibration>,
    throughput: Throughput,
    n_chunks: &[usize],
    manifest: &RunManifest,
) -> Result<Summary, PipelineError> {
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
                let (a, f) = eval::ade_fde(&r.waypoints, &t.paths[ci]);
                scan.calibration.push((r.score, a, f));
            }
        }
        scan.labels.push((r.score, c));
        Ok(())
    })?;
    let decision = filter::decide(
        filter,
        &scan.labels,
        &scan.cities,
        Some(&mut scan.calibration),
    )?;

    let mut labels = AtomicFile::create(&out.join("labels.jsonl"))?;
    let mut rejected = AtomicFile::create(&out.join("rejected.jsonl"))?;
    let mut failed = AtomicFile::create(&out.join("failed.jsonl"))?;
    let mut at = 0usize;
    for_each_line(dirs, n_chunks, |line| {
        let file = if line.failed {
            &mut failed
        } else {
            at += 1;
            if decision.keep[at - 1] {
                &mut labels
            } else {
                &mut rejected
            }
        };
        // Lines are copied as written: the final files are byte-for-byte the chunks' records.
        file.write_all(line.text.as_bytes())?;
        file.write_all(b"\n")
    })?;
    labels.finish()?;
    rejected.finish()?;
    failed.finish()?;
    // Columnar copies, streamed from the finished JSONL: same rows, same order, same bytes on resume.
    let mut footer = write::parquet::FooterMetadata {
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
        write::parquet::jsonl_to_parquet(
            &out.join(format!("{name}.jsonl")),
            &out.join(format!("{name}.parquet")),
            &footer,
        )?;
    }

    let quantiles = |mut v: Vec<f32>| {
        v.sort_by(|a, b| a.total_cmp(b));
        let mut q = BTreeMap::new();
        if !v.is_empty() {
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
                q.insert(name.to_string(), write::quantile(&v, p));
            }
        }
        q
    };
    let mut cities = BTreeMap::new();
    let mut per_city_scores: Vec<(String, Vec<f32>)> = Vec::new();
    for (c, name) in scan.cities.iter().enumerate() {
        let idx: Vec<usize> = (0..scan.labels.len())
            .filter(|&i| scan.labels[i].1 as usize == c)
            .collect();
        let kept = idx.iter().filter(|&&i| decision.keep[i]).count();
        let scores: Vec<f32> = idx.iter().map(|&i| scan.labels[i].0).collect();
        cities.insert(
            name.clone(),
            CityCounts {
                frames: scan.city_frames[c],
                kept,
                rejected: idx.len() - kept,
                failed: scan.failed[c],
                threshold: decision
                    .city_thresholds
                    .iter()
                    .find(|(n, _)| n == name)
                    .and_then(|(_, t)| *t),
                score_quantiles: quantiles(scores.clone()),
            },
        );
        per_city_scores.push((name.clone(), scores));
    }
    per_city_scores.sort_by(|a, b| a.0.cmp(&b.0));
    let kept = decision.keep.iter().filter(|k| **k).count();
    let score_quantiles = quantiles(scan.labels.iter().map(|l| l.0).collect());
    let warnings: Vec<String> = ensemble_calibration
        .zip(score_quantiles.get("p50"))
        .and_then(|(c, median)| c.warning(*median))
        .into_iter()
        .collect();
    let calibration = decision.calibration.as_ref().map(|(table, chosen)| {
        serde_json::json!({
            "labels": scan.calibration.len(),
            "chosen": chosen,
            "risk_coverage": table,
        })
    });
    let summary = Summary {
        schema: "anyd.pseudolabel-summary/1".into(),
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
    write::atomic_write(
        &out.join("histogram.png"),
        &write::histogram_png(&per_city_scores, decision.threshold)?,
    )?;
    write::atomic_write(&out.join("summary.json"), &pretty(&summary))?;
    Ok(summary)
}

/// One line of a run's chunk files.
struct Line {
    seq: usize,
    failed: bool,
    text: String,
    origin: PathBuf,
}

fn parse_line<T: for<'de> Deserialize<'de>>(line: &Line) -> Result<T, WriteError> {
    serde_json::from_str(&line.text).map_err(|e| WriteError::Parse {
        path: line.origin.clone(),
        line: 0,
        problem: format!("record {}: {e}", line.seq),
    })
}

/// The lines of one run directory's chunks, in work order (labels and failures interleaved by seq).
struct DirStream<'a> {
    dir: &'a Path,
    n_chunks: usize,
    next_chunk: usize,
    buf: std::collections::VecDeque<Line>,
}

impl DirStream<'_> {
    fn fill(&mut self) -> Result<(), WriteError> {
        #[derive(Deserialize)]
        struct Seq {
            seq: usize,
        }
        while self.buf.is_empty() && self.next_chunk < self.n_chunks {
            let chunk = self.next_chunk;
            self.next_chunk += 1;
            let mut lines = Vec::new();
            for (path, failed) in [
                (write::chunk_records_path(self.dir, chunk), false),
                (write::chunk_failed_path(self.dir, chunk), true),
            ] {
                let text = std::fs::read_to_string(&path).map_err(|source| WriteError::Io {
                    path: path.clone(),
                    source,
                })?;
                for (i, l) in text.lines().enumerate().filter(|(_, l)| !l.is_empty()) {
                    let seq = serde_json::from_str::<Seq>(l)
                        .map_err(|e| WriteError::Parse {
                            path: path.clone(),
                            line: i + 1,
                            problem: e.to_string(),
                        })?
                        .seq;
                    lines.push(Line {
                        seq,
                        failed,
                        text: l.to_string(),
                        origin: path.clone(),
                    });
                }
            }
            // Stable: the three command records of a frame keep their order.
            lines.sort_by_key(|l| l.seq);
            self.buf.extend(lines);
        }
        Ok(())
    }
}

/// Calls `f` on every chunk line of the directories, merged in work order (shards interleave).
fn for_each_line(
    dirs: &[PathBuf],
    n_chunks: &[usize],
    mut f: impl FnMut(Line) -> Result<(), WriteError>,
) -> Result<(), WriteError> {
    let mut streams: Vec<DirStream> = dirs
        .iter()
        .zip(n_chunks)
        .map(|(dir, &n)| DirStream {
            dir,
            n_chunks: n,
            next_chunk: 0,
            buf: Default::default(),
        })
        .collect();
    loop {
        let mut best: Option<(usize, usize)> = None;
        for (i, s) in streams.iter_mut().enumerate() {
            s.fill()?;
            if let Some(l) = s.buf.front() {
                if best.is_none_or(|(_, seq)| l.seq < seq) {
                    best = Some((i, l.seq));
                }
            }
        }
        let Some((i, _)) = best else { return Ok(()) };
        let line = streams[i].buf.pop_front().expect("peeked");
        f(line)?;
    }
}

fn shard_of(dir: &Path) -> Option<String> {
    let text = std::fs::read_to_string(dir.join("run.json")).ok()?;
    serde_json::from_str::<RunManifest>(&text)
        .ok()
        .map(|m| m.shard)
}

/// `anyd pseudolabel merge`: checks that shard directories are the complete, finished shards of one
/// job (same job hash, every shard index once, every chunk journaled, no frame id twice, item counts
/// adding up) and writes the filtered outputs over all of them to `out`.
pub fn merge(shards: &[PathBuf], out: &Path, filter: &Filter) -> Result<Summary, PipelineError> {
    let started = Instant::now();
    if shards.is_empty() {
        return Err(PipelineError::Config(
            "merge needs at least one shard directory".into(),
        ));
    }
    let mut manifests = Vec::new();
    for dir in shards {
        let path = dir.join("run.json");
        let text = std::fs::read_to_string(&path).map_err(|source| WriteError::Io {
            path: path.clone(),
            source,
        })?;
        let m: RunManifest = serde_json::from_str(&text).map_err(|e| {
            PipelineError::Config(format!("{}: not a run manifest: {e}", path.display()))
        })?;
        manifests.push(m);
    }
    let first = &manifests[0];
    let mut seen_shards = BTreeMap::new();
    let mut count = None;
    for (dir, m) in shards.iter().zip(&manifests) {
        if m.job != first.job {
            return Err(PipelineError::Config(format!(
                "{} is from another job than {} ({})",
                dir.display(),
                shards[0].display(),
                describe_manifest_diff(first, m)
            )));
        }
        let shard: Shard = m.shard.parse().map_err(PipelineError::Config)?;
        if *count.get_or_insert(shard.count) != shard.count {
            return Err(PipelineError::Config(format!(
                "{} is shard {} but others are of {}",
                dir.display(),
                m.shard,
                count.unwrap()
            )));
        }
        if let Some(other) = seen_shards.insert(shard.index, dir.clone()) {
            return Err(PipelineError::Config(format!(
                "shard {} appears twice: {} and {}",
                m.shard,
                other.display(),
                dir.display()
            )));
        }
    }
    let count = count.unwrap();
    if let Some(missing) = (0..count).find(|i| !seen_shards.contains_key(i)) {
        return Err(PipelineError::Config(format!(
            "shard {missing}/{count} is missing"
        )));
    }
    // Completeness: every chunk of every shard is journaled with its files present.
    let mut n_chunks = Vec::new();
    let mut items = 0usize;
    for (dir, m) in shards.iter().zip(&manifests) {
        let n = m.items.div_ceil(m.chunk_size);
        let (_, done) = Journal::open(&dir.join("journal.jsonl"))?;
        if let Some(c) =
            (0..n).find(|c| !done.contains_key(c) || !write::chunk_records_path(dir, *c).is_file())
        {
            return Err(PipelineError::Config(format!(
                "{} (shard {}) is unfinished: chunk {c} of {n} is not done; run that shard again to finish it",
                dir.display(),
                m.shard
            )));
        }
        let journaled: usize = done.values().filter(|e| e.chunk < n).map(|e| e.items).sum();
        if journaled != m.items {
            return Err(PipelineError::Config(format!(
                "{}: journal covers {journaled} of {} items",
                dir.display(),
                m.items
            )));
        }
        items += m.items;
        n_chunks.push(n);
    }
    if items != first.total_items {
        return Err(PipelineError::Config(format!(
            "the shards hold {items} frames but the job's work order has {}",
            first.total_items
        )));
    }
    // No frame twice, across labelled and failed records of all shards.
    let mut ids: std::collections::HashSet<String> =
        std::collections::HashSet::with_capacity(items);
    for_each_line(shards, &n_chunks, |line| {
        #[derive(Deserialize)]
        struct Id {
            id: String,
            #[serde(default)]
            command: Option<String>,
        }
        let r: Id = parse_line(&line)?;
        if !line.failed && r.command.as_deref() != Some(COMMANDS[0]) {
            return Ok(());
        }
        if !ids.insert(r.id.clone()) {
            return Err(WriteError::Invalid(format!(
                "frame {} appears more than once across the shards (again in {})",
                r.id,
                line.origin.display()
            )));
        }
        Ok(())
    })?;
    if ids.len() != items {
        return Err(PipelineError::Config(format!(
            "the shards' records name {} frames, expected {items}",
            ids.len()
        )));
    }
    drop(ids);
    std::fs::create_dir_all(out).map_err(|source| WriteError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    let elapsed = started.elapsed().as_secs_f64();
    let throughput = Throughput {
        frames: 0,
        seconds: elapsed,
        frames_per_s: 0.0,
        resumed_chunks: 0,
    };
    finalise(
        shards,
        out,
        &filter.resolve(None),
        None,
        throughput,
        &n_chunks,
        first,
    )
}
