//! `fetch` against a local server replaying recorded OSM API trackpoints responses (real Nauru
//! points, six tiles, eleven pages), with scripted 429, 500, 400, timeout and truncated-body faults.

mod fetch_server;

use std::collections::BTreeSet;
use std::fs;
use std::path::Path;
use std::time::Duration;

use anyd_regions::{
    fetch, parse_page, plan_tiles, Extent, FetchConfig, FetchError, FetchEvent, FetchManifest,
    FetchReport, FETCH_MANIFEST_FILE,
};
use fetch_server::{Fault, Key, Recording};

fn recording() -> Recording {
    Recording::load(&fetch_server::fixture_dir(env!("CARGO_MANIFEST_DIR")))
}

fn bbox(rec: &Recording) -> Extent {
    let [west, south, east, north] = rec.bbox;
    Extent {
        west,
        south,
        east,
        north,
    }
}

/// The recording's tiling and page size, fast retries. The timeout is generous: a page that
/// merely took long on a loaded machine must not turn into an extra retry and break the counts
/// the tests assert (`timeouts_are_retried` shortens it).
fn config(base_url: &str, rec: &Recording) -> FetchConfig {
    FetchConfig {
        base_url: base_url.to_string(),
        requests_per_second: 200.0,
        max_retries: 3,
        backoff_base: Duration::from_millis(5),
        backoff_cap: Duration::from_millis(40),
        timeout: Duration::from_secs(10),
        tile_size_deg: rec.tile_size_deg,
        page_size: rec.page_size,
        ..FetchConfig::default()
    }
}

fn key(rec: &Recording, tile: usize, page: u32) -> Key {
    (rec.tile_bboxes()[tile].clone(), page)
}

async fn run(
    config: &FetchConfig,
    rec: &Recording,
    out: &Path,
) -> (Result<FetchReport, FetchError>, Vec<FetchEvent>) {
    let mut events = Vec::new();
    let result = fetch(config, "NRU", &bbox(rec), out, |p| {
        events.push(p.event.clone())
    })
    .await;
    (result, events)
}

fn files_in(dir: &Path) -> BTreeSet<String> {
    fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect()
}

/// Every recorded page is on disk byte for byte, and nothing else but the manifest.
fn assert_output_is_the_recording(rec: &Recording, out: &Path) {
    let dir = out.join("NRU");
    let mut expected: BTreeSet<String> = rec.responses.iter().map(|r| r.file.clone()).collect();
    expected.insert(FETCH_MANIFEST_FILE.to_string());
    assert_eq!(files_in(&dir), expected);
    for r in &rec.responses {
        assert!(
            fs::read(dir.join(&r.file)).unwrap() == r.body,
            "{} differs from the recorded response",
            r.file
        );
    }
    let manifest = FetchManifest::read(&dir.join(FETCH_MANIFEST_FILE)).unwrap();
    assert!(manifest.complete);
    assert_eq!(manifest.points(), rec.points);
    let recorded: Vec<(String, u32, usize)> = rec
        .responses
        .iter()
        .map(|r| (r.file.clone(), r.page, r.points))
        .collect();
    let listed: Vec<(String, u32, usize)> = manifest
        .tiles
        .iter()
        .flat_map(|t| &t.pages)
        .map(|p| (p.file.clone(), p.page, p.points))
        .collect();
    assert_eq!(listed, recorded);
    assert!(manifest.tiles.iter().all(|t| t.complete));
}

#[test]
fn plan_matches_the_recorded_requests() {
    for name in ["nauru", "nauru-5000"] {
        let rec = Recording::load(&fetch_server::recording_dir(
            env!("CARGO_MANIFEST_DIR"),
            name,
        ));
        let tiles = plan_tiles(&bbox(&rec), rec.tile_size_deg).unwrap();
        let params: Vec<String> = tiles.iter().map(|t| t.bbox_param.clone()).collect();
        assert_eq!(params, rec.tile_bboxes(), "{name}");
        assert!(rec.tile_bboxes().len() >= 2, "{name}");
        assert!(rec.responses.iter().any(|r| r.page >= 1), "{name}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fetch_retries_faults_and_writes_every_recorded_page() {
    let rec = recording();
    let faults = vec![
        (key(&rec, 0, 1), Fault::TooManyRequests("1")),
        (key(&rec, 1, 0), Fault::ServerError),
        (key(&rec, 2, 1), Fault::Truncated),
    ];
    let faulted: Vec<Key> = faults.iter().map(|(k, _)| k.clone()).collect();
    let (base_url, osm) = fetch_server::start(&rec, faults, Duration::from_millis(20)).await;
    let out = tempfile::tempdir().unwrap();
    let config = config(&base_url, &rec);

    let (result, events) = run(&config, &rec, out.path()).await;
    let report = result.unwrap();
    assert_eq!(report.tiles, 6);
    assert_eq!(report.pages_fetched, rec.responses.len());
    assert_eq!(report.pages_cached, 0);
    assert_eq!(report.points, rec.points);
    assert_eq!(report.retries, 3);
    assert_output_is_the_recording(&rec, out.path());

    osm.log(|log| {
        for r in &rec.responses {
            let k = (r.bbox.clone(), r.page);
            let want = if faulted.contains(&k) { 2 } else { 1 };
            assert_eq!(log.requests[&k], want, "requests for {k:?}");
            assert_eq!(log.served[&k], 1, "whole pages served for {k:?}");
        }
        assert_eq!(
            log.requests.len(),
            rec.responses.len(),
            "asked for unrecorded pages"
        );
        assert!(log.bad_user_agents.is_empty(), "{:?}", log.bad_user_agents);
    });
    let max = osm.max_in_flight.load(std::sync::atomic::Ordering::SeqCst);
    assert!((1..=2).contains(&max), "{max} requests in flight");

    let retries: Vec<(usize, u32, Duration, String)> = events
        .iter()
        .filter_map(|e| match e {
            FetchEvent::Retrying {
                tile,
                page,
                delay,
                reason,
                ..
            } => Some((*tile, *page, *delay, reason.clone())),
            _ => None,
        })
        .collect();
    let retry = |tile, page| {
        let found = retries.iter().find(|r| r.0 == tile && r.1 == page);
        found.unwrap_or_else(|| panic!("no retry of tile {tile} page {page}: {retries:?}"))
    };
    let (_, _, delay, reason) = retry(0, 1);
    assert_eq!(*delay, Duration::from_secs(1), "Retry-After not honoured");
    assert!(reason.contains("429"), "{reason}");
    assert!(retry(1, 0).3.contains("500"));
    assert!(retry(2, 1).3.contains("not a complete GPX document"));
    let completed = events
        .iter()
        .filter(|e| matches!(e, FetchEvent::TileComplete { .. }))
        .count();
    assert_eq!(completed, 6);

    // Running again is a no-op: everything comes from the cache.
    let before = osm.log(|log| log.order.len());
    let (again, _) = run(&config, &rec, out.path()).await;
    let again = again.unwrap();
    assert_eq!(
        (again.pages_fetched, again.pages_cached),
        (0, rec.responses.len())
    );
    assert_eq!(osm.log(|log| log.order.len()), before);
    assert_output_is_the_recording(&rec, out.path());

    // Another bbox into the same directory would mix tiles: refused, naming the manifest.
    let other = Extent {
        north: -0.45,
        ..bbox(&rec)
    };
    let err = fetch(&config, "NRU", &other, out.path(), |_| {})
        .await
        .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("fetch.json") && msg.contains("bbox"), "{msg}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn timeouts_are_retried() {
    // Kept apart from the in-flight count: the server cannot tell that the client gave up, so a
    // stalled answer would still count as in flight after the client moved on.
    let rec = recording();
    let slow = key(&rec, 3, 0);
    // The stall is far longer than the timeout, so no scheduling delay can let it answer in time.
    let faults = vec![(slow.clone(), Fault::Slow(Duration::from_secs(60)))];
    let (base_url, osm) = fetch_server::start(&rec, faults, Duration::ZERO).await;
    let out = tempfile::tempdir().unwrap();
    let config = FetchConfig {
        timeout: Duration::from_secs(2),
        ..config(&base_url, &rec)
    };

    let (result, events) = run(&config, &rec, out.path()).await;
    assert_eq!(result.unwrap().retries, 1);
    let reasons: Vec<&String> = events
        .iter()
        .filter_map(|e| match e {
            FetchEvent::Retrying {
                tile: 3,
                page: 0,
                reason,
                ..
            } => Some(reason),
            _ => None,
        })
        .collect();
    assert_eq!(reasons.len(), 1, "{reasons:?}");
    assert!(reasons[0].contains("timed out"), "{}", reasons[0]);
    assert_eq!(osm.log(|log| log.requests[&slow]), 2);
    assert_output_is_the_recording(&rec, out.path());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn truncated_page_is_reported_then_resumed_without_refetching() {
    let rec = recording();
    let broken = key(&rec, 2, 1);
    let config = config("http://unused", &rec);
    let attempts = config.max_retries + 1;
    let faults = (0..attempts)
        .map(|_| (broken.clone(), Fault::Truncated))
        .collect();
    let (base_url, osm) = fetch_server::start(&rec, faults, Duration::from_millis(5)).await;
    let config = FetchConfig { base_url, ..config };
    let out = tempfile::tempdir().unwrap();

    let (result, _) = run(&config, &rec, out.path()).await;
    let err = result.unwrap_err();
    let msg = err.to_string();
    let url = format!(
        "{}/api/0.6/trackpoints?bbox={}&page=1",
        config.base_url, broken.0
    );
    assert!(matches!(err, FetchError::RetriesExhausted { .. }), "{msg}");
    assert!(msg.contains("tile-2 page 1"), "{msg}");
    assert!(msg.contains(&url), "{msg}");
    assert!(msg.contains(&format!("after {attempts} attempts")), "{msg}");
    assert!(msg.contains("not a complete GPX document"), "{msg}");
    assert_eq!(osm.log(|log| log.requests[&broken]), attempts);

    // What is on disk is whole, recorded pages and the manifest lists exactly those.
    let dir = out.path().join("NRU");
    let manifest = FetchManifest::read(&dir.join(FETCH_MANIFEST_FILE)).unwrap();
    assert!(!manifest.complete);
    assert!(!manifest.tiles[2].complete);
    let listed: BTreeSet<String> = manifest
        .tiles
        .iter()
        .flat_map(|t| &t.pages)
        .map(|p| p.file.clone())
        .collect();
    let mut on_disk = files_in(&dir);
    on_disk.remove(FETCH_MANIFEST_FILE);
    assert_eq!(listed, on_disk);
    assert!(!on_disk.contains("tile-2-page-1.gpx"));
    for r in rec.responses.iter().filter(|r| on_disk.contains(&r.file)) {
        assert!(fs::read(dir.join(&r.file)).unwrap() == r.body, "{}", r.file);
    }
    let served_before = osm.log(|log| log.served.clone());

    // The faults are spent: the second run fetches only what is missing.
    let (result, events) = run(&config, &rec, out.path()).await;
    let report = result.unwrap();
    assert_eq!(report.pages_cached, on_disk.len());
    assert_eq!(report.pages_fetched, rec.responses.len() - on_disk.len());
    let cached = events
        .iter()
        .filter(|e| matches!(e, FetchEvent::PageCached { .. }))
        .count();
    assert_eq!(cached, on_disk.len());
    osm.log(|log| {
        for (k, n) in &served_before {
            assert_eq!(log.served[k], *n, "{k:?} was fetched again");
        }
        for r in &rec.responses {
            assert_eq!(log.served[&(r.bbox.clone(), r.page)], 1, "{}", r.file);
        }
    });
    assert_output_is_the_recording(&rec, out.path());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_errors_stop_at_once_with_the_servers_message() {
    let rec = recording();
    let refused = key(&rec, 0, 0);
    let message = "The maximum bbox size is 0.25, and your request was too large. Either request a smaller area, or use planet.osm";
    let faults = vec![(refused.clone(), Fault::Status(400, message))];
    let (base_url, osm) = fetch_server::start(&rec, faults, Duration::ZERO).await;
    let config = FetchConfig {
        max_in_flight: 1,
        ..config(&base_url, &rec)
    };
    let out = tempfile::tempdir().unwrap();

    let (result, events) = run(&config, &rec, out.path()).await;
    let msg = result.unwrap_err().to_string();
    assert!(msg.contains("HTTP 400"), "{msg}");
    assert!(msg.contains(message), "{msg}");
    assert!(msg.contains(&format!("bbox={}&page=0", refused.0)), "{msg}");
    assert!(!events
        .iter()
        .any(|e| matches!(e, FetchEvent::Retrying { .. })));
    assert_eq!(osm.log(|log| log.order.clone()), vec![refused]);
}

#[test]
fn pages_keep_timed_traces_and_anonymous_points_with_their_segments() {
    let rec = recording();
    let (mut identifiable, mut trackable, mut anonymous) = (0, 0, 0);
    for r in &rec.responses {
        let gpx = parse_page(&r.body).unwrap();
        let mut seen_anonymous = false;
        for track in &gpx.tracks {
            let points: Vec<_> = track.segments.iter().flat_map(|s| &s.points).collect();
            let timed = points.iter().filter(|p| p.time.is_some()).count();
            if timed == 0 {
                // One anonymous track per page, last, a single segment sorted by position.
                assert!(!seen_anonymous, "{}: two anonymous tracks", r.file);
                seen_anonymous = true;
                assert_eq!(track.segments.len(), 1);
                assert!(track.name.is_none());
                let pos: Vec<(f64, f64)> = points
                    .iter()
                    .map(|p| (p.point().y(), p.point().x()))
                    .collect();
                assert!(pos.windows(2).all(|w| w[0] <= w[1]), "{}: unsorted", r.file);
                anonymous += points.len();
            } else {
                assert_eq!(timed, points.len(), "{}: partly timed track", r.file);
                assert!(
                    !seen_anonymous,
                    "{}: timed track after anonymous points",
                    r.file
                );
                if track.name.is_some() {
                    assert!(track.links[0].href.contains("/traces/"));
                    identifiable += points.len();
                } else {
                    trackable += points.len();
                }
            }
        }
        assert_eq!(fetch_points(&gpx), r.points, "{}", r.file);
    }
    assert!(identifiable > 0 && trackable > 0 && anonymous > 0);
    assert_eq!(identifiable + trackable + anonymous, rec.points);
    let segments: usize = rec
        .responses
        .iter()
        .map(|r| parse_page(&r.body).unwrap())
        .flat_map(|g| g.tracks)
        .filter(|t| t.segments.len() > 1)
        .count();
    assert!(segments > 0, "no trace with several segments");
}

fn fetch_points(gpx: &gpx::Gpx) -> usize {
    anyd_regions::page_points(gpx)
}

#[test]
fn ingest_reads_every_page_as_fetched() {
    // The contract with `regions build`: the pages written by fetch are what ingest reads.
    let rec = recording();
    for r in &rec.responses {
        let file = anyd_regions::read_gpx(&r.body, Path::new(&r.file)).unwrap();
        assert_eq!(file.read as usize, r.points, "{}", r.file);
        assert_eq!(file.invalid, 0, "{}", r.file);
        let segments: usize = parse_page(&r.body)
            .unwrap()
            .tracks
            .iter()
            .map(|t| t.segments.iter().filter(|s| !s.points.is_empty()).count())
            .sum();
        assert_eq!(file.segments.len(), segments, "{}", r.file);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn default_page_size_reads_full_5000_point_pages() {
    // The API's real page size, and a 503 whose Retry-After is an HTTP date already past.
    let rec = Recording::load(&fetch_server::recording_dir(
        env!("CARGO_MANIFEST_DIR"),
        "nauru-5000",
    ));
    assert_eq!(rec.page_size, anyd_regions::MAX_PAGE_POINTS);
    assert!(rec.responses.iter().any(|r| r.points == rec.page_size));
    let past = "Sun, 06 Nov 1994 08:49:37 GMT";
    let faults = vec![(key(&rec, 1, 0), Fault::Unavailable(past.to_string()))];
    let (base_url, osm) = fetch_server::start(&rec, faults, Duration::ZERO).await;
    let config = FetchConfig {
        base_url,
        requests_per_second: 100.0,
        tile_size_deg: rec.tile_size_deg,
        ..FetchConfig::default()
    };
    assert_eq!(config.page_size, rec.page_size);
    let out = tempfile::tempdir().unwrap();

    let (result, events) = run(&config, &rec, out.path()).await;
    let report = result.unwrap();
    assert_eq!(
        (report.tiles, report.pages_fetched, report.retries),
        (2, 3, 1)
    );
    let delay = events.iter().find_map(|e| match e {
        FetchEvent::Retrying { delay, reason, .. } if reason.contains("503") => Some(*delay),
        _ => None,
    });
    assert_eq!(delay, Some(Duration::ZERO), "{events:?}");
    assert_output_is_the_recording(&rec, out.path());
    osm.log(|log| assert_eq!(log.order.len(), 4));
}

/// A page body over `MAX_BODY_BYTES` is refused, whether the server declares its length or
/// streams it without one, and the fetch stops naming the limit (a 64 MB body is not a page).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_bodies_are_refused_with_or_without_a_length() {
    let rec = recording();
    let huge = anyd_regions::MAX_BODY_BYTES + 1;
    let faults = vec![(key(&rec, 0, 0), Fault::Huge(huge))];
    let (base_url, _osm) = fetch_server::start(&rec, faults, Duration::ZERO).await;
    let declared = FetchConfig {
        max_in_flight: 1,
        ..config(&base_url, &rec)
    };
    let out = tempfile::tempdir().unwrap();
    let msg = run(&declared, &rec, out.path())
        .await
        .0
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains(&format!("the response body is {huge} bytes, over the")),
        "{msg}"
    );

    // Chunked, no Content-Length, and it never ends: the reader stops at the limit.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        while let Ok((mut socket, _)) = listener.accept().await {
            tokio::spawn(async move {
                let mut head = [0u8; 4096];
                let _ = socket.read(&mut head).await;
                let header = "HTTP/1.1 200 OK\r\nContent-Type: application/gpx+xml\r\nTransfer-Encoding: chunked\r\n\r\n";
                if socket.write_all(header.as_bytes()).await.is_err() {
                    return;
                }
                let chunk = format!("{:x}\r\n{}\r\n", 1 << 20, " ".repeat(1 << 20));
                while socket.write_all(chunk.as_bytes()).await.is_ok() {}
            });
        }
    });
    let config = FetchConfig {
        max_in_flight: 1,
        ..config(&format!("http://{addr}"), &rec)
    };
    let out = tempfile::tempdir().unwrap();
    let msg = run(&config, &rec, out.path())
        .await
        .0
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("the response body is over the 33554432 bytes a page may be"),
        "{msg}"
    );
}

/// A 429 to one worker holds back every worker for its Retry-After, not only the one that got it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_429_holds_back_every_worker() {
    let rec = recording();
    let limited = key(&rec, 0, 0);
    let faults = vec![(limited.clone(), Fault::TooManyRequests("1"))];
    let (base_url, osm) = fetch_server::start(&rec, faults, Duration::from_millis(5)).await;
    let config = FetchConfig {
        max_in_flight: 2,
        ..config(&base_url, &rec)
    };
    let out = tempfile::tempdir().unwrap();
    run(&config, &rec, out.path()).await.0.unwrap();
    let arrivals = osm.log(|log| log.arrivals.clone());
    let t429 = arrivals.iter().find(|(k, _)| *k == limited).unwrap().1;
    // Requests already on their way when the 429 came back may land just after it.
    let during: Vec<_> = arrivals
        .iter()
        .filter(|(_, t)| {
            *t > t429 + Duration::from_millis(150) && *t < t429 + Duration::from_millis(900)
        })
        .map(|(k, _)| k.clone())
        .collect();
    assert!(
        during.is_empty(),
        "requests during the Retry-After: {during:?}"
    );
    assert_output_is_the_recording(&rec, out.path());
}

/// `regions build` refuses a city whose fetch did not finish, unless told to use it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unfinished_fetch_is_refused_by_build_unless_allowed() {
    let rec = recording();
    let faults = vec![(key(&rec, 5, 0), Fault::Status(400, "no"))];
    let (base_url, _osm) = fetch_server::start(&rec, faults, Duration::ZERO).await;
    let config = FetchConfig {
        max_in_flight: 1,
        ..config(&base_url, &rec)
    };
    let out = tempfile::tempdir().unwrap();
    run(&config, &rec, out.path()).await.0.unwrap_err();
    let table =
        anyd_regions::CityTable::load(&anyd_io::default_data_dir().join("cities.toml")).unwrap();
    let opts = anyd_regions::BuildOptions {
        cities: Some(vec!["NRU".into()]),
        k: 2,
        ..Default::default()
    };
    let err = anyd_regions::build(&table, out.path(), &opts, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("fetch.json: the fetch of NRU is unfinished (5 of 6 tiles complete)")
            && err.contains("--allow-incomplete"),
        "{err}"
    );
    let allowed = anyd_regions::BuildOptions {
        allow_incomplete: true,
        ..opts
    };
    let built = anyd_regions::build(&table, out.path(), &allowed, None).unwrap();
    assert_eq!(built.map.cities.len(), 1);
}
