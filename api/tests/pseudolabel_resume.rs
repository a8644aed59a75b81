//! `anyd pseudolabel run` killed with SIGKILL at several points and started again with the same
//! arguments finishes with output identical to an uninterrupted run; exit codes 0 / 3 / 2.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../pseudolabel/tests/fixtures")
}

/// 96 PNG frames of two cities (a few without GPS or speed) and one corrupt file.
fn dataset(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(fixtures().join("regions.json")).unwrap();
    let mut map: anyd_regions::RegionMap = serde_json::from_str(&text).unwrap();
    map.seal();
    map.save(&dir.join("regions.json")).unwrap();
    let mut lines = String::new();
    for k in 0..96u32 {
        let city = if k % 3 == 0 { "PIT" } else { "MIA" };
        std::fs::create_dir_all(dir.join(city)).unwrap();
        let img = image::RgbImage::from_fn(48 + k % 5, 32, |x, y| {
            image::Rgb([
                ((x * 7 + k * 13) % 256) as u8,
                ((y * 11 + k) % 256) as u8,
                ((x + y + k * 3) % 256) as u8,
            ])
        });
        let rel = format!("{city}/{k:04}.png");
        img.save(dir.join(&rel)).unwrap();
        let mut v = serde_json::json!({"id": format!("{city}-{k:04}"), "path": rel, "city": city});
        if k % 4 != 0 {
            v["speed"] = serde_json::json!(k as f64 * 0.25);
        }
        if k % 5 != 0 {
            let (lat, lon) = if city == "MIA" {
                (25.75 + (k % 3) as f64 * 0.02, -80.19)
            } else {
                (40.45, -79.99)
            };
            v["lat"] = serde_json::json!(lat);
            v["lon"] = serde_json::json!(lon);
        }
        lines.push_str(&format!("{v}\n"));
        if k == 50 {
            std::fs::write(dir.join("MIA/corrupt.png"), b"\x89PNG\r\n\x1a\n broken").unwrap();
            lines.push_str(
                "{\"id\": \"corrupt\", \"path\": \"MIA/corrupt.png\", \"city\": \"MIA\"}\n",
            );
        }
    }
    let manifest = dir.join("manifest.jsonl");
    std::fs::write(&manifest, lines).unwrap();
    manifest
}

fn command(dir: &Path, manifest: &Path, out: &Path) -> Command {
    command_with(
        dir,
        manifest,
        out,
        &[fixtures().join("models/ensemble.toml")],
    )
}

fn command_with(dir: &Path, manifest: &Path, out: &Path, models: &[PathBuf]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_anyd"));
    cmd.args([
        "pseudolabel",
        "run",
        "--progress",
        "log",
        "--chunk-size",
        "8",
        "--batch-size",
        "4",
        "--ort-threads",
        "1",
    ])
    .arg("--out")
    .arg(out)
    .args(
        models
            .iter()
            .flat_map(|m| [PathBuf::from("--model"), m.clone()]),
    )
    .arg("--manifest")
    .arg(manifest)
    .arg("--regions")
    .arg(dir.join("regions.json"))
    .arg("--keep")
    .arg("0.6")
    // The test reads the "resuming" log line: an inherited RUST_LOG must not filter it out.
    .env("RUST_LOG", "info")
    .stdout(Stdio::null())
    .stderr(Stdio::piped());
    cmd
}

fn journal_lines(out: &Path) -> usize {
    std::fs::read_to_string(out.join("journal.jsonl"))
        .map(|t| t.matches('\n').count())
        .unwrap_or(0)
}

/// Outputs that must be identical; summary.json without its timing.
fn outputs(out: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = [
        "labels.jsonl",
        "rejected.jsonl",
        "failed.jsonl",
        "histogram.png",
        "labels.parquet",
        "rejected.parquet",
    ]
    .iter()
    .map(|f| (f.to_string(), std::fs::read(out.join(f)).unwrap()))
    .collect();
    let mut summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    summary.as_object_mut().unwrap().remove("throughput");
    v.push(("summary.json".into(), serde_json::to_vec(&summary).unwrap()));
    v
}

#[test]
fn killed_runs_resume_to_identical_output() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dataset(dir.path());

    let whole = dir.path().join("whole");
    let out = command(dir.path(), &manifest, &whole).output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(3),
        "partial (one corrupt frame): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reference = outputs(&whole);
    let labels = String::from_utf8_lossy(&reference[0].1).lines().count()
        + String::from_utf8_lossy(&reference[1].1).lines().count();
    assert_eq!(labels, 96 * 3);

    // Kill points: during start-up, after the first chunk, mid-way (at an offset inside the next
    // chunk), and late; each restart resumes from what the journal says is finished.
    let resumed = dir.path().join("resumed");
    let kill_after_chunks = [0usize, 1, 4, 9];
    let offsets_ms = [30u64, 0, 35, 70];
    for (&chunks, &offset) in kill_after_chunks.iter().zip(&offsets_ms) {
        let mut child = command(dir.path(), &manifest, &resumed)
            .env("ANYD_PSEUDOLABEL_CHUNK_PAUSE_MS", "120")
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        while journal_lines(&resumed) < chunks && Instant::now() < deadline {
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        std::thread::sleep(Duration::from_millis(offset));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let done = journal_lines(&resumed);
        assert!(
            done < 13,
            "the run must still be unfinished when killed ({done} chunks journaled)"
        );
    }
    assert!(journal_lines(&resumed) >= 9);
    let out = command(dir.path(), &manifest, &resumed).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{stderr}");
    assert!(stderr.contains("resuming"), "{stderr}");
    for ((name, want), (_, got)) in reference.iter().zip(outputs(&resumed)) {
        assert!(want == &got, "{name} differs from the uninterrupted run");
    }
    // No chunk was journaled twice in a way that duplicates records.
    let labels: Vec<String> =
        String::from_utf8_lossy(&std::fs::read(resumed.join("labels.jsonl")).unwrap())
            .lines()
            .map(String::from)
            .collect();
    let unique: std::collections::HashSet<&String> = labels.iter().collect();
    assert_eq!(unique.len(), labels.len());
}

#[test]
fn exit_codes_say_ok_partial_and_error() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dataset(dir.path());
    // Without the corrupt frame: exit 0.
    let clean = dir.path().join("clean.jsonl");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(
        &clean,
        text.lines()
            .filter(|l| !l.contains("corrupt"))
            .take(10)
            .collect::<Vec<_>>()
            .join("\n"),
    )
    .unwrap();
    let out = command(dir.path(), &clean, &dir.path().join("ok"))
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Mismatched models: exit 2 with a message naming the model and the difference.
    let models = [
        fixtures().join("models/seed0.onnx"),
        fixtures().join("models/size-other.onnx"),
    ];
    let out = command_with(dir.path(), &clean, &dir.path().join("bad"), &models)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("size-other.onnx") && stderr.contains("input size"),
        "{stderr}"
    );
}

/// Frames without GPS are labelled under their city's city-level id; with a map from before
/// anyd 0.2 (no such ids) the run keeps the documented old behaviour (the region nearest the
/// city's origin) and its log says so.
#[test]
fn frames_without_gps_get_the_city_level_id_or_the_old_behaviour_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dataset(dir.path());
    let mut old: anyd_regions::RegionMap = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("regions-old.json")).unwrap(),
    )
    .unwrap();
    old.seal();
    old.save(&dir.path().join("regions-old.json")).unwrap();
    for (map, models, want, warned) in [
        ("regions.json", "models/ensemble.toml", "city", false),
        (
            "regions-old.json",
            "models/ensemble-old.toml",
            "city_origin",
            true,
        ),
    ] {
        let out = dir.path().join(format!("out-{want}"));
        let run = Command::new(env!("CARGO_BIN_EXE_anyd"))
            .args(["pseudolabel", "run", "--manifest"])
            .arg(&manifest)
            .arg("--regions")
            .arg(dir.path().join(map))
            .arg("--model")
            .arg(fixtures().join(models))
            .arg("--out")
            .arg(&out)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(3), "{stderr}"); // the corrupt frame
        assert_eq!(
            stderr.contains("has no city-level ids for MIA, PIT"),
            warned,
            "{stderr}"
        );
        let mut seen = 0;
        for file in ["labels.jsonl", "rejected.jsonl"] {
            for line in std::fs::read_to_string(out.join(file)).unwrap().lines() {
                let r: serde_json::Value = serde_json::from_str(line).unwrap();
                let k: u32 = r["id"].as_str().unwrap()[4..].parse().unwrap();
                if k.is_multiple_of(5) {
                    seen += 1;
                    assert_eq!(r["region_source"], want, "{line}");
                    let region = r["region"].as_str().unwrap();
                    if want == "city" {
                        assert_eq!(region, r["city"].as_str().unwrap(), "{line}");
                    } else {
                        assert!(
                            region.starts_with(&format!("{}-", r["city"].as_str().unwrap())),
                            "{line}"
                        );
                    }
                }
            }
        }
        assert_eq!(seen, 3 * 20, "20 frames without GPS, 3 labels each");
    }
}
