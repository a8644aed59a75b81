//! Shared helpers for the pseudolabel integration tests: fixture paths and the fixture region map.
#![allow(dead_code)]

use std::path::PathBuf;

use anyd_regions::map::RegionMap;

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
