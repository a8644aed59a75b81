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

/// Labels written, kept and rejected (one per command of each labelled frame).
fn label_count(out: &Path) -> usize {
    ["labels.jsonl", "rejected.jsonl"]
        .iter()
        .map(|f| {
            std::fs::read_to_string(out.join(f))
                .unwrap()
                .lines()
                .count()
        })
        .sum()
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
        "kept_by_city.png",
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

/// Two runs on one `--out`: the second is refused (exit 2) while the first holds it, and the first
/// finishes unharmed; once it has exited the directory is free again (a resume, not a refusal).
#[test]
fn a_second_run_on_the_same_out_is_refused_while_the_first_runs() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dataset(dir.path());
    let out = dir.path().join("out");
    let mut first = command(dir.path(), &manifest, &out)
        .env("ANYD_PSEUDOLABEL_CHUNK_PAUSE_MS", "300")
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while journal_lines(&out) < 1 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(
        journal_lines(&out) >= 1,
        "the first run never finished a chunk"
    );
    let second = command(dir.path(), &manifest, &out).output().unwrap();
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("is in use by another anyd pseudolabel run"),
        "{stderr}"
    );
    assert!(
        first.try_wait().unwrap().is_none(),
        "the first run must still be running when the second is refused"
    );
    assert_eq!(
        first.wait().unwrap().code(),
        Some(3),
        "the first run finishes (partial)"
    );
    assert_eq!(label_count(&out), 96 * 3);
    let again = command(dir.path(), &manifest, &out).output().unwrap();
    assert_eq!(
        again.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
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

/// A JPEG whose frame header claims `side`×`side` pixels: a few hundred bytes that, decoded,
/// would take side²×3 bytes.
fn jpeg_claiming(side: u16) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(16, 16, image::Rgb([90, 120, 150]));
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new(&mut bytes)
        .encode_image(&img)
        .unwrap();
    // SOF0: FF C0, length (2), precision (1), height (2), width (2).
    let sof = bytes.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    bytes[sof + 5..sof + 7].copy_from_slice(&side.to_be_bytes());
    bytes[sof + 7..sof + 9].copy_from_slice(&side.to_be_bytes());
    bytes
}

/// A PNG whose header claims `side`×`side` pixels (with a correct header checksum).
fn png_claiming(side: u32) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(4, 4, image::Rgb([1, 2, 3]));
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .unwrap();
    // Signature (8), IHDR length (4), "IHDR" (4), width (4), height (4), … CRC after 13 bytes.
    bytes[16..20].copy_from_slice(&side.to_be_bytes());
    bytes[20..24].copy_from_slice(&side.to_be_bytes());
    let crc = crc32(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    bytes
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// The peak resident memory (VmHWM) of a running process, bytes.
fn peak_rss(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Each kind of bad record fails alone, into `failed.jsonl` with its reason, and the job goes on
/// to label the rest (exit 3), within a memory ceiling and a wall-clock bound: no abort, no OOM,
/// no hang.
#[test]
fn hostile_records_fail_alone_in_bounded_memory_and_time() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dataset(dir.path());
    std::fs::write(dir.path().join("MIA/huge.jpg"), jpeg_claiming(65_000)).unwrap();
    std::fs::write(dir.path().join("MIA/huge.png"), png_claiming(1_000_000)).unwrap();
    let good: Vec<String> = std::fs::read_to_string(&manifest)
        .unwrap()
        .lines()
        .filter(|l| !l.contains("corrupt"))
        .take(6)
        .map(String::from)
        .collect();
    let hostile: [(&str, &str); 8] = [
        ("not json at all", "not a manifest JSON object"),
        (
            r#"{"id": "f32-speed", "path": "MIA/0001.png", "city": "MIA", "speed": 1e39}"#,
            "is not a finite 32-bit number",
        ),
        (
            r#"{"id": "no-city", "path": "MIA/0001.png"}"#,
            "has no `city`",
        ),
        (r#"{"id": "no-path", "city": "MIA"}"#, "has no `path`"),
        (
            r#"{"id": "text-file", "path": "MIA/notes.txt", "city": "MIA"}"#,
            "unsupported file type",
        ),
        (
            r#"{"id": "lat-word", "path": "MIA/0001.png", "city": "MIA", "lat": "north"}"#,
            "\"north\" is not a number",
        ),
        (
            r#"{"id": "huge-jpeg", "path": "MIA/huge.jpg", "city": "MIA"}"#,
            "65000×65000, larger than the 8192 px per side allowed",
        ),
        (
            r#"{"id": "huge-png", "path": "MIA/huge.png", "city": "MIA"}"#,
            "1000000×1000000, larger than the 8192 px per side allowed",
        ),
    ];
    let mut lines = good.clone();
    lines.extend(hostile.iter().map(|(l, _)| l.to_string()));
    let mixed = dir.path().join("hostile.jsonl");
    std::fs::write(&mixed, lines.join("\n") + "\n").unwrap();

    let out = dir.path().join("out");
    let mut child = command(dir.path(), &mixed, &out)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (deadline, mut peak) = (Instant::now() + Duration::from_secs(120), 0u64);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        peak = peak.max(peak_rss(child.id()).unwrap_or(0));
        if Instant::now() > deadline {
            child.kill().unwrap();
            panic!("the run did not finish in 120 s");
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(
        status.code(),
        Some(3),
        "partial: the bad records failed, the rest labelled"
    );
    const CEILING: u64 = 1 << 30;
    assert!(
        peak < CEILING,
        "peak resident memory {peak} bytes is over {CEILING}"
    );

    let failed: Vec<serde_json::Value> = std::fs::read_to_string(out.join("failed.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(failed.len(), hostile.len(), "{failed:#?}");
    for (record, (line, reason)) in failed.iter().zip(&hostile) {
        let got = record["reason"].as_str().unwrap();
        assert!(
            got.contains(reason),
            "{line}: reason {got:?} lacks {reason:?}"
        );
    }
    // Records name what the line says about itself, else its place in the manifest.
    assert_eq!(
        failed[0]["id"],
        format!("{}:{}", mixed.display(), good.len() + 1)
    );
    assert_eq!(failed[2]["id"], "no-city");
    assert_eq!(failed[2]["city"], "");
    assert_eq!(label_count(&out), good.len() * 3);
}
