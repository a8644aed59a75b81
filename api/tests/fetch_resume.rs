//! The real `anyd regions fetch` binary against a local server replaying recorded OSM API
//! responses: SIGKILLed halfway, then run again, it finishes from its cache.

#[path = "../../regions/tests/fetch_server/mod.rs"]
mod fetch_server;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use fetch_server::{Key, Recording};
use tokio::process::Command;

fn recording() -> Recording {
    Recording::load(&fetch_server::fixture_dir(env!("CARGO_MANIFEST_DIR")))
}

fn fetch_command(rec: &Recording, base_url: &str, out: &Path, rate: &str) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_anyd"));
    cmd.args(["regions", "fetch", "--city", "NRU", "--bbox"])
        .arg(rec.bbox_arg())
        .arg("--out")
        .arg(out)
        .args(["--base-url", base_url, "--rate", rate, "--backoff", "0.01"])
        .args(["--tile-size", &rec.tile_size_deg.to_string()])
        .args(["--page-size", &rec.page_size.to_string()])
        .stdin(Stdio::null())
        .kill_on_drop(true);
    cmd
}

/// Every file of a directory whose name `keep` accepts, by name. Names are filtered before any
/// file is read: while a fetch runs, its temporary `.part` files are renamed away at any moment.
fn contents_where(dir: &Path, keep: impl Fn(&str) -> bool) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|name| keep(name))
        .map(|name| {
            let body = std::fs::read(dir.join(&name)).unwrap();
            (name, body)
        })
        .collect()
}

/// Every file of a directory, by name.
fn contents(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    contents_where(dir, |_| true)
}

/// The cached pages: a `.gpx` name appears only by the rename that completes a page's write.
fn pages_on_disk(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    contents_where(dir, |name| name.ends_with(".gpx"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_fetch_resumes_from_its_cache() {
    let rec = recording();

    // The reference: one uninterrupted run (same server, so the manifests name the same URL).
    let (base_url, osm) = fetch_server::start(&rec, vec![], Duration::from_millis(5)).await;
    let reference = tempfile::tempdir().unwrap();
    let done = fetch_command(&rec, &base_url, reference.path(), "100")
        .output()
        .await
        .unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let expected = contents(&reference.path().join("NRU"));
    assert_eq!(
        expected.keys().filter(|n| n.ends_with(".gpx")).count(),
        rec.responses.len()
    );

    // The interrupted run: slow enough to be killed halfway.
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("NRU");
    let mut child = fetch_command(&rec, &base_url, out.path(), "2")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    loop {
        tokio::time::sleep(Duration::from_millis(10)).await;
        if dir.is_dir() && pages_on_disk(&dir).len() >= 3 {
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "fetch ended before it was killed"
        );
    }
    child.start_kill().unwrap(); // SIGKILL: no chance to clean up
    child.wait().await.unwrap();
    let cached = pages_on_disk(&dir);
    assert!(
        cached.len() < rec.responses.len(),
        "all pages were fetched before the kill"
    );
    let cached_keys: Vec<Key> = rec
        .responses
        .iter()
        .filter(|r| cached.contains_key(&r.file))
        .map(|r| (r.bbox.clone(), r.page))
        .collect();
    let requests_before = osm.log(|log| log.requests.clone());
    // Count the resumed run's concurrency alone: a request of the killed process may still be
    // in its handler for a moment.
    let settle = std::time::Instant::now();
    while osm.in_flight.load(std::sync::atomic::Ordering::SeqCst) > 0 {
        assert!(
            settle.elapsed() < Duration::from_secs(30),
            "the server never went idle"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    osm.max_in_flight
        .store(0, std::sync::atomic::Ordering::SeqCst);

    let resumed = fetch_command(&rec, &base_url, out.path(), "100")
        .output()
        .await
        .unwrap();
    let stderr = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{stderr}");
    assert!(stderr.contains("(cached)"), "{stderr}");
    let report: serde_json::Value = serde_json::from_slice(&resumed.stdout).unwrap();
    assert_eq!(report["pages_cached"], cached.len());
    assert_eq!(report["pages_fetched"], rec.responses.len() - cached.len());
    assert_eq!(report["points"], rec.points);

    // No page that was on disk at the kill was asked for again.
    osm.log(|log| {
        for k in &cached_keys {
            assert_eq!(log.requests[k], requests_before[k], "{k:?} requested again");
        }
        assert!(log.bad_user_agents.is_empty(), "{:?}", log.bad_user_agents);
    });
    let max = osm.max_in_flight.load(std::sync::atomic::Ordering::SeqCst);
    assert!((1..=2).contains(&max), "{max} requests in flight");
    // Pages kept from before the kill are untouched, and the result is the uninterrupted one.
    let after = contents(&dir);
    for (name, body) in &cached {
        assert!(&after[name] == body, "{name} changed");
    }
    assert!(
        after == expected,
        "resumed output differs from an uninterrupted fetch"
    );
}

async fn anyd(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_anyd"))
        .args(args)
        .output()
        .await
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[tokio::test]
async fn bad_bboxes_are_clear_errors() {
    let out = tempfile::tempdir().unwrap();
    let out = out.path().to_str().unwrap();
    for (bbox, problem) in [
        ("1,2,3", "expected 4 comma-separated numbers"),
        ("10,0,9,1", "west must be less than east"),
        ("0,0,1,x", "\"x\" is not a number"),
        ("0,-95,1,1", "latitudes must lie in -90..=90"),
    ] {
        let (ok, stderr) = anyd(&[
            "regions", "fetch", "--city", "NRU", "--bbox", bbox, "--out", out,
        ])
        .await;
        assert!(!ok, "{bbox} accepted");
        assert!(stderr.contains(problem), "{bbox}: {stderr}");
        assert!(stderr.contains(bbox), "{bbox}: {stderr}");
    }
    let (ok, stderr) = anyd(&["regions", "fetch", "--city", "XXX", "--out", out]).await;
    assert!(!ok);
    assert!(
        stderr.contains("unknown city code \"XXX\"") && stderr.contains("NRU"),
        "{stderr}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn default_bbox_is_the_city_extent() {
    // This extent is not the recorded bbox, so the server answers 404 and the error shows which
    // tile was asked for.
    let rec = recording();
    let (base_url, osm) = fetch_server::start(&rec, vec![], Duration::ZERO).await;
    let out = tempfile::tempdir().unwrap();
    let cities = out.path().join("cities.toml");
    std::fs::write(
        &cities,
        r#"
            [[city]]
            code = "NRU"
            name = "Nauru"
            country = "NR"
            driving_side = "left"
            center = { lat = -0.55085, lon = 166.9252 }
            extent = { west = 166.9, south = -0.564, east = 166.97, north = -0.492 }
        "#,
    )
    .unwrap();
    let (ok, stderr) = anyd(&[
        "regions",
        "fetch",
        "--city",
        "nru",
        "--cities",
        cities.to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
        "--base-url",
        &base_url,
    ])
    .await;
    assert!(!ok);
    let tile = "bbox=166.89999995,-0.56400005,166.97000005,-0.49199995&page=0";
    assert!(
        stderr.contains(tile) && stderr.contains("HTTP 404"),
        "{stderr}"
    );
    assert_eq!(osm.log(|log| log.order.len()), 1);
}
