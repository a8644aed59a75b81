//! The served contract is one a real client can use: a Python client generated from a running
//! `anyd serve`'s own `/openapi.json` by `openapi-python-client` (PyPI, pinned in
//! `training/requirements-runtime.txt`, installed by `scripts/setup.sh`) calls `/v1/regions`,
//! `/v1/region`, `/v1/regions/lookup` (points and GeoJSON), `/v1/waypoints` (JSON),
//! `/v1/waypoints/upload` (multipart) and `/v1/waypoints/batch`, and each answer, as the client
//! parses it, must be the server's answer to the same request sent as plain HTTP
//! (`generated_client.py`).

mod support;

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use support::*;

/// The repository's virtualenv: `$ANYD_PYTHON` when set (as `scripts/setup.sh --env` exports it),
/// else `.venv/bin/python`.
fn python() -> PathBuf {
    match std::env::var_os("ANYD_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"),
    }
}

/// Runs `command` to its end; its output on failure.
fn run(what: &str, command: &mut Command) -> String {
    let out = command
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("{what}: {e}"));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{text}",
        out.status
    );
    text
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_generated_from_the_served_document_gets_the_servers_answers() {
    let python = python();
    let generator = python
        .parent()
        .map(|bin| bin.join("openapi-python-client"))
        .unwrap_or_default();
    assert!(
        generator.is_file(),
        "openapi-python-client is not installed at {}: run scripts/setup.sh (training/requirements-runtime.txt \
         pins it), or set ANYD_PYTHON to a virtualenv's python that has it",
        generator.display()
    );
    let started = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let map = fixture_map(dir.path());
    let server = ServeProcess::start(&[
        OsString::from("--map"),
        map.into_os_string(),
        OsString::from("--models"),
        fixture_models().into_os_string(),
    ]);
    let ready = get(&format!("{}/readyz", server.base)).await;
    assert_eq!(ready.status, 200, "{}", ready.text);

    let document = get(&format!("{}/openapi.json", server.base)).await;
    assert_eq!(document.status, 200);
    let spec = dir.path().join("openapi.json");
    std::fs::write(&spec, &document.text).unwrap();
    // No post-generation hooks: they would run ruff over the client, which is style, not the
    // contract.
    let config = dir.path().join("generator.yaml");
    std::fs::write(&config, "post_hooks: []\n").unwrap();
    let client_dir = dir.path().join("client");
    let generated = run(
        "openapi-python-client generate",
        Command::new(&generator)
            .arg("generate")
            .arg("--path")
            .arg(&spec)
            .args(["--meta", "none"])
            .arg("--output-path")
            .arg(client_dir.join("anyd_client"))
            .arg("--config")
            .arg(&config),
    );
    // A warning means a part of the document was left out of the client.
    assert!(
        !generated.contains("Warning"),
        "the generator skipped part of the document:\n{generated}"
    );

    let image: &Path =
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/frames/MIA/MIA-000000.jpg");
    let said = run(
        "generated_client.py",
        Command::new(&python)
            .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/generated_client.py"))
            .arg(&server.base)
            .arg(&client_dir)
            .arg(image)
            .args(["25.76", "-80.19"])
            .env("NO_PROXY", "127.0.0.1,localhost")
            .env("no_proxy", "127.0.0.1,localhost"),
    );
    eprintln!(
        "{} ({:.1} s in all)",
        said.trim(),
        started.elapsed().as_secs_f64()
    );
    assert!(
        said.contains("7 calls through the generated client"),
        "{said}"
    );
}
