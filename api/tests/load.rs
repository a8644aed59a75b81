//! Load, bounded for CI (2 cores): 256 connections on `/v1/region` and 32 clients on
//! `/v1/waypoints` at once for a few seconds. No valid request may fail, the server must keep
//! answering, and memory must stay bounded. (The full 30 s / 60 s runs are `bench/serve.sh`.)

mod support;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use base64::Engine as _;
use serde_json::json;
use support::*;

fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_connections_for_seconds_lose_no_valid_request() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(
        fixture_map(dir.path()),
        fixtures_dir().join("models"),
    ))
    .await;
    let base = format!("http://{}", server.addr);
    let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 3, y as u8 * 5, 9]));
    let mut jpeg = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut jpeg, image::ImageFormat::Jpeg)
        .unwrap();
    let frame = json!({"image": base64::engine::general_purpose::STANDARD.encode(jpeg.into_inner()), "speed": 7, "lat": 25.76, "lon": -80.19, "command": "forward"}).to_string();

    // Warm up (allocator pools, connection set-up) before the memory baseline.
    for _ in 0..20 {
        assert_eq!(
            get(&format!("{base}/v1/region?lat=25.76&lon=-80.19"))
                .await
                .status,
            200
        );
        assert_eq!(
            post_json(
                &format!("{base}/v1/waypoints"),
                &serde_json::from_str(&frame).unwrap()
            )
            .await
            .status,
            200
        );
    }
    let rss_start = rss_kib();
    let stop = Arc::new(AtomicBool::new(false));
    let (region_ok, frames_ok) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    // One client each, made before the clock starts: one connection each.
    let clients: Vec<reqwest::Client> = (0..(256 + 32)).map(|_| reqwest::Client::new()).collect();
    let mut tasks = Vec::new();
    for (i, client) in clients.into_iter().enumerate() {
        let (stop, base, frame) = (stop.clone(), base.clone(), frame.clone());
        let ok = if i < 256 {
            region_ok.clone()
        } else {
            frames_ok.clone()
        };
        tasks.push(tokio::spawn(async move {
            let mut failures = Vec::new();
            let mut n = 0u64;
            while !stop.load(Ordering::Relaxed) {
                n += 1;
                let r = if i < 256 {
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
                    Ok(r) if r.status() == 200 => {
                        if r.bytes().await.is_ok() {
                            ok.fetch_add(1, Ordering::Relaxed);
                        } else {
                            failures.push("body cut off".to_string());
                        }
                    }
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
    tokio::time::sleep(Duration::from_secs(6)).await;
    stop.store(true, Ordering::Relaxed);
    let mut failures = Vec::new();
    for t in tasks {
        failures.extend(t.await.unwrap());
    }
    let rss_end = rss_kib();
    let (r, f) = (
        region_ok.load(Ordering::Relaxed),
        frames_ok.load(Ordering::Relaxed),
    );
    eprintln!("load: {r} region lookups, {f} frames in 6 s; RSS {rss_start} → {rss_end} KiB");
    assert!(
        failures.is_empty(),
        "{} failed requests, e.g. {:?}",
        failures.len(),
        &failures[..failures.len().min(5)]
    );
    // Throughput is the benchmark's business (CI machines are shared); here every connection
    // must simply have been served.
    assert!(
        r >= 256 && f >= 32,
        "too little work done: {r} lookups, {f} frames"
    );
    // The server still answers, and its memory grew by less than 256 MiB (client included).
    assert_eq!(get(&format!("{base}/healthz")).await.status, 200);
    assert!(
        rss_end < rss_start + 256 * 1024,
        "RSS grew from {rss_start} to {rss_end} KiB"
    );
    server.shutdown().await.unwrap();
}
