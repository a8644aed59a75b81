//! Shared helpers of the `anyd serve` tests (`mod support;` in each test file; a subdirectory,
//! so Cargo does not build it as a test target of its own).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use anyd::{RunningServer, ServeConfig};
use anyd_regions::RegionMap;
use serde_json::Value;

/// Writes the regions crate's two-region Miami example map into `dir`.
pub fn example_map(dir: &Path) -> PathBuf {
    let path = dir.join("regions.json");
    RegionMap::example()
        .save(&path)
        .expect("writing the example map");
    path
}

/// A config on a free loopback port over `map`, with models from `models` (may not exist).
pub fn config(map: PathBuf, models: PathBuf) -> ServeConfig {
    ServeConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        map,
        models: vec![models],
        ..ServeConfig::default()
    }
}

pub async fn start(config: ServeConfig) -> RunningServer {
    anyd::spawn(config).await.expect("server starts")
}

pub fn client() -> reqwest::Client {
    anyd_regions::http_client()
        .pool_max_idle_per_host(64)
        .build()
        .unwrap()
}

/// An answer read whole: status, content type, body as JSON (Null if not JSON), headers.
pub struct Answer {
    pub status: u16,
    pub content_type: String,
    pub json: Value,
    pub text: String,
    pub headers: reqwest::header::HeaderMap,
}

pub async fn read(response: reqwest::Response) -> Answer {
    let status = response.status().as_u16();
    let headers = response.headers().clone();
    let content_type = headers
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let text = response.text().await.unwrap_or_default();
    let json = serde_json::from_str(&text).unwrap_or(Value::Null);
    Answer {
        status,
        content_type,
        json,
        text,
        headers,
    }
}

pub async fn get(url: &str) -> Answer {
    read(client().get(url).send().await.expect("request sent")).await
}

pub async fn post_json(url: &str, body: &Value) -> Answer {
    let bytes = serde_json::to_vec(body).unwrap();
    read(
        client()
            .post(url)
            .header("content-type", "application/json")
            .body(bytes)
            .send()
            .await
            .expect("request sent"),
    )
    .await
}

/// Asserts an RFC 9457 problem with this status, and returns its title.
pub fn assert_problem(a: &Answer, status: u16) -> String {
    assert_eq!(a.status, status, "unexpected status; body: {}", a.text);
    assert_eq!(
        a.content_type, "application/problem+json",
        "body: {}",
        a.text
    );
    assert_eq!(a.json["status"], status, "body: {}", a.text);
    assert!(a.json["type"]
        .as_str()
        .is_some_and(|t| t.starts_with("/problems/")));
    let title = a.json["title"]
        .as_str()
        .expect("problem has a title")
        .to_string();
    assert!(!title.is_empty());
    title
}

/// The pseudo-labeller's tiny test ensemble, when present.
pub fn fixture_models() -> PathBuf {
    fixtures_dir().join("models")
}

/// The pseudo-labeller's fixture directory (map + tiny three-seed ensemble).
pub fn fixtures_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../pseudolabel/tests/fixtures")
}

/// The fixture region map (vocabulary of the fixture models), sealed into `dir`: the fixture
/// file records a placeholder content hash, which `RegionMap::load` rightly refuses.
pub fn fixture_map(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(fixtures_dir().join("regions.json")).unwrap();
    let mut map: RegionMap = serde_json::from_str(&text).unwrap();
    map.seal();
    let path = dir.join("regions.json");
    map.save(&path).unwrap();
    path
}

/// A real `anyd serve` process (the test target's `CARGO_BIN_EXE_anyd`), on a free loopback port.
/// Killed on drop, so a failed assertion leaves no server behind.
pub struct ServeProcess {
    pub child: std::process::Child,
    /// `http://127.0.0.1:PORT`
    pub base: String,
    /// Log lines after the address line, for failure messages.
    pub logs: std::sync::mpsc::Receiver<String>,
}

impl ServeProcess {
    /// Starts `anyd serve --listen 127.0.0.1:0 --log-format json` plus `args`, and waits for the
    /// log line that names the bound address.
    pub fn start(args: &[std::ffi::OsString]) -> Self {
        use std::io::{BufRead, BufReader};
        use std::process::{Command, Stdio};
        let mut child = Command::new(env!("CARGO_BIN_EXE_anyd"))
            .args(["serve", "--listen", "127.0.0.1:0", "--log-format", "json"])
            .args(args)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("starting anyd serve");
        let stderr = child.stderr.take().unwrap();
        let (tx, logs) = std::sync::mpsc::channel::<String>();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut seen = Vec::new();
        loop {
            let Ok(line) = logs.recv_timeout(std::time::Duration::from_secs(60)) else {
                let _ = child.kill();
                let _ = child.wait();
                panic!("anyd serve never logged its address; logs: {seen:?}");
            };
            if let Ok(v) = serde_json::from_str::<Value>(&line) {
                if v["fields"]["message"] == "anyd serving" {
                    let addr = v["fields"]["addr"]
                        .as_str()
                        .expect("addr field")
                        .to_string();
                    return Self {
                        child,
                        base: format!("http://{addr}"),
                        logs,
                    };
                }
            }
            seen.push(line);
        }
    }

    /// The process's resident memory (`VmRSS` of /proc/PID/status), KiB.
    pub fn rss_kib(&self) -> u64 {
        rss_kib_of(self.child.id())
    }

    /// Whether the process is still running.
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `VmRSS` of a process, KiB (0 when unreadable).
pub fn rss_kib_of(pid: u32) -> u64 {
    proc_status_kib(pid, "VmRSS:")
}

/// `VmHWM` of a process, its peak resident memory so far, KiB (0 when unreadable).
pub fn peak_rss_kib_of(pid: u32) -> u64 {
    proc_status_kib(pid, "VmHWM:")
}

fn proc_status_kib(pid: u32, field: &str) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix(field))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// The value of an unlabelled series in a Prometheus text exposition.
pub fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|rest| rest.strip_prefix(' ')))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("metric {name} missing"))
}
