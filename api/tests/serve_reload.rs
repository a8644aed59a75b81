//! Hot reload: admin token checks, a bad new map or ensemble refused while the old keeps
//! serving, and no request failing while map and models are swapped under load.

mod support;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use base64::Engine as _;
use serde_json::json;
use support::*;

/// Copies the fixture map and ensemble into `dir`, so the test can change them.
fn workspace(dir: &Path) -> (PathBuf, PathBuf) {
    let map = fixture_map(dir);
    let models = dir.join("models");
    std::fs::create_dir(&models).unwrap();
    for f in ["ensemble.toml", "seed0.onnx", "seed1.onnx", "seed2.onnx"] {
        std::fs::copy(fixture_models().join(f), models.join(f)).unwrap();
    }
    (map, models)
}

async fn reload(base: &str, token: Option<&str>) -> Answer {
    let mut r = client().post(format!("{base}/v1/admin/reload"));
    if let Some(t) = token {
        r = r.header("authorization", format!("Bearer {t}"));
    }
    read(r.send().await.unwrap()).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_needs_the_token_and_bad_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (map, models) = workspace(dir.path());
    let mut cfg = config(map.clone(), models.clone());
    cfg.admin_token = Some("let-me-in".into());
    let server = start(cfg).await;
    let base = format!("http://{}", server.addr);
    let version = get(&format!("{base}/v1/regions")).await.json["version"].clone();

    let a = reload(&base, None).await;
    assert_problem(&a, 401);
    assert_eq!(a.headers["www-authenticate"], "Bearer");
    assert_problem(&reload(&base, Some("let-me-out")).await, 401);
    let a = read(
        client()
            .post(format!("{base}/v1/admin/reload"))
            .header("authorization", "Basic bGV0LW1lLWlu")
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_problem(&a, 401);

    let a = reload(&base, Some("let-me-in")).await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["generation"], 2);
    assert_eq!(a.json["models"].as_array().unwrap().len(), 3);

    // A broken map is refused, naming the file; the old map keeps answering.
    std::fs::write(&map, "{ not json").unwrap();
    let a = reload(&base, Some("let-me-in")).await;
    assert_eq!(
        assert_problem(&a, 409),
        "Reload refused; the previous map and models keep serving"
    );
    assert!(
        a.json["detail"].as_str().unwrap().contains("regions.json"),
        "{}",
        a.text
    );
    let a = get(&format!("{base}/v1/region?lat=25.8&lon=-80.19")).await;
    assert_eq!(a.status, 200);
    assert_eq!(a.json["map_version"], version);

    // A broken model is refused too.
    fixture_map(dir.path());
    std::fs::write(models.join("seed1.onnx"), b"not a model").unwrap();
    let a = reload(&base, Some("let-me-in")).await;
    assert_problem(&a, 409);
    assert!(
        a.json["detail"]
            .as_str()
            .unwrap()
            .contains("models refused"),
        "{}",
        a.text
    );
    // Models for another vocabulary are refused as well.
    std::fs::copy(
        fixtures_dir().join("models/vocab-other.onnx"),
        models.join("seed1.onnx"),
    )
    .unwrap();
    assert_problem(&reload(&base, Some("let-me-in")).await, 409);
    let ready = get(&format!("{base}/readyz")).await;
    assert_eq!(ready.status, 200);
    assert_eq!(ready.json["generation"], 2);

    // A different valid map swaps in (and the unchanged-vocabulary models stay valid).
    std::fs::copy(
        fixtures_dir().join("models/seed1.onnx"),
        models.join("seed1.onnx"),
    )
    .unwrap();
    let mut other = anyd_regions::RegionMap::load(&map).unwrap();
    other.generator = "reload-test".into();
    other.save(&map).unwrap();
    let a = reload(&base, Some("let-me-in")).await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["generation"], 3);
    let a = get(&format!("{base}/v1/regions")).await;
    assert_eq!(a.json["generator"], "reload-test");
    assert_ne!(a.json["version"], version);
    let metrics = get(&format!("{base}/metrics")).await.text;
    assert!(metrics.contains("anyd_reloads_total 2"), "{metrics}");
    assert!(
        metrics.contains("anyd_reload_failures_total 3"),
        "{metrics}"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_request_fails_while_map_and_models_are_swapped() {
    let dir = tempfile::tempdir().unwrap();
    let (map, models) = workspace(dir.path());
    let mut cfg = config(map, models);
    cfg.admin_token = Some("t".into());
    let server = start(cfg).await;
    let base = format!("http://{}", server.addr);
    let img = image::RgbImage::from_fn(32, 24, |x, y| image::Rgb([x as u8 * 8, y as u8 * 8, 77]));
    let mut png = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut png, image::ImageFormat::Png)
        .unwrap();
    let frame = json!({"image": base64::engine::general_purpose::STANDARD.encode(png.into_inner()), "speed": 5, "lat": 25.76, "lon": -80.19});

    let stop = Arc::new(AtomicBool::new(false));
    let ok = Arc::new(AtomicUsize::new(0));
    let mut workers = Vec::new();
    for w in 0..8 {
        let (stop, ok, base, frame) = (stop.clone(), ok.clone(), base.clone(), frame.clone());
        workers.push(tokio::spawn(async move {
            let client = client();
            let mut failures = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                let r = if w % 2 == 0 {
                    client
                        .get(format!("{base}/v1/region?lat=25.76&lon=-80.19"))
                        .send()
                        .await
                } else {
                    client
                        .post(format!("{base}/v1/waypoints"))
                        .header("content-type", "application/json")
                        .body(frame.to_string())
                        .send()
                        .await
                };
                match r {
                    Ok(r) if r.status() == 200 => {
                        let _ = r.bytes().await;
                        ok.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(r) => failures.push(format!(
                        "{} {}",
                        r.status(),
                        r.text().await.unwrap_or_default()
                    )),
                    Err(e) => failures.push(e.to_string()),
                }
            }
            failures
        }));
    }
    for _ in 0..6 {
        let a = reload(&base, Some("t")).await;
        assert_eq!(a.status, 200, "{}", a.text);
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    stop.store(true, Ordering::Relaxed);
    for w in workers {
        let failures = w.await.unwrap();
        assert!(
            failures.is_empty(),
            "requests failed during reloads: {failures:?}"
        );
    }
    assert!(
        ok.load(Ordering::Relaxed) > 20,
        "too few requests ran: {}",
        ok.load(Ordering::Relaxed)
    );
    assert_eq!(get(&format!("{base}/readyz")).await.json["generation"], 7);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_lets_in_flight_requests_finish() {
    let dir = tempfile::tempdir().unwrap();
    let (map, models) = workspace(dir.path());
    let mut cfg = config(map, models);
    // A long batching wait keeps the request in flight while the server is told to stop; the
    // request gets a second to arrive first, however busy the machine.
    cfg.max_wait_ms = 3000;
    cfg.max_batch = 64;
    let server = start(cfg).await;
    let url = format!("http://{}/v1/waypoints", server.addr);
    let img = image::RgbImage::from_pixel(16, 16, image::Rgb([10, 200, 30]));
    let mut png = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut png, image::ImageFormat::Png)
        .unwrap();
    let frame = json!({"image": base64::engine::general_purpose::STANDARD.encode(png.into_inner()), "speed": 5, "region": "MIA-0"});
    let in_flight = tokio::spawn(async move { post_json(&url, &frame).await });
    tokio::time::sleep(std::time::Duration::from_secs(1)).await;
    server.shutdown().await.unwrap();
    let a = in_flight.await.unwrap();
    assert_eq!(a.status, 200, "{}", a.text);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reload_whose_caller_has_gone_still_excludes_the_next_one() {
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().unwrap();
    let map_text = std::fs::read(example_map(dir.path())).unwrap();
    // The map is a FIFO: a load blocks opening it until the test writes a map into it, so the
    // test decides when each load ends.
    let fifo = dir.path().join("map.fifo");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    let metrics = Arc::new(anyd::Metrics::new(Vec::<String>::new()));
    let state = Arc::new(anyd::AppState::with_loaded(
        config(fifo.clone(), dir.path().join("none")),
        metrics,
        Err("not loaded".into()),
        Err("not loaded".into()),
    ));
    // The first reload's caller gives up (as a request that times out does).
    let first = tokio::time::timeout(Duration::from_millis(300), state.reload()).await;
    assert!(first.is_err(), "the first reload ended without its map");
    let second = tokio::spawn({
        let state = state.clone();
        async move { state.reload().await }
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let feed = |bytes: Vec<u8>| {
        let fifo = fifo.clone();
        std::thread::spawn(move || std::fs::write(fifo, bytes).unwrap())
    };
    // One map written: the first load, still running, reads it and installs generation 2.
    feed(map_text.clone()).join().unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while state.loaded().generation != 2 {
        assert!(Instant::now() < deadline, "the first load never finished");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        !second.is_finished(),
        "the second reload loaded alongside the first instead of after it"
    );
    // The second load started only now, and waits for its own map.
    feed(map_text).join().unwrap();
    let report = tokio::time::timeout(Duration::from_secs(10), second)
        .await
        .expect("the second reload finishes")
        .unwrap()
        .unwrap();
    assert_eq!(report.generation, 3);
    assert!(state.loaded().map.is_ok());
}
