//! The batch job end to end on real files, real ffmpeg and a real ONNX Runtime.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyd_pseudolabel::{Ensemble, FailedRecord, Filter, FrameInput, LabelRecord, Source, COMMANDS};
use common::*;

fn read<T: for<'de> serde::Deserialize<'de>>(path: &Path) -> Vec<T> {
    let mut out = Vec::new();
    anyd_pseudolabel::read_jsonl(path, |r| {
        out.push(r);
        Ok(())
    })
    .unwrap();
    out
}

fn all_labels(out: &Path) -> Vec<LabelRecord> {
    let mut v: Vec<LabelRecord> = read(&out.join("labels.jsonl"));
    v.extend(read::<LabelRecord>(&out.join("rejected.jsonl")));
    let cmd = |c: &str| COMMANDS.iter().position(|x| *x == c).unwrap();
    v.sort_by_key(|r| (r.seq, cmd(&r.command)));
    v
}

fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    sealed_map_file(dir.path(), "regions.json");
    let manifest = write_dataset(&dir.path().join("data"));
    (dir, manifest)
}

#[test]
fn run_labels_frames_and_videos_and_records_failures() {
    let (dir, manifest) = setup();
    let c = small_run(dir.path(), &manifest, "out");
    let report = anyd_pseudolabel::run(&c).unwrap();
    assert!(report.partial());
    let s = &report.summary;
    assert_eq!(s.frames, DATASET_LABELLED);
    assert_eq!(s.labels, 3 * DATASET_LABELLED);
    assert_eq!(s.failed, DATASET_FAILED);
    assert_eq!(s.kept + s.rejected, s.labels);

    let failed: Vec<FailedRecord> = read(&c.out.join("failed.jsonl"));
    let reasons: HashMap<&str, &str> = failed
        .iter()
        .map(|f| (f.id.as_str(), f.reason.as_str()))
        .collect();
    assert!(reasons["corrupt"].contains("decoding"), "{reasons:?}");
    assert!(reasons["missing"].contains("missing.png"), "{reasons:?}");
    assert!(
        reasons["elsewhere"].contains("\"XXX\" is not in the region map"),
        "{reasons:?}"
    );
    assert!(
        reasons["MIA-broken"].contains("unreadable video"),
        "{reasons:?}"
    );

    let labels = all_labels(&c.out);
    // Every item of the work order is one labelled frame or one failure, numbered 0..n in order.
    let mut seqs: Vec<usize> = labels.iter().map(|r| r.seq).collect();
    seqs.dedup();
    seqs.extend(failed.iter().map(|f| f.seq));
    seqs.sort_unstable();
    assert_eq!(
        seqs,
        (0..DATASET_LABELLED + DATASET_FAILED).collect::<Vec<_>>()
    );
    // Every labelled frame has exactly three records, one per command, in order.
    let mut per_frame: HashMap<&str, Vec<&str>> = HashMap::new();
    for r in &labels {
        per_frame.entry(&r.id).or_default().push(&r.command);
        assert_eq!(r.models, report.summary.models);
    }
    assert_eq!(per_frame.len(), DATASET_LABELLED);
    // The records' command order, spelled out (not COMMANDS): it is the files' contract.
    assert!(per_frame
        .values()
        .all(|c| c == &["left", "forward", "right"]));

    // Uniform frames: labels equal the values numpy computed for those colours, speeds, regions.
    let e = expected();
    for (k, case) in e["uniform"].as_array().unwrap().iter().enumerate() {
        let recs: Vec<&LabelRecord> = labels
            .iter()
            .filter(|r| r.id == format!("uniform-{k}"))
            .collect();
        assert_eq!(recs.len(), 3);
        for (b, r) in recs.iter().enumerate() {
            assert_eq!(r.region_source, "gps");
            assert_eq!(r.region_index as i64, case["region"].as_i64().unwrap());
            assert!(!r.speed_imputed);
            let want = &case["stats"][b];
            let mean: Vec<f32> = r.waypoints.iter().flatten().copied().collect();
            let want_mean: Vec<f64> = flatten_points(&want["mean"]);
            assert_close("mean", &mean, &serde_json::json!(want_mean), 1e-4);
            assert_close("variance", &r.variance, &want["variance"], 1e-4);
            assert_close(
                "score",
                &[r.score],
                &serde_json::json!([want["score"]]),
                1e-4,
            );
        }
    }

    // Patterned JPEGs: what the pipeline wrote equals preprocess + predict on the decoded file.
    let ensemble = Ensemble::load(&seeds()).unwrap();
    let index =
        anyd_regions::RegionIndex::new(&anyd_regions::RegionMap::load(&c.region_map).unwrap());
    for k in [0usize, 1, 4, 7] {
        let city = if k % 2 == 0 { "MIA" } else { "PIT" };
        let id = format!("{city}-{k:06}");
        let r: Vec<&LabelRecord> = labels.iter().filter(|r| r.id == id).collect();
        // Decoded as the pipeline does (libjpeg-turbo, PIL's decoder), not by the image crate.
        let jpeg = std::fs::read(
            manifest
                .parent()
                .unwrap()
                .join(format!("{city}/frame-{k:03}.jpg")),
        )
        .unwrap();
        let img = anyd_pseudolabel::decode(&jpeg).unwrap();
        let (want_source, want_region) = if k % 3 == 0 {
            ("city", index.city_region(city).unwrap().region)
        } else {
            let (lat, lon) = if city == "MIA" {
                (25.76, -80.18)
            } else {
                (40.43, -79.98)
            };
            ("gps", index.lookup(lat, lon).unwrap().region)
        };
        assert_eq!(r[0].region_source, want_source, "{id}");
        assert_eq!(r[0].region_index, want_region, "{id}");
        if want_source == "city" {
            // no GPS: the city-level id (the code itself), never one of its neighbourhoods
            assert_eq!(r[0].region, city, "{id}");
        }
        assert_eq!(r[0].speed_imputed, k % 4 == 0, "{id}");
        let speed = if k % 4 == 0 { 8.0 } else { k as f32 * 0.7 };
        assert_eq!(r[0].speed, speed);
        let stats = ensemble
            .predict(&[FrameInput {
                pixels: anyd_pseudolabel::model_input(&img, ensemble.spec().input_size),
                speed,
                region: want_region as i64,
            }])
            .unwrap();
        for (b, (rec, want)) in r.iter().zip(&stats[0].branches).enumerate() {
            assert_eq!(rec.waypoints, want.mean, "{id} branch {b}");
            assert_eq!(rec.score, want.score, "{id} branch {b}");
        }
    }

    // The video: sampled at 2 frames/s from 10 fps, ids video#frame_index, per-frame speed.
    let video: Vec<&LabelRecord> = labels
        .iter()
        .filter(|r| r.id.starts_with("PIT-drive#") && r.command == "forward")
        .collect();
    let ids: Vec<&str> = video.iter().map(|r| r.id.as_str()).collect();
    assert_eq!(
        ids,
        [
            "PIT-drive#0",
            "PIT-drive#5",
            "PIT-drive#10",
            "PIT-drive#15",
            "PIT-drive#20"
        ]
    );
    assert_eq!(video[2].speed, 6.0);
    assert_eq!(video[2].source, "PIT/drive.mp4#10");
    assert_eq!(video[0].region_source, "city");
    assert_eq!(video[0].region, "PIT");
    // Different frames of the test pattern give different labels.
    assert_ne!(video[0].waypoints, video[1].waypoints);

    // Summary and histogram.
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(c.out.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["cities"]["MIA"]["failed"], 3);
    assert_eq!(summary["cities"]["PIT"]["frames"], 1 + 10 + 5);
    assert!(summary["score_quantiles"]["p50"].as_f64().unwrap() > 0.0);
    let png = image::open(c.out.join("histogram.png")).unwrap();
    assert!(png.height() >= 2 * 80);
}

#[test]
fn each_filter_mode_keeps_what_it_says() {
    let (dir, manifest) = setup();
    let mut c = small_run(dir.path(), &manifest, "absolute");
    let median = anyd_pseudolabel::run(&c).unwrap().summary.score_quantiles["p50"] as f32;
    // An absolute threshold: kept labels at or below it, rejected above.
    c.filter = Filter::MaxVariance(median);
    let s = anyd_pseudolabel::run(&c).unwrap().summary;
    let kept: Vec<LabelRecord> = read(&c.out.join("labels.jsonl"));
    let rejected: Vec<LabelRecord> = read(&c.out.join("rejected.jsonl"));
    assert!(!kept.is_empty() && !rejected.is_empty());
    assert!(kept.iter().all(|r| r.score <= median) && rejected.iter().all(|r| r.score > median));
    assert_eq!(s.threshold, Some(median));
    let all_scores: Vec<f32> = all_labels(&c.out).iter().map(|r| r.score).collect();

    // Re-finalising the same run directory with another filter reuses the chunks.
    let mut c2 = c.clone();
    c2.filter = Filter::Keep {
        fraction: 0.25,
        per_city: false,
    };
    let s = anyd_pseudolabel::run(&c2).unwrap().summary;
    assert_eq!(
        s.throughput.resumed_chunks,
        s.throughput.resumed_chunks.max(1)
    );
    let kept: Vec<LabelRecord> = read(&c.out.join("labels.jsonl"));
    let n = all_scores.len();
    assert_eq!(kept.len(), (0.25 * n as f64).round() as usize);
    let mut sorted = all_scores.clone();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let max_kept = kept.iter().map(|r| r.score).fold(0f32, f32::max);
    assert_eq!(max_kept, sorted[kept.len() - 1]);

    // Per city: each city keeps its own lowest half.
    c2.filter = Filter::Keep {
        fraction: 0.5,
        per_city: true,
    };
    anyd_pseudolabel::run(&c2).unwrap();
    let kept: Vec<LabelRecord> = read(&c.out.join("labels.jsonl"));
    let labels = all_labels(&c.out);
    for city in ["MIA", "PIT"] {
        let mut scores: Vec<f32> = labels
            .iter()
            .filter(|r| r.city == city)
            .map(|r| r.score)
            .collect();
        scores.sort_by(|a, b| a.total_cmp(b));
        let k = (0.5 * scores.len() as f64).round() as usize;
        let city_kept: Vec<f32> = kept
            .iter()
            .filter(|r| r.city == city)
            .map(|r| r.score)
            .collect();
        assert_eq!(city_kept.len(), k, "{city}");
        assert!(city_kept.iter().all(|s| *s <= scores[k - 1]), "{city}");
    }

    // Calibration: truth for the patterned frames = the forward label shifted by a per-frame amount,
    // so ADE grows with the frame index; the chosen threshold is the largest with ADE <= target.
    let truth_path = dir.path().join("labelled.jsonl");
    let mut truth = String::new();
    let mut offsets: HashMap<String, f64> = HashMap::new();
    for (i, r) in labels
        .iter()
        .filter(|r| r.command == "forward" && r.id.contains("-0000"))
        .enumerate()
    {
        let off = 0.1 * i as f64;
        offsets.insert(r.id.clone(), off);
        let path: Vec<[f64; 2]> = r
            .waypoints
            .iter()
            .map(|p| [p[0] as f64 + off, p[1] as f64])
            .collect();
        let far: Vec<[f64; 2]> = r
            .waypoints
            .iter()
            .map(|p| [p[0] as f64 + 100.0, p[1] as f64])
            .collect();
        truth.push_str(
            &serde_json::json!({"id": r.id, "city": r.city, "command": "forward",
            "waypoints": {"left": far, "forward": path, "right": far}})
            .to_string(),
        );
        truth.push('\n');
    }
    std::fs::write(&truth_path, truth).unwrap();
    c2.filter = Filter::Calibrate {
        labelled: truth_path.clone(),
        target_ade: 5.0,
    };
    let s = anyd_pseudolabel::run(&c2).unwrap().summary;
    let t = s.threshold.expect("a threshold reaches ADE 5 m");
    // Independent check: among labelled records, cumulative ADE by score.
    let truth_map = anyd_pseudolabel::load_truth(&truth_path).unwrap();
    let mut pts: Vec<(f32, f64)> = labels
        .iter()
        .filter_map(|r| {
            let tr = truth_map.get(&r.id)?;
            let c = COMMANDS.iter().position(|c| *c == r.command).unwrap();
            Some((
                r.score,
                anyd_pseudolabel::ade_fde(&r.waypoints, &tr.paths[c]).0,
            ))
        })
        .collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    let ade_at = |thr: f32| {
        let kept: Vec<f64> = pts.iter().filter(|p| p.0 <= thr).map(|p| p.1).collect();
        kept.iter().sum::<f64>() / kept.len() as f64
    };
    assert!(ade_at(t) <= 5.0);
    for p in pts.iter().filter(|p| p.0 > t) {
        assert!(
            ade_at(p.0) > 5.0,
            "threshold {} would also meet the target",
            p.0
        );
    }
    let kept: Vec<LabelRecord> = read(&c.out.join("labels.jsonl"));
    assert!(kept.iter().all(|r| r.score <= t));
    assert!(s.calibration.is_some());
}

#[test]
fn shards_merged_equal_an_unsharded_run() {
    let (dir, manifest) = setup();
    let whole = small_run(dir.path(), &manifest, "whole");
    anyd_pseudolabel::run(&whole).unwrap();
    let mut shard_dirs = Vec::new();
    for i in 0..3 {
        let mut c = small_run(dir.path(), &manifest, &format!("shard{i}"));
        c.shard = anyd_pseudolabel::Shard::new(i, 3).unwrap();
        let r = anyd_pseudolabel::run(&c).unwrap();
        assert!(r.summary.frames < DATASET_LABELLED);
        shard_dirs.push(c.out);
    }
    // Incomplete shard sets are refused.
    let err = anyd_pseudolabel::merge(
        &shard_dirs[..2],
        &dir.path().join("bad"),
        &Filter::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("shard 2/3 is missing"), "{err}");
    let err = anyd_pseudolabel::merge(
        &[
            shard_dirs[0].clone(),
            shard_dirs[0].clone(),
            shard_dirs[1].clone(),
        ],
        &dir.path().join("bad"),
        &Filter::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("appears twice"), "{err}");

    // A directory that is not there is named as such (not as a file being written).
    let err = anyd_pseudolabel::merge(
        &[shard_dirs[0].clone(), dir.path().join("no-such-shard")],
        &dir.path().join("bad"),
        &Filter::Calibrated,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("shard directory")
            && err.contains("no-such-shard")
            && err.contains("does not exist"),
        "{err}"
    );

    // A plain merge (no filter flag) takes the filter the shards ran with.
    let merged = dir.path().join("merged");
    let s = anyd_pseudolabel::merge(&shard_dirs, &merged, &Filter::Calibrated).unwrap();
    assert_eq!(s.frames, DATASET_LABELLED);
    let whole_summary: anyd_pseudolabel::Summary =
        serde_json::from_slice(&std::fs::read(whole.out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s.filter, whole_summary.filter);
    assert_eq!(s.threshold, whole_summary.threshold);
    assert_eq!(s.ensemble_calibration, whole_summary.ensemble_calibration);
    for f in [
        "labels.jsonl",
        "rejected.jsonl",
        "failed.jsonl",
        "histogram.png",
        "kept_by_city.png",
    ] {
        assert_eq!(
            std::fs::read(whole.out.join(f)).unwrap(),
            std::fs::read(merged.join(f)).unwrap(),
            "{f}"
        );
    }

    // An explicit filter replaces the shards' own.
    let s = anyd_pseudolabel::merge(
        &shard_dirs,
        &dir.path().join("max"),
        &Filter::MaxVariance(0.0),
    )
    .unwrap();
    assert_eq!(s.filter, Filter::MaxVariance(0.0));

    // Shards finalised with different filters are refused by a plain merge, naming both.
    let mut relabelled = small_run(dir.path(), &manifest, "shard2");
    relabelled.shard = anyd_pseudolabel::Shard::new(2, 3).unwrap();
    relabelled.filter = Filter::Keep {
        fraction: 0.25,
        per_city: false,
    };
    anyd_pseudolabel::run(&relabelled).unwrap();
    let err = anyd_pseudolabel::merge(&shard_dirs, &dir.path().join("mixed"), &Filter::Calibrated)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("different filters")
            && err.contains("shard0")
            && err.contains("shard2")
            && err.contains("--keep 0.25"),
        "{err}"
    );

    // A shard that lost a chunk, or holds a truncated one, is refused, naming the file.
    let chunk = shard_dirs[1].join("chunks/000000.jsonl");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() / 2]).unwrap();
    let err = anyd_pseudolabel::merge(&shard_dirs, &dir.path().join("bad2"), &Filter::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("damaged chunk") && err.contains("000000.jsonl: sha256"),
        "{err}"
    );
    std::fs::remove_file(&chunk).unwrap();
    let err = anyd_pseudolabel::merge(&shard_dirs, &dir.path().join("bad3"), &Filter::default())
        .unwrap_err();
    assert!(err.to_string().contains("damaged chunk"), "{err}");
}

#[test]
fn a_damaged_chunk_is_labelled_again_on_resume() {
    let (dir, manifest) = setup();
    let config = small_run(dir.path(), &manifest, "out");
    let first = anyd_pseudolabel::run(&config).unwrap();
    let outputs = [
        "labels.jsonl",
        "rejected.jsonl",
        "failed.jsonl",
        "summary.json",
    ];
    let read_all = || outputs.map(|f| std::fs::read(config.out.join(f)).unwrap());
    let before = read_all();
    let journal = config.out.join("journal.jsonl");
    let journal_before = std::fs::read_to_string(&journal).unwrap();
    assert!(
        journal_before.contains("\"records_sha256\":\""),
        "{journal_before}"
    );

    // Truncated, emptied, edited: each is found by its hash and that chunk alone is redone.
    let chunks = config.out.join("chunks");
    let truncate = |name: &str| {
        let path = chunks.join(name);
        let bytes = std::fs::read(&path).unwrap();
        assert!(!bytes.is_empty(), "{name}");
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    };
    truncate("000000.jsonl");
    std::fs::write(chunks.join("000001.jsonl"), b"").unwrap();
    // Still valid JSON with as many records, so only the hash can tell.
    let edited = std::fs::read_to_string(chunks.join("000002.jsonl")).unwrap();
    let edited = edited.replacen("\"score\":", "\"score\": ", 1);
    std::fs::write(chunks.join("000002.jsonl"), edited).unwrap();
    let n = summary_chunks(&config);
    assert!(n >= 4, "the test needs four chunks, the run has {n}");
    let again = anyd_pseudolabel::run(&config).unwrap();
    assert_eq!(again.summary.throughput.resumed_chunks, n - 3);
    assert_eq!(
        read_all()[..3],
        before[..3],
        "outputs after redoing the damaged chunks"
    );
    assert_eq!(again.summary.labels, first.summary.labels);

    // A journal from before the hashes: chunks are checked by their record counts.
    let legacy: String = std::fs::read_to_string(&journal)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let o = v.as_object_mut().unwrap();
            o.remove("records_sha256");
            o.remove("failed_sha256");
            format!("{v}\n")
        })
        .collect();
    std::fs::write(&journal, legacy).unwrap();
    truncate("000003.jsonl");
    let legacy_run = anyd_pseudolabel::run(&config).unwrap();
    assert_eq!(
        legacy_run.summary.throughput.resumed_chunks,
        summary_chunks(&config) - 1
    );
    assert_eq!(
        read_all()[..3],
        before[..3],
        "outputs after redoing a legacy journal's chunk"
    );
}

/// The number of chunks of a finished run.
fn summary_chunks(config: &anyd_pseudolabel::RunConfig) -> usize {
    std::fs::read_dir(config.out.join("chunks"))
        .unwrap()
        .filter(|e| {
            let name = e.as_ref().unwrap().file_name();
            let name = name.to_string_lossy();
            name.ends_with(".jsonl") && !name.ends_with(".failed.jsonl")
        })
        .count()
}

#[test]
fn mismatched_models_are_refused_before_any_frame_is_read() {
    let dir = tempfile::tempdir().unwrap();
    sealed_map_file(dir.path(), "regions.json");
    sealed_map_file(dir.path(), "regions-other.json");
    // The manifest names files that do not exist: an error about frames would mean they were read.
    let manifest = dir.path().join("m.jsonl");
    std::fs::write(&manifest, "{\"path\": \"nope.jpg\", \"city\": \"MIA\"}\n").unwrap();
    let mut c = small_run(dir.path(), &manifest, "out");
    c.models = vec![model("seed0"), model("seed1"), model("vocab-other")];
    let err = anyd_pseudolabel::run(&c).unwrap_err().to_string();
    assert!(
        err.contains("vocab-other.onnx") && err.contains("region vocabulary"),
        "{err}"
    );
    c.models = vec![models()];
    c.region_map = dir.path().join("regions-other.json");
    let err = anyd_pseudolabel::run(&c).unwrap_err().to_string();
    assert!(err.contains("does not match the region map"), "{err}");
    assert!(!c.out.join("run.json").exists());
}

#[test]
fn directory_sources_take_the_city_from_the_path_and_csv_manifests_work() {
    let (dir, manifest) = setup();
    let data = manifest.parent().unwrap();
    std::fs::remove_file(data.join("MIA/corrupt.jpg")).unwrap();
    std::fs::remove_file(data.join("MIA/broken.mp4")).unwrap();
    let mut c = small_run(dir.path(), &manifest, "tree");
    c.sources = vec![Source::Dir {
        root: data.to_path_buf(),
        city_component: 0,
    }];
    let s = anyd_pseudolabel::run(&c).unwrap().summary;
    assert_eq!(s.failed, 0);
    // 3 uniform + 20 patterned + elsewhere.png (city MIA from the path) + 5 video frames.
    assert_eq!(s.frames, 29);
    let labels = all_labels(&c.out);
    assert!(labels
        .iter()
        .any(|r| r.id == "PIT/drive#20" && r.city == "PIT"));
    assert!(labels
        .iter()
        .all(|r| r.speed_imputed && r.region_source == "city"));

    let csv = dir.path().join("m.csv");
    std::fs::write(&csv, format!("path,city,lat,lon,speed\n{0}/MIA/uniform-0.png,MIA,25.79,-80.19,6.0\n{0}/PIT/frame-001.jpg,PIT,,,\n", data.display())).unwrap();
    let mut c = small_run(dir.path(), &csv, "csv");
    c.sources = vec![Source::Manifest(csv)];
    let s = anyd_pseudolabel::run(&c).unwrap().summary;
    assert_eq!((s.frames, s.failed), (2, 0));
    let labels = all_labels(&c.out);
    assert_eq!(labels[0].region_source, "gps");
    assert!(labels[3].speed_imputed);
}

#[test]
fn changed_arguments_are_refused_on_resume() {
    let (dir, manifest) = setup();
    let c = small_run(dir.path(), &manifest, "out");
    anyd_pseudolabel::run(&c).unwrap();
    let mut c2 = c.clone();
    c2.options.chunk_size = 5;
    let err = anyd_pseudolabel::run(&c2).unwrap_err().to_string();
    assert!(err.contains("chunk_size"), "{err}");

    // A run started by a binary with another frames → pixels path (here: one from before the
    // version was recorded) is not finished with this one's pixels.
    let run_json = c.out.join("run.json");
    let mut old: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&run_json).unwrap()).unwrap();
    assert_eq!(
        old["preprocessing"],
        anyd_pseudolabel::PREPROCESSING_VERSION
    );
    old.as_object_mut().unwrap().remove("preprocessing");
    std::fs::write(&run_json, old.to_string()).unwrap();
    let err = anyd_pseudolabel::run(&c).unwrap_err().to_string();
    let want = format!(
        "preprocessing: 0 before, {} now",
        anyd_pseudolabel::PREPROCESSING_VERSION
    );
    assert!(err.contains(&want), "{err}");
}

/// `--jpeg-decoding draft`: JPEGs at least twice the model input (24×16 here) get other pixels,
/// so other labels; everything else labels as with exact decoding; and the setting is part of the
/// job, so a run directory is not resumed with the other one.
#[test]
fn draft_decoding_changes_only_the_jpegs_it_shrinks_and_is_part_of_the_job() {
    use anyd_pseudolabel::{draft_scale, JpegDecoding};
    let (dir, manifest) = setup();
    let exact = small_run(dir.path(), &manifest, "exact");
    anyd_pseudolabel::run(&exact).unwrap();
    let mut draft = small_run(dir.path(), &manifest, "draft");
    draft.options.decode.jpeg_decoding = JpegDecoding::Draft;
    anyd_pseudolabel::run(&draft).unwrap();

    let (a, b) = (all_labels(&exact.out), all_labels(&draft.out));
    assert_eq!(a.len(), b.len());
    let data = dir.path().join("data");
    let (mut shrunk, mut same) = (0, 0);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!((x.seq, &x.command), (y.seq, &y.command));
        let path = data.join(&x.source);
        let scaled = x.source.ends_with(".jpg") && {
            let (w, h) = image::image_dimensions(&path).unwrap();
            draft_scale(w as usize, h as usize, (24, 16)) > 1
        };
        if scaled {
            shrunk += 1;
            assert_ne!(x.waypoints, y.waypoints, "{} kept its labels", x.source);
        } else {
            same += 1;
            assert_eq!(x.waypoints, y.waypoints, "{} changed", x.source);
        }
    }
    assert!(shrunk > 0 && same > 0, "shrunk {shrunk}, same {same}");

    let mut resumed = exact.clone();
    resumed.options.decode.jpeg_decoding = JpegDecoding::Draft;
    let err = anyd_pseudolabel::run(&resumed).unwrap_err().to_string();
    assert!(err.contains("jpeg_decoding"), "{err}");
}

/// An ensemble file next to the fixture models' absolute paths, with this `[calibration]`.
fn calibrated_ensemble(dir: &Path, calibration: &str) -> PathBuf {
    let members: Vec<String> = ["seed0", "seed1", "seed2"]
        .iter()
        .map(|m| {
            format!(
                "{:?}",
                models().join(format!("{m}.onnx")).display().to_string()
            )
        })
        .collect();
    let path = dir.join("ensemble.toml");
    std::fs::write(
        &path,
        format!(
            "members = [{}]\n[calibration]\n{calibration}",
            members.join(", ")
        ),
    )
    .unwrap();
    path
}

#[test]
fn the_default_filter_is_the_ensembles_calibrated_threshold() {
    let (dir, manifest) = setup();
    let mut c = small_run(dir.path(), &manifest, "plain");
    // No [calibration]: the lowest-variance half, as before, and no warning.
    let s = anyd_pseudolabel::run(&c).unwrap().summary;
    assert_eq!(s.filter, Filter::default());
    assert_eq!(s.kept, (0.5 * s.labels as f64).round() as usize);
    assert!(s.ensemble_calibration.is_none() && s.warnings.is_empty());
    let p25 = s.score_quantiles["p25"] as f32;
    let (p50, p90) = (s.score_quantiles["p50"], s.score_quantiles["p90"]);

    // With one: an absolute threshold, whatever fraction of this run it keeps.
    let ens = calibrated_ensemble(
        dir.path(),
        &format!("max_variance = {p25}\ntarget_ade = 0.5\nscore_p50 = {p50}\nscore_p90 = {p90}\nsource = \"fixture\"\n"),
    );
    c.models = vec![ens.clone()];
    c.out = dir.path().join("calibrated");
    let s = anyd_pseudolabel::run(&c).unwrap().summary;
    assert_eq!(s.filter, Filter::MaxVariance(p25));
    assert_eq!(s.threshold, Some(p25));
    let kept: Vec<LabelRecord> = read(&c.out.join("labels.jsonl"));
    assert!(!kept.is_empty() && kept.iter().all(|r| r.score <= p25));
    assert_eq!(s.ensemble_calibration.as_ref().unwrap().source, "fixture");
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);

    // Scores far above the calibration frames' (here: a p90 far below this run's median): a warning
    // in summary.json, and the explicit filter still decides.
    calibrated_ensemble(
        dir.path(),
        &format!(
            "max_variance = {p25}\ntarget_ade = 0.5\nscore_p50 = {}\nscore_p90 = {}\n",
            p50 / 100.0,
            p50 / 10.0
        ),
    );
    c.filter = Filter::Keep {
        fraction: 1.0,
        per_city: false,
    };
    c.out = dir.path().join("shifted");
    let s = anyd_pseudolabel::run(&c).unwrap().summary;
    assert_eq!(s.kept, s.labels);
    assert_eq!(s.warnings.len(), 1, "{:?}", s.warnings);
    assert!(
        s.warnings[0].contains("probably unlike the training data"),
        "{}",
        s.warnings[0]
    );
    let on_disk: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(c.out.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(on_disk["warnings"][0], s.warnings[0].as_str());

    // A calibration out of range is refused at load time, naming the file and the field.
    calibrated_ensemble(
        dir.path(),
        "max_variance = 0.1\ntarget_ade = 0.5\nscore_p50 = 0.2\nscore_p90 = 0.1\n",
    );
    c.out = dir.path().join("bad");
    let err = anyd_pseudolabel::run(&c).unwrap_err().to_string();
    assert!(
        err.contains("ensemble.toml") && err.contains("[calibration]: score_p90"),
        "{err}"
    );
}
