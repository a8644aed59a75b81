//! The `anyd serve` binary: `--help` documents every config field; the process serves, reloads on
//! SIGHUP, and exits cleanly on SIGTERM.

mod support;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use support::*;

const BIN: &str = env!("CARGO_BIN_EXE_anyd");

#[test]
fn help_documents_every_config_field() {
    let out = Command::new(BIN)
        .args(["serve", "--help"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    let fields = serde_json::to_value(anyd::ServeConfig::default()).unwrap();
    for field in fields.as_object().unwrap().keys() {
        if field == "bench_constant_route" {
            continue; // benchmark-only, hidden on purpose
        }
        let flag = format!("--{}", field.replace('_', "-"));
        assert!(
            help.contains(&flag),
            "`anyd serve --help` does not document {flag}:\n{help}"
        );
        let env = format!("ANYD_{}", field.to_uppercase());
        assert!(
            help.contains(&env),
            "`anyd serve --help` does not name {env}"
        );
    }
    assert!(help.contains("--config"));
}

/// A config file the server cannot use stops it before it starts, with a message that names the
/// file, the line and the setting, and says why, in the words the flag's own check uses.
#[test]
fn a_bad_config_file_is_refused_naming_the_file_the_line_and_the_setting() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("serve.toml");
    for (toml, flags, message) in [
        (
            "listen = \"127.0.0.1:0\"\nmax_batch = 0\n",
            &[][..],
            "line 2: `max_batch = 0`: must be a whole number from 1 to 4096",
        ),
        (
            "listen = \"127.0.0.1:0\"\nmax_bacth = 3\n",
            &[],
            "line 2: unknown field `max_bacth`, expected one of `listen`, `map`,",
        ),
        (
            "ort_threads = \"two\"\n",
            &[],
            "line 1: `ort_threads = \"two\"`: must be a number, not a string",
        ),
        (
            "request_timeout_s = 1e300\n",
            &[],
            "line 1: `request_timeout_s = 1e300`: must be a finite number from 0.001 to 86400",
        ),
        // A flag over a bad value does not make the file right.
        (
            "jpeg_decoding = \"fast\"\n",
            &["--jpeg-decoding", "exact"],
            "line 1: `jpeg_decoding = \"fast\"`: JPEG decoding \"fast\": expected \"exact\" or \"draft\"",
        ),
    ] {
        std::fs::write(&file, toml).unwrap();
        let out = Command::new(BIN)
            .args(["serve", "--listen", "127.0.0.1:0"])
            .args(flags)
            .arg("--config")
            .arg(&file)
            .env_remove("ANYD_CONFIG")
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{toml}: {stderr}");
        let want = format!(
            "anyd: error: anyd serve: config file {}: {message}",
            file.display()
        );
        assert!(stderr.starts_with(&want), "{toml}:\n{stderr}\nwanted: {want}");
    }
}

fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
}

/// Kills the server if the test fails before it stops it, so no process outlives the test.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_serves_reloads_on_sighup_and_stops_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let map = fixture_map(dir.path());
    let mut child = Command::new(BIN)
        .args(["serve", "--listen", "127.0.0.1:0", "--log-format", "json"])
        .arg("--map")
        .arg(&map)
        .arg("--models")
        .arg(fixtures_dir().join("models"))
        .env("RUST_LOG", "info")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut child = KillOnDrop(child);
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    // The first log line with the bound address (JSON logs: one object per line).
    let mut addr = None;
    let mut seen = Vec::new();
    while addr.is_none() {
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("server logs its address");
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
            if v["fields"]["message"] == "anyd serving" {
                addr = v["fields"]["addr"].as_str().map(str::to_string);
            }
        }
        seen.push(line);
    }
    let base = format!("http://{}", addr.unwrap());
    let ready = get(&format!("{base}/readyz")).await;
    assert_eq!(ready.status, 200, "{}", ready.text);
    assert_eq!(ready.json["generation"], 1);

    // Generous waits (30 s each): a reload loads three ONNX sessions, on a machine that may be busy.
    signal(child.0.id(), "-HUP");
    let mut generation = 1;
    for _ in 0..600 {
        generation = get(&format!("{base}/readyz")).await.json["generation"]
            .as_u64()
            .unwrap();
        if generation == 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(generation, 2, "SIGHUP did not reload");

    signal(child.0.id(), "-TERM");
    let mut status = None;
    for _ in 0..600 {
        if let Some(s) = child.0.try_wait().unwrap() {
            status = Some(s);
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let status = status.expect("anyd serve exits after SIGTERM");
    assert!(status.success(), "exit status {status}");
}
