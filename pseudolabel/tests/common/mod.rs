//! Shared helpers for the pseudolabel integration tests: fixture paths and the fixture region map.
#![allow(dead_code)]

use std::path::PathBuf;

use anyd_regions::RegionMap;

pub fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

pub fn models() -> PathBuf {
    fixtures().join("models")
}

pub fn model(name: &str) -> PathBuf {
    models().join(format!("{name}.onnx"))
}

pub fn seeds() -> Vec<PathBuf> {
    (0..3).map(|s| model(&format!("seed{s}"))).collect()
}

pub fn region_map(name: &str) -> RegionMap {
    let text = std::fs::read_to_string(fixtures().join(name)).unwrap();
    serde_json::from_str(&text).unwrap()
}

pub fn expected() -> serde_json::Value {
    let text = std::fs::read_to_string(models().join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// The Python interpreter of the repo's virtualenv (`$ANYD_PYTHON` wins).
pub fn python() -> PathBuf {
    match std::env::var_os("ANYD_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"),
    }
}

/// Runs the Python fixture script `tests/fixtures/{script}` with `args` in the repo's virtualenv and
/// returns the JSON it prints; a failure panics with what it printed.
pub fn python_json<S: AsRef<std::ffi::OsStr>>(
    script: &str,
    args: impl IntoIterator<Item = S>,
) -> serde_json::Value {
    let out = std::process::Command::new(python())
        .arg(fixtures().join(script))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("running {script} ({e}; scripts/setup.sh makes .venv)"));
    assert!(
        out.status.success(),
        "{script}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{script} printed no JSON document ({e})"))
}

/// Asserts `got` is within `tol` of the JSON number array `want`.
pub fn assert_close(what: &str, got: &[f32], want: &serde_json::Value, tol: f64) {
    let want: Vec<f64> = want
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(
            (*g as f64 - w).abs() <= tol,
            "{what}[{i}]: got {g}, expected {w} (tolerance {tol})"
        );
    }
}

/// Writes the fixture region map `name`, sealed (content hash computed by anyd-regions), into `dir`.
pub fn sealed_map_file(dir: &std::path::Path, name: &str) -> PathBuf {
    let mut map = region_map(name);
    map.seal();
    let path = dir.join(name);
    map.save(&path).unwrap();
    path
}

/// A small mixed dataset in `dir`: PNG/JPEG frames (some uniform, with known labels), a video, and
/// deliberately broken inputs. Returns the manifest path.
pub fn write_dataset(dir: &std::path::Path) -> PathBuf {
    use std::io::Write;
    let e = expected();
    std::fs::create_dir_all(dir.join("MIA")).unwrap();
    std::fs::create_dir_all(dir.join("PIT")).unwrap();
    let mut lines = Vec::new();
    // Uniform frames with GPS inside the region the fixture expectation uses.
    let gps = [(25.79, -80.19), (40.46, -79.99), (25.75, -80.19)];
    for (k, case) in e["uniform"].as_array().unwrap().iter().enumerate() {
        let rgb: Vec<u8> = case["rgb"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u8)
            .collect();
        let city = if k == 1 { "PIT" } else { "MIA" };
        let (w, h) = [(24, 16), (320, 180), (33, 17)][k];
        let img = image::RgbImage::from_pixel(w, h, image::Rgb([rgb[0], rgb[1], rgb[2]]));
        let rel = format!("{city}/uniform-{k}.png");
        img.save(dir.join(&rel)).unwrap();
        lines.push(serde_json::json!({"id": format!("uniform-{k}"), "path": rel, "city": city,
            "lat": gps[k].0, "lon": gps[k].1, "speed": case["speed"], "command": "forward", "timestamp": 1700000000.0 + k as f64}));
    }
    // Patterned JPEG frames of several sizes, some without GPS or speed.
    for k in 0..20u32 {
        let (w, h) = (40 + k * 7, 30 + k * 3);
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([
                ((x * 5 + k * 11) % 256) as u8,
                ((y * 9) % 256) as u8,
                ((x * y + k) % 256) as u8,
            ])
        });
        let city = if k % 2 == 0 { "MIA" } else { "PIT" };
        let rel = format!("{city}/frame-{k:03}.jpg");
        img.save(dir.join(&rel)).unwrap();
        let mut v = serde_json::json!({"id": format!("{city}-{k:06}"), "path": rel, "city": city});
        if k % 3 != 0 {
            v["lat"] = serde_json::json!(if city == "MIA" { 25.76 } else { 40.43 });
            v["lon"] = serde_json::json!(if city == "MIA" { -80.18 } else { -79.98 });
        }
        if k % 4 != 0 {
            v["speed"] = serde_json::json!(k as f64 * 0.7);
        }
        lines.push(v);
    }
    // Broken inputs: a corrupt JPEG, a missing file, a city the map does not know.
    std::fs::write(
        dir.join("MIA/corrupt.jpg"),
        b"\xff\xd8\xff\xe0 definitely not a JPEG",
    )
    .unwrap();
    lines.push(serde_json::json!({"id": "corrupt", "path": "MIA/corrupt.jpg", "city": "MIA"}));
    lines.push(serde_json::json!({"id": "missing", "path": "MIA/missing.png", "city": "MIA", "speed": 3.0}));
    image::RgbImage::from_pixel(8, 8, image::Rgb([1, 2, 3]))
        .save(dir.join("MIA/elsewhere.png"))
        .unwrap();
    lines.push(serde_json::json!({"id": "elsewhere", "path": "MIA/elsewhere.png", "city": "XXX"}));
    // A 10 fps video of 23 frames (sampled: 0, 5, 10, 15, 20) and a corrupt one.
    let status = std::process::Command::new("ffmpeg")
        .args([
            "-v",
            "error",
            "-y",
            "-f",
            "lavfi",
            "-i",
            "testsrc=size=64x48:rate=10",
            "-frames:v",
            "23",
        ])
        .args(["-c:v", "libx264", "-pix_fmt", "yuv420p"])
        .arg(dir.join("PIT/drive.mp4"))
        .status()
        .expect("ffmpeg (scripts/setup.sh installs it)");
    assert!(status.success());
    let speeds: Vec<f64> = (0..23).map(|i| 5.0 + i as f64 * 0.1).collect();
    lines.push(serde_json::json!({"video": "PIT-drive", "path": "PIT/drive.mp4", "city": "PIT", "fps": 10, "speed": speeds}));
    std::fs::write(dir.join("MIA/broken.mp4"), vec![7u8; 3000]).unwrap();
    lines.push(serde_json::json!({"video": "MIA-broken", "path": "MIA/broken.mp4", "city": "MIA", "fps": 10}));
    let manifest = dir.join("manifest.jsonl");
    let mut f = std::fs::File::create(&manifest).unwrap();
    for l in &lines {
        writeln!(f, "{l}").unwrap();
    }
    manifest
}

/// Frames labelled by [`write_dataset`] (3 uniform + 20 patterned + 5 video frames).
pub const DATASET_LABELLED: usize = 28;
/// Inputs of [`write_dataset`] that fail (corrupt, missing, unknown city, corrupt video).
pub const DATASET_FAILED: usize = 4;

/// `[[x, y], …]` from the numpy reference as one flat list `[x0, y0, x1, y1, …]`.
pub fn flatten_points(points: &serde_json::Value) -> Vec<f64> {
    points
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|p| p.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect()
}

/// A small, quiet run of the fixture ensemble over `manifest`, writing to `dir/out` with the
/// sealed fixture map `dir/regions.json` (see [`sealed_map_file`]): batches of 4, chunks of 8.
pub fn small_run(
    dir: &std::path::Path,
    manifest: &std::path::Path,
    out: &str,
) -> anyd_pseudolabel::RunConfig {
    let mut c = anyd_pseudolabel::RunConfig::with_defaults(dir.join(out));
    c.models = vec![models().join("ensemble.toml")];
    c.sources = vec![anyd_pseudolabel::Source::Manifest(manifest.to_path_buf())];
    c.region_map = dir.join("regions.json");
    c.options.batch_size = 4;
    c.options.chunk_size = 8;
    c.options.decode_threads = 2;
    c.options.ensemble.ort_threads = Some(1);
    c.progress = anyd_pseudolabel::Progress::Quiet;
    c
}
