//! Load at the size issue 5 asks for: 256 connections on `/v1/region` and 32 clients on
//! `/v1/waypoints`, both at once for 30 s, against a real `anyd serve` process. No valid request
//! may fail, the process must still be alive and ready afterwards, and its memory must level off:
//! the resident set at the end may not exceed the one at mid-run by more than a bound that a
//! per-request leak would break. (Throughput and the 60 s soak are `bench/serve.sh`'s business.)

mod support;

use std::ffi::OsString;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use base64::Engine as _;
use serde_json::json;
use support::*;

const REGION_CONNECTIONS: usize = 256;
const WAYPOINT_CLIENTS: usize = 32;
const LOAD: Duration = Duration::from_secs(30);
/// Largest allowed RSS growth from mid-run to the end, KiB. After the first seconds the server's
/// memory (connection buffers, allocator pools, batches) is at its working size: measured growth
/// over the second half is under 1 MiB. Even a debug build on a loaded two-core machine answers
/// some 70 000 requests in that half, so a leak of about 250 bytes per request breaks the bound.
const MAX_SECOND_HALF_GROWTH_KIB: u64 = 16 * 1024;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn thirty_seconds_of_256_plus_32_connections_lose_no_valid_request() {
    let dir = tempfile::tempdir().unwrap();
    let map = fixture_map(dir.path());
    let args: Vec<OsString> = vec![
        "--map".into(),
        map.into(),
        "--models".into(),
        fixture_models().into(),
    ];
    let mut server = ServeProcess::start(&args);
    let base = server.base.clone();
    let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 3, y as u8 * 5, 9]));
    let mut jpeg = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut jpeg, image::ImageFormat::Jpeg)
        .unwrap();
    let frame = json!({"image": base64::engine::general_purpose::STANDARD.encode(jpeg.into_inner()), "speed": 7, "lat": 25.76, "lon": -80.19, "command": "forward"}).to_string();

    // Warm up (allocator pools, the inference thread) before the memory baseline.
    for _ in 0..20 {
        let a = get(&format!("{base}/v1/region?lat=25.76&lon=-80.19")).await;
        assert_eq!(a.status, 200, "{}", a.text);
        let a = post_json(
            &format!("{base}/v1/waypoints"),
            &serde_json::from_str(&frame).unwrap(),
        )
        .await;
        assert_eq!(a.status, 200, "{}", a.text);
    }
    let rss_start = server.rss_kib();
    assert!(rss_start > 0, "cannot read the server's VmRSS");

    let stop = Arc::new(AtomicBool::new(false));
    let (region_ok, frames_ok) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    // One client each, made before the clock starts: one connection each.
    let clients: Vec<reqwest::Client> = (0..REGION_CONNECTIONS + WAYPOINT_CLIENTS)
        .map(|_| anyd_regions::http_client().build().unwrap())
        .collect();
    let mut tasks = Vec::new();
    for (i, client) in clients.into_iter().enumerate() {
        let (stop, base, frame) = (stop.clone(), base.clone(), frame.clone());
        let is_region = i < REGION_CONNECTIONS;
        let ok = if is_region {
            region_ok.clone()
        } else {
            frames_ok.clone()
        };
        tasks.push(tokio::spawn(async move {
            let mut failures = Vec::new();
            let mut n = 0u64;
            while !stop.load(Ordering::Relaxed) {
                n += 1;
                let r = if is_region {
                    // Points spread over the city, so answers differ.
                    let lat = 25.68 + (n % 19) as f64 * 0.01;
                    client
                        .get(format!("{base}/v1/region?lat={lat}&lon=-80.19"))
                        .send()
                        .await
                } else {
                    client
                        .post(format!("{base}/v1/waypoints"))
                        .header("content-type", "application/json")
                        .body(frame.clone())
                        .send()
                        .await
                };
                match r {
                    Ok(r) if r.status() == 200 => match r.bytes().await {
                        Ok(body) if body.first() == Some(&b'{') => {
                            ok.fetch_add(1, Ordering::Relaxed);
                        }
                        Ok(body) => failures.push(format!("200 with body {body:?}")),
                        Err(e) => failures.push(format!("body cut off: {e}")),
                    },
                    Ok(r) => failures.push(format!(
                        "{}: {}",
                        r.status(),
                        r.text().await.unwrap_or_default()
                    )),
                    Err(e) => failures.push(e.to_string()),
                }
            }
            failures
        }));
    }

    // RSS once a second; the middle and end samples are taken under full load.
    let started = Instant::now();
    let mut samples = Vec::new();
    while started.elapsed() < LOAD {
        tokio::time::sleep(Duration::from_secs(1)).await;
        samples.push(server.rss_kib());
        assert!(server.alive(), "anyd serve exited under load");
    }
    let rss_mid = samples[samples.len() / 2];
    let rss_end = *samples.last().unwrap();
    stop.store(true, Ordering::Relaxed);
    let mut failures = Vec::new();
    for t in tasks {
        failures.extend(t.await.unwrap());
    }
    let seconds = started.elapsed().as_secs_f64();
    let (r, f) = (
        region_ok.load(Ordering::Relaxed),
        frames_ok.load(Ordering::Relaxed),
    );
    eprintln!(
        "load: {r} region lookups ({:.0}/s), {f} frames ({:.0}/s) in {seconds:.1} s; server RSS \
         start {rss_start} KiB, mid {rss_mid} KiB, end {rss_end} KiB; samples {samples:?}",
        r as f64 / seconds,
        f as f64 / seconds
    );
    assert!(
        failures.is_empty(),
        "{} failed requests, e.g. {:?}",
        failures.len(),
        &failures[..failures.len().min(5)]
    );
    // Throughput is the benchmark's business (CI machines are shared); here every connection
    // must simply have been served, over and over.
    assert!(
        r >= 10 * REGION_CONNECTIONS as u64 && f >= 10 * WAYPOINT_CLIENTS as u64,
        "too little work done: {r} lookups, {f} frames"
    );

    // Still alive, live and ready.
    assert!(server.alive(), "anyd serve exited");
    assert_eq!(get(&format!("{base}/healthz")).await.status, 200);
    let ready = get(&format!("{base}/readyz")).await;
    assert_eq!(ready.status, 200, "{}", ready.text);

    // Memory: levelled off in the second half, and bounded overall.
    assert!(
        rss_end <= rss_mid + MAX_SECOND_HALF_GROWTH_KIB,
        "RSS kept growing: {rss_mid} KiB at mid-run, {rss_end} KiB at the end (bound +{} KiB); \
         samples {samples:?}",
        MAX_SECOND_HALF_GROWTH_KIB
    );
    assert!(
        rss_end < rss_start + 256 * 1024,
        "RSS grew from {rss_start} to {rss_end} KiB"
    );
}
