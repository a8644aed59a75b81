//! The server's limits against hostile and careless clients, through real servers on loopback:
//! silent and half-sent connections are closed after the header-read timeout, connections and
//! concurrent requests are bounded, request bodies are bounded per process, oversized JSON bodies
//! are refused within bounded memory (a real `anyd serve` process, its peak memory read from
//! /proc), decoded pixels are bounded per request and per process, and a request that times out
//! stops decoding its frames.

mod support;

use std::time::{Duration, Instant};

use base64::Engine as _;
use serde_json::json;
use support::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Reads until the server closes the connection, or `within` passes; returns what it read and
/// whether the connection was closed in time.
async fn read_until_closed(stream: &mut TcpStream, within: Duration) -> (Vec<u8>, bool) {
    let mut got = Vec::new();
    let deadline = Instant::now() + within;
    let mut buf = [0u8; 4096];
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, stream.read(&mut buf)).await {
            Err(_) => return (got, false),
            Ok(Ok(0)) | Ok(Err(_)) => return (got, true),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
        }
    }
}

/// Sends raw bytes on a fresh connection and reads the answer (the request says
/// `Connection: close`), failing after `within`.
async fn raw(addr: std::net::SocketAddr, request: &[u8], within: Duration) -> String {
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(request).await.unwrap();
    let (got, closed) = read_until_closed(&mut s, within).await;
    assert!(
        closed,
        "no complete answer within {within:?}: {:?}",
        String::from_utf8_lossy(&got)
    );
    String::from_utf8_lossy(&got).into_owned()
}

fn status_of(answer: &str) -> u16 {
    answer
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("not an HTTP answer: {answer:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_and_half_sent_connections_are_closed_after_the_header_read_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(example_map(dir.path()), dir.path().join("none"));
    c.header_read_timeout_s = 0.5;
    let server = start(c).await;
    let slack = Duration::from_secs(5);

    // Connected and silent.
    let started = Instant::now();
    let mut silent = TcpStream::connect(server.addr).await.unwrap();
    let (_, closed) = read_until_closed(&mut silent, slack).await;
    assert!(closed, "a silent connection stayed open");
    assert!(
        started.elapsed() >= Duration::from_millis(400),
        "closed before the timeout"
    );

    // Half a request head, then nothing (slowloris).
    let mut half = TcpStream::connect(server.addr).await.unwrap();
    half.write_all(b"GET /healthz HTTP/1.1\r\nHost: a\r\nX-Slow: 1\r\n")
        .await
        .unwrap();
    let (_, closed) = read_until_closed(&mut half, slack).await;
    assert!(closed, "a half-sent head kept its connection");

    // A head trickled one header a time, each in time but the whole too late.
    let mut trickle = TcpStream::connect(server.addr).await.unwrap();
    trickle
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: a\r\n")
        .await
        .unwrap();
    let started = Instant::now();
    let mut closed = false;
    for i in 0..40 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        if trickle
            .write_all(format!("X-{i}: 1\r\n").as_bytes())
            .await
            .is_err()
        {
            closed = true;
            break;
        }
    }
    if !closed {
        closed = read_until_closed(&mut trickle, slack).await.1;
    }
    assert!(closed, "a trickled head kept its connection");
    assert!(
        started.elapsed() < Duration::from_secs(4),
        "{:?}",
        started.elapsed()
    );

    // A kept-alive connection that answered once and then went quiet.
    let mut idle = TcpStream::connect(server.addr).await.unwrap();
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: a\r\n\r\n")
        .await
        .unwrap();
    let (got, closed) = read_until_closed(&mut idle, slack).await;
    assert!(closed, "an idle kept-alive connection stayed open");
    let got = String::from_utf8_lossy(&got);
    assert!(
        got.starts_with("HTTP/1.1 200") && got.contains("\"ok\""),
        "{got}"
    );

    // A client that sends its request in time is served as before.
    let a = get(&format!("http://{}/healthz", server.addr)).await;
    assert_eq!(a.status, 200);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_max_connections_wait_for_one_to_close() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(example_map(dir.path()), dir.path().join("none"));
    c.max_connections = 2;
    c.header_read_timeout_s = 60.0;
    let server = start(c).await;
    let url = format!("http://{}/healthz", server.addr);
    let quick = || {
        anyd_regions::http_client()
            .timeout(Duration::from_millis(800))
            .build()
            .unwrap()
    };
    let first = TcpStream::connect(server.addr).await.unwrap();
    let _second = TcpStream::connect(server.addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(
        quick().get(&url).send().await.is_err(),
        "a third connection was served while two were open with max_connections = 2"
    );
    drop(first);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Ok(r) = quick().get(&url).send().await {
            assert_eq!(r.status(), 200);
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no connection was served after one closed"
        );
    }
    server.shutdown().await.unwrap();
}

/// Starts a lookup whose body never finishes: the request holds its slot (and its body bytes)
/// until the connection is dropped.
async fn hanging_lookup(addr: std::net::SocketAddr, declared: usize, sent: usize) -> TcpStream {
    let mut s = TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "POST /v1/regions/lookup HTTP/1.1\r\nHost: a\r\nContent-Type: application/json\r\nContent-Length: {declared}\r\n\r\n"
    );
    s.write_all(head.as_bytes()).await.unwrap();
    let mut body = b"[".to_vec();
    body.resize(sent, b' ');
    s.write_all(&body).await.unwrap();
    // Until the server has read what was sent.
    tokio::time::sleep(Duration::from_millis(300)).await;
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_beyond_max_concurrent_requests_get_503_while_probes_still_answer() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(example_map(dir.path()), dir.path().join("none"));
    c.max_concurrent_requests = 1;
    let server = start(c).await;
    let base = format!("http://{}", server.addr);
    let region = format!("{base}/v1/region?lat=25.86&lon=-80.2");
    let busy = hanging_lookup(server.addr, 100, 10).await;

    let a = get(&region).await;
    assert_eq!(
        assert_problem(&a, 503),
        "The server is at its limit of concurrent work; retry later"
    );
    assert_eq!(a.json["type"], "/problems/overloaded");
    assert_eq!(a.headers["retry-after"], "1");
    assert!(a.json["detail"]
        .as_str()
        .unwrap()
        .contains("max_concurrent_requests"));
    assert_eq!(
        get(&format!("{base}/healthz")).await.status,
        200,
        "the liveness probe is refused"
    );
    assert_eq!(
        get(&format!("{base}/readyz")).await.status,
        503,
        "(no models: not ready, but answered)"
    );

    drop(busy);
    let deadline = Instant::now() + Duration::from_secs(10);
    while get(&region).await.status != 200 {
        assert!(Instant::now() < deadline, "the slot was not given back");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let m = get(&format!("{base}/metrics")).await.text;
    assert!(metric(&m, "anyd_overloaded_total") >= 1.0, "{m}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bodies_beyond_the_buffered_body_budget_get_503_until_the_bytes_are_given_back() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(example_map(dir.path()), dir.path().join("none"));
    c.max_body_bytes = 1 << 20;
    c.max_buffered_body_bytes = 3 << 19; // 1.5 MiB
    let server = start(c).await;
    let url = format!("http://{}/v1/regions/lookup", server.addr);
    let points: Vec<_> = (0..40_000)
        .map(|_| json!({"lat": 25.86, "lon": -80.2}))
        .collect();
    let valid = serde_json::to_vec(&points).unwrap();
    assert!(
        valid.len() > 700_000 && valid.len() < 1 << 20,
        "{}",
        valid.len()
    );
    let post = |body: Vec<u8>| {
        let url = url.clone();
        async move {
            read(
                client()
                    .post(&url)
                    .header("content-type", "application/json")
                    .body(body)
                    .send()
                    .await
                    .unwrap(),
            )
            .await
        }
    };
    assert_eq!(post(valid.clone()).await.status, 200);

    // One body of 1 MiB is on its way, 1,000,000 bytes of it read.
    let busy = hanging_lookup(server.addr, 1 << 20, 1_000_000).await;
    // A declared length that cannot fit is refused before its body is read.
    let a = post(valid.clone()).await;
    assert_eq!(
        assert_problem(&a, 503),
        "The server is at its limit of concurrent work; retry later"
    );
    assert!(
        a.json["detail"]
            .as_str()
            .unwrap()
            .contains("max_buffered_body_bytes"),
        "{}",
        a.text
    );
    // So is a chunked body, cut where it crosses the budget.
    let mut chunked = format!(
        "POST /v1/regions/lookup HTTP/1.1\r\nHost: a\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n{:x}\r\n",
        valid.len()
    )
    .into_bytes();
    chunked.extend_from_slice(&valid);
    chunked.extend_from_slice(b"\r\n0\r\n\r\n");
    let answer = raw(server.addr, &chunked, Duration::from_secs(10)).await;
    assert_eq!(status_of(&answer), 503, "{answer}");
    // A small body still fits.
    assert_eq!(post(b"[]".to_vec()).await.status, 200);

    drop(busy);
    let deadline = Instant::now() + Duration::from_secs(10);
    while post(valid.clone()).await.status != 200 {
        assert!(
            Instant::now() < deadline,
            "the body bytes were not given back"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    server.shutdown().await.unwrap();
}

#[test]
fn concurrent_oversized_json_bodies_are_refused_within_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let map = example_map(dir.path());
    let server = ServeProcess::start(&[
        "--map".into(),
        map.into_os_string(),
        "--models".into(),
        dir.path().join("none").into_os_string(),
    ]);
    let pid = server.child.id();
    let base = server.base.clone();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let baseline = peak_rss_kib_of(pid);
    // 20 MB each: valid points past the 100,000-point limit; valid frames past the 64-frame one.
    let mut points = b"[".to_vec();
    while points.len() < 20 << 20 {
        points.extend_from_slice(br#"{"lat":25.86,"lon":-80.2},"#);
    }
    points.extend_from_slice(br#"{"lat":25.86,"lon":-80.2}]"#);
    let mut png = Vec::new();
    image::RgbImage::new(4, 4)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let frame = format!(
        r#"{{"image":"{}","speed":3,"city":"MIA"}}"#,
        base64::engine::general_purpose::STANDARD.encode(&png)
    );
    let mut frames = br#"{"frames":["#.to_vec();
    while frames.len() < 20 << 20 {
        frames.extend_from_slice(frame.as_bytes());
        frames.push(b',');
    }
    frames.extend_from_slice(frame.as_bytes());
    frames.extend_from_slice(b"]}");
    let started = Instant::now();
    let answers = rt.block_on(async {
        let mut tasks = Vec::new();
        for (route, body) in [
            ("/v1/regions/lookup", &points),
            ("/v1/waypoints/batch", &frames),
        ] {
            for _ in 0..4 {
                let (url, body) = (format!("{base}{route}"), body.clone());
                tasks.push(tokio::spawn(async move {
                    let r = client()
                        .post(&url)
                        .header("content-type", "application/json")
                        .body(body)
                        .send()
                        .await
                        .unwrap();
                    read(r).await
                }));
            }
        }
        let mut answers = Vec::new();
        for t in tasks {
            answers.push(t.await.unwrap());
        }
        answers
    });
    for a in &answers {
        assert_eq!(assert_problem(a, 413), "Batch too large");
    }
    let peak = peak_rss_kib_of(pid);
    eprintln!(
        "8 concurrent 20 MB bodies: peak RSS {} MiB (from {} MiB) in {:?}",
        peak / 1024,
        baseline / 1024,
        started.elapsed()
    );
    // The bodies themselves are 160 MB; building them into values took 2.5 GB for four.
    assert!(
        peak - baseline < 400 << 10,
        "peak RSS grew by {} MiB",
        (peak - baseline) / 1024
    );
}

/// The fixture ensemble, for the routes that decode images.
fn waypoint_config(dir: &std::path::Path) -> anyd::ServeConfig {
    let mut c = config(fixture_map(dir), fixture_models());
    c.max_image_bytes = 4 << 20;
    c
}

fn jpeg(w: u32, h: u32) -> String {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut out, image::ImageFormat::Jpeg)
        .unwrap();
    base64::engine::general_purpose::STANDARD.encode(out.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn decoded_pixels_are_bounded_per_frame_and_per_request() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = waypoint_config(dir.path());
    c.max_decoding_pixels = 100_000;
    c.max_pixels_per_request = 150_000;
    let server = start(c).await;
    let base = format!("http://{}", server.addr);
    let frame = |image: &str| json!({"image": image, "speed": 3.0, "city": "MIA"});

    let a = post_json(&format!("{base}/v1/waypoints"), &frame(&jpeg(400, 300))).await;
    assert_eq!(assert_problem(&a, 413), "image has too many pixels");
    assert!(
        a.json["detail"]
            .as_str()
            .unwrap()
            .contains("400×300 = 120000 pixels"),
        "{}",
        a.text
    );

    let small = jpeg(250, 200); // 50,000 pixels
    let two = json!({"frames": [frame(&small), frame(&small)]});
    assert_eq!(
        post_json(&format!("{base}/v1/waypoints/batch"), &two)
            .await
            .status,
        200
    );
    let four = json!({"frames": [frame(&small), frame(&small), frame(&small), frame(&small)]});
    let a = post_json(&format!("{base}/v1/waypoints/batch"), &four).await;
    assert_eq!(
        assert_problem(&a, 413),
        "The request's images have too many pixels together"
    );
    assert!(
        a.json["detail"]
            .as_str()
            .unwrap()
            .contains("200000 pixels in all"),
        "{}",
        a.text
    );
    let m = get(&format!("{base}/metrics")).await.text;
    assert_eq!(
        metric(&m, "anyd_images_decoded_total"),
        2.0,
        "refused frames were decoded: {m}"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_that_times_out_stops_decoding_its_frames() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = waypoint_config(dir.path());
    c.request_timeout_s = 0.3;
    c.max_pixels_per_request = 1 << 30;
    let server = start(c).await;
    let base = format!("http://{}", server.addr);
    let image = jpeg(1600, 1200);
    let frames: Vec<_> = (0..64)
        .map(|_| json!({"image": image, "speed": 3.0, "city": "MIA"}))
        .collect();
    let started = Instant::now();
    let a = post_json(
        &format!("{base}/v1/waypoints/batch"),
        &json!({ "frames": frames }),
    )
    .await;
    assert_eq!(assert_problem(&a, 503), "Request timed out");
    let decoded = |m: String| metric(&m, "anyd_images_decoded_total");
    // Once the decode in flight has finished, the count stays where the timeout left it.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let at_timeout = decoded(get(&format!("{base}/metrics")).await.text);
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let later = decoded(get(&format!("{base}/metrics")).await.text);
    eprintln!(
        "{at_timeout} of 64 frames decoded before the 0.3 s timeout ({:?})",
        started.elapsed()
    );
    assert_eq!(
        at_timeout, later,
        "decoding went on after the request had timed out"
    );
    assert!(later < 64.0, "all 64 frames were decoded ({later})");
    server.shutdown().await.unwrap();
}
