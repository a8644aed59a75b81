//! A local stand-in for the OSM API trackpoints endpoint, replaying the recorded responses in
//! `tests/fixtures/osm/nauru/` (see `generate.py` there), with scripted faults.
//!
//! Shared by `regions/tests/fetch.rs` and `api/tests/fetch_resume.rs` (through `#[path]`), so it
//! only uses crates both have: axum, tokio, serde_json.
#![allow(dead_code)] // each test crate uses a different part

use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::{Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

/// Where the recorded responses live (1000-point pages), from a crate's manifest dir.
pub fn fixture_dir(manifest_dir: &str) -> PathBuf {
    recording_dir(manifest_dir, "nauru")
}

/// A named recording of `tests/fixtures/osm/` (`nauru`, `nauru-5000`).
pub fn recording_dir(manifest_dir: &str, name: &str) -> PathBuf {
    let here = Path::new(manifest_dir);
    let regions = if here.join("tests/fixtures/osm").is_dir() {
        here.to_path_buf()
    } else {
        here.join("../regions")
    };
    regions.join("tests/fixtures/osm").join(name)
}

/// One recorded response: the key of a request and the page it returns.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub bbox: String,
    pub page: u32,
    pub file: String,
    pub points: usize,
    pub body: Vec<u8>,
}

/// `index.json` of the fixtures plus the bodies.
#[derive(Debug, Clone)]
pub struct Recording {
    pub bbox: [f64; 4],
    pub tile_size_deg: f64,
    pub page_size: usize,
    pub points: usize,
    pub responses: Vec<Recorded>,
}

impl Recording {
    pub fn load(dir: &Path) -> Recording {
        let index: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("index.json")).unwrap()).unwrap();
        let bbox: Vec<f64> = index["bbox"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let responses = index["responses"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                let file = r["file"].as_str().unwrap().to_string();
                Recorded {
                    bbox: r["bbox"].as_str().unwrap().to_string(),
                    page: r["page"].as_u64().unwrap() as u32,
                    points: r["points"].as_u64().unwrap() as usize,
                    body: std::fs::read(dir.join(&file)).unwrap(),
                    file,
                }
            })
            .collect();
        Recording {
            bbox: [bbox[0], bbox[1], bbox[2], bbox[3]],
            tile_size_deg: index["tile_size_deg"].as_f64().unwrap(),
            page_size: index["page_size"].as_u64().unwrap() as usize,
            points: index["points"].as_u64().unwrap() as usize,
            responses,
        }
    }

    /// The bbox as the CLI takes it.
    pub fn bbox_arg(&self) -> String {
        self.bbox.map(|v| v.to_string()).join(",")
    }

    /// Distinct tile bboxes in the order they first appear (tile order).
    pub fn tile_bboxes(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for r in &self.responses {
            if !out.contains(&r.bbox) {
                out.push(r.bbox.clone());
            }
        }
        out
    }
}

/// What a scripted fault answers instead of the recorded page.
#[derive(Debug, Clone)]
pub enum Fault {
    /// 429 with this `Retry-After`.
    TooManyRequests(&'static str),
    /// 500 Internal Server Error.
    ServerError,
    /// 200 with the first half of the recorded body (a complete response of a cut document).
    Truncated,
    /// This status and plain-text message, as OSM sends its errors.
    Status(u16, &'static str),
    /// The recorded page, but only after this long (past a client's timeout).
    Slow(Duration),
    /// 503 with this `Retry-After` (an HTTP date, say).
    Unavailable(String),
    /// 200 with a body of this many bytes (and its Content-Length).
    Huge(usize),
}

pub type Key = (String, u32);

/// Counters the tests assert on.
#[derive(Default)]
pub struct Log {
    /// Requests per (bbox, page), faults included.
    pub requests: HashMap<Key, u32>,
    /// Recorded pages served whole per (bbox, page).
    pub served: HashMap<Key, u32>,
    /// Every request in arrival order.
    pub order: Vec<Key>,
    /// User-Agent headers that did not name anyd.
    pub bad_user_agents: Vec<String>,
    /// When each request arrived, in arrival order.
    pub arrivals: Vec<(Key, std::time::Instant)>,
}

pub struct Osm {
    responses: HashMap<Key, Vec<u8>>,
    faults: Mutex<HashMap<Key, VecDeque<Fault>>>,
    /// Faults for every request from now on, for any key (a server that is down).
    pub down: Mutex<Option<Fault>>,
    pub log: Mutex<Log>,
    pub in_flight: AtomicUsize,
    pub max_in_flight: AtomicUsize,
    /// Time each response takes, so that concurrent requests overlap observably.
    delay: Duration,
}

impl Osm {
    pub fn log<T>(&self, f: impl FnOnce(&Log) -> T) -> T {
        f(&self.log.lock().unwrap())
    }
}

/// Serves `recording` on 127.0.0.1 at a free port; returns the base URL and the shared state.
/// `faults` are answered, in order, to the first requests of their key.
pub async fn start(
    recording: &Recording,
    faults: Vec<(Key, Fault)>,
    delay: Duration,
) -> (String, Arc<Osm>) {
    let mut scripted: HashMap<Key, VecDeque<Fault>> = HashMap::new();
    for (key, fault) in faults {
        scripted.entry(key).or_default().push_back(fault);
    }
    let osm = Arc::new(Osm {
        responses: recording
            .responses
            .iter()
            .map(|r| ((r.bbox.clone(), r.page), r.body.clone()))
            .collect(),
        faults: Mutex::new(scripted),
        down: Mutex::new(None),
        log: Mutex::new(Log::default()),
        in_flight: AtomicUsize::new(0),
        max_in_flight: AtomicUsize::new(0),
        delay,
    });
    let app = Router::new()
        .route("/api/0.6/trackpoints", get(trackpoints))
        .with_state(osm.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr: SocketAddr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (format!("http://{addr}"), osm)
}

struct InFlight<'a>(&'a AtomicUsize);
impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

async fn trackpoints(
    State(osm): State<Arc<Osm>>,
    Query(query): Query<HashMap<String, String>>,
    headers: HeaderMap,
) -> Response {
    let now = osm.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
    let _guard = InFlight(&osm.in_flight);
    osm.max_in_flight.fetch_max(now, Ordering::SeqCst);

    let bbox = query.get("bbox").cloned().unwrap_or_default();
    let page: u32 = match query.get("page").map(|p| p.parse()) {
        None => 0,
        Some(Ok(p)) => p,
        Some(Err(_)) => return text(StatusCode::BAD_REQUEST, "Page number must be an integer"),
    };
    let key = (bbox.clone(), page);
    let user_agent = headers
        .get(header::USER_AGENT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    {
        let mut log = osm.log.lock().unwrap();
        *log.requests.entry(key.clone()).or_default() += 1;
        log.order.push(key.clone());
        log.arrivals.push((key.clone(), std::time::Instant::now()));
        if !user_agent.starts_with("anyd/") {
            log.bad_user_agents.push(user_agent.clone());
        }
    }
    tokio::time::sleep(osm.delay).await;

    // The API's own checks, with its messages.
    let corners: Vec<f64> = bbox.split(',').filter_map(|v| v.parse().ok()).collect();
    if corners.len() != 4 {
        return text(
            StatusCode::BAD_REQUEST,
            "The parameter bbox is required, and must be of the form min_lon,min_lat,max_lon,max_lat.",
        );
    }
    if (corners[2] - corners[0]) * (corners[3] - corners[1]) > 0.25 {
        return text(
            StatusCode::BAD_REQUEST,
            "The maximum bbox size is 0.25, and your request was too large. Either request a smaller area, or use planet.osm",
        );
    }
    if !user_agent.starts_with("anyd/") {
        return text(StatusCode::FORBIDDEN, "Missing or generic User-Agent");
    }

    let fault = osm
        .faults
        .lock()
        .unwrap()
        .get_mut(&key)
        .and_then(VecDeque::pop_front)
        .or_else(|| osm.down.lock().unwrap().clone());
    let Some(body) = osm.responses.get(&key) else {
        // Not recorded: the test asked for something the real API was never asked.
        return text(
            StatusCode::NOT_FOUND,
            &format!("no recorded response for bbox={bbox}&page={page}"),
        );
    };
    match fault {
        Some(Fault::TooManyRequests(retry_after)) => (
            StatusCode::TOO_MANY_REQUESTS,
            [(header::RETRY_AFTER, retry_after)],
            "You have downloaded too much data. Please try again later.",
        )
            .into_response(),
        Some(Fault::ServerError) => {
            text(StatusCode::INTERNAL_SERVER_ERROR, "Internal Server Error")
        }
        Some(Fault::Truncated) => gpx(body[..body.len() / 2].to_vec()),
        Some(Fault::Status(status, message)) => {
            text(StatusCode::from_u16(status).unwrap(), message)
        }
        Some(Fault::Unavailable(retry_after)) => (
            StatusCode::SERVICE_UNAVAILABLE,
            [(header::RETRY_AFTER, retry_after)],
            "Database offline for maintenance",
        )
            .into_response(),
        Some(Fault::Huge(bytes)) => gpx(vec![b' '; bytes]),
        Some(Fault::Slow(wait)) => {
            tokio::time::sleep(wait).await;
            gpx(body.clone())
        }
        None => {
            *osm.log.lock().unwrap().served.entry(key).or_default() += 1;
            gpx(body.clone())
        }
    }
}

fn text(status: StatusCode, message: &str) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
        message.to_string(),
    )
        .into_response()
}

fn gpx(body: Vec<u8>) -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/gpx+xml; charset=utf-8")],
        body,
    )
        .into_response()
}
