//! Prometheus counters and histograms, written as the text exposition format at `GET /metrics`.
//!
//! Lock-free on the request path: the set of routes is fixed when the router is built, so every
//! series is an atomic in a table that is only read afterwards, and the request middleware names a
//! route by its position in that table ([`Metrics::observe_route`]): no string lookup per request.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::Duration;

/// Latency buckets, seconds.
const LATENCY_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// Inference batch size buckets, frames.
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0];
/// The status codes counted one by one; others go to `other`.
const STATUSES: &[u16] = &[
    200, 400, 401, 404, 405, 408, 413, 415, 422, 429, 500, 503, 504,
];

/// A fixed-bucket histogram of atomics.
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    buckets: Vec<AtomicU64>,
    count: AtomicU64,
    /// Sum in micro-units, so it fits an integer atomic.
    sum_micros: AtomicU64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            buckets: bounds.iter().map(|_| AtomicU64::new(0)).collect(),
            count: AtomicU64::new(0),
            sum_micros: AtomicU64::new(0),
        }
    }

    /// Records one observation.
    pub fn observe(&self, value: f64) {
        // Buckets are cumulative in the output; store the first bucket that holds the value.
        if let Some(i) = self.bounds.iter().position(|b| value <= *b) {
            self.buckets[i].fetch_add(1, Relaxed);
        }
        self.count.fetch_add(1, Relaxed);
        self.sum_micros
            .fetch_add((value.max(0.0) * 1e6) as u64, Relaxed);
    }

    fn write(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cumulative = 0;
        for (bound, n) in self.bounds.iter().zip(&self.buckets) {
            cumulative += n.load(Relaxed);
            let _ = writeln!(
                out,
                "{name}_bucket{{{labels}{sep}le=\"{bound}\"}} {cumulative}"
            );
        }
        let count = self.count.load(Relaxed);
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {count}");
        let sum = self.sum_micros.load(Relaxed) as f64 / 1e6;
        let braces = |s: &str| {
            if s.is_empty() {
                String::new()
            } else {
                format!("{{{s}}}")
            }
        };
        let _ = writeln!(out, "{name}_sum{} {sum}", braces(labels));
        let _ = writeln!(out, "{name}_count{} {count}", braces(labels));
    }
}

/// Series of one route.
#[derive(Debug)]
struct RouteSeries {
    by_status: Vec<AtomicU64>,
    other_status: AtomicU64,
    latency: Histogram,
}

impl RouteSeries {
    fn new() -> Self {
        Self {
            by_status: STATUSES.iter().map(|_| AtomicU64::new(0)).collect(),
            other_status: AtomicU64::new(0),
            latency: Histogram::new(LATENCY_BUCKETS),
        }
    }
}

/// All the service's metrics.
///
/// ```
/// let m = anyd::Metrics::new(["/v1/region"]);
/// m.observe_request("/v1/region", 200, std::time::Duration::from_millis(3));
/// assert!(m.render().contains("anyd_http_requests_total{route=\"/v1/region\",status=\"200\"} 1"));
/// ```
#[derive(Debug)]
pub struct Metrics {
    /// In the order given to [`Metrics::new`]: a route's position is its index.
    routes: Vec<(String, RouteSeries)>,
    /// Route template → index into `routes`.
    route_index: BTreeMap<String, usize>,
    /// Requests that matched no route.
    unmatched: RouteSeries,
    pub inference_batch_size: Histogram,
    pub inference_seconds: Histogram,
    pub inference_errors: AtomicU64,
    pub queue_full: AtomicU64,
    pub lookups: AtomicU64,
    pub lookup_misses: AtomicU64,
    pub frames_predicted: AtomicU64,
    /// Frames dropped before inference because their request had ended.
    pub inference_skipped: AtomicU64,
    /// Images decoded for `/v1/waypoints*`.
    pub images_decoded: AtomicU64,
    /// Requests refused with 503 because a limit of concurrent work was reached.
    pub overloaded: AtomicU64,
    pub reloads_ok: AtomicU64,
    pub reloads_failed: AtomicU64,
}

impl Metrics {
    /// Metrics for a fixed set of route templates (as axum's `MatchedPath` spells them).
    pub fn new<I, S>(routes: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<String>,
    {
        let routes: Vec<(String, RouteSeries)> = routes
            .into_iter()
            .map(|r| (r.into(), RouteSeries::new()))
            .collect();
        let route_index = routes
            .iter()
            .enumerate()
            .map(|(i, (r, _))| (r.clone(), i))
            .collect();
        Self {
            routes,
            route_index,
            unmatched: RouteSeries::new(),
            inference_batch_size: Histogram::new(BATCH_BUCKETS),
            inference_seconds: Histogram::new(LATENCY_BUCKETS),
            inference_errors: AtomicU64::new(0),
            queue_full: AtomicU64::new(0),
            lookups: AtomicU64::new(0),
            lookup_misses: AtomicU64::new(0),
            frames_predicted: AtomicU64::new(0),
            inference_skipped: AtomicU64::new(0),
            images_decoded: AtomicU64::new(0),
            overloaded: AtomicU64::new(0),
            reloads_ok: AtomicU64::new(0),
            reloads_failed: AtomicU64::new(0),
        }
    }

    /// Counts one answered request of `route` (a template, or anything else for unmatched ones).
    pub fn observe_request(&self, route: &str, status: u16, elapsed: Duration) {
        self.observe_route(self.route_index(route), status, elapsed);
    }

    /// The index of a route template, for [`Metrics::observe_route`]; `None` if it is not one.
    ///
    /// ```
    /// let m = anyd::Metrics::new(["/healthz", "/v1/region"]);
    /// assert_eq!(m.route_index("/v1/region"), Some(1));
    /// assert_eq!(m.route_index("/nope"), None);
    /// ```
    pub fn route_index(&self, route: &str) -> Option<usize> {
        self.route_index.get(route).copied()
    }

    /// As [`Metrics::observe_request`], with the route already resolved to its index (`None`:
    /// unmatched). This is the request path's form.
    pub fn observe_route(&self, route: Option<usize>, status: u16, elapsed: Duration) {
        let series = route
            .and_then(|i| self.routes.get(i))
            .map_or(&self.unmatched, |(_, s)| s);
        match STATUSES.iter().position(|s| *s == status) {
            Some(i) => series.by_status[i].fetch_add(1, Relaxed),
            None => series.other_status.fetch_add(1, Relaxed),
        };
        series.latency.observe(elapsed.as_secs_f64());
    }

    /// Counts region lookups (`points`) of which `misses` were outside every city.
    pub fn observe_lookups(&self, points: u64, misses: u64) {
        self.lookups.fetch_add(points, Relaxed);
        // Shared between the cores: skip the write that would add nothing.
        if misses > 0 {
            self.lookup_misses.fetch_add(misses, Relaxed);
        }
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut out = String::with_capacity(16 * 1024);
        out.push_str("# HELP anyd_http_requests_total HTTP requests answered, by route template and status.\n");
        out.push_str("# TYPE anyd_http_requests_total counter\n");
        // Sorted by template, as before the table was indexed: stable output for readers.
        let all = self
            .route_index
            .iter()
            .map(|(r, &i)| (r.as_str(), &self.routes[i].1))
            .chain(std::iter::once(("unmatched", &self.unmatched)));
        for (route, series) in all.clone() {
            for (status, n) in STATUSES.iter().zip(&series.by_status) {
                let n = n.load(Relaxed);
                if n > 0 {
                    let _ = writeln!(
                        out,
                        "anyd_http_requests_total{{route=\"{route}\",status=\"{status}\"}} {n}"
                    );
                }
            }
            let other = series.other_status.load(Relaxed);
            if other > 0 {
                let _ = writeln!(
                    out,
                    "anyd_http_requests_total{{route=\"{route}\",status=\"other\"}} {other}"
                );
            }
        }
        out.push_str("# HELP anyd_http_request_duration_seconds Time from request to response head, by route template.\n");
        out.push_str("# TYPE anyd_http_request_duration_seconds histogram\n");
        for (route, series) in all {
            series.latency.write(
                &mut out,
                "anyd_http_request_duration_seconds",
                &format!("route=\"{route}\""),
            );
        }
        out.push_str("# HELP anyd_inference_batch_size Frames per ONNX Runtime call.\n");
        out.push_str("# TYPE anyd_inference_batch_size histogram\n");
        self.inference_batch_size
            .write(&mut out, "anyd_inference_batch_size", "");
        out.push_str("# HELP anyd_inference_seconds Time of one ensemble call (all members).\n");
        out.push_str("# TYPE anyd_inference_seconds histogram\n");
        self.inference_seconds
            .write(&mut out, "anyd_inference_seconds", "");
        let counters: [(&str, &str, &AtomicU64); 11] = [
            (
                "anyd_inference_errors_total",
                "Ensemble calls that failed.",
                &self.inference_errors,
            ),
            (
                "anyd_inference_queue_full_total",
                "Frames refused because the inference queue was full.",
                &self.queue_full,
            ),
            (
                "anyd_frames_predicted_total",
                "Frames answered with waypoints.",
                &self.frames_predicted,
            ),
            (
                "anyd_inference_skipped_total",
                "Frames not inferred because their request had ended (timeout, disconnect).",
                &self.inference_skipped,
            ),
            (
                "anyd_images_decoded_total",
                "Images decoded for /v1/waypoints and /v1/waypoints/batch.",
                &self.images_decoded,
            ),
            (
                "anyd_overloaded_total",
                "Requests refused with 503 at the limit of concurrent requests or buffered body bytes.",
                &self.overloaded,
            ),
            (
                "anyd_region_lookups_total",
                "Points looked up (single and batch).",
                &self.lookups,
            ),
            (
                "anyd_region_lookup_misses_total",
                "Looked-up points outside every city.",
                &self.lookup_misses,
            ),
            (
                "anyd_reloads_total",
                "Successful reloads of map and models.",
                &self.reloads_ok,
            ),
            (
                "anyd_reload_failures_total",
                "Refused reloads (the old map and models kept serving).",
                &self.reloads_failed,
            ),
            (
                "anyd_up",
                "Always 1 while the service answers.",
                &AtomicU64::new(1),
            ),
        ];
        for (name, help, value) in counters {
            let kind = if name == "anyd_up" {
                "gauge"
            } else {
                "counter"
            };
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {}",
                value.load(Relaxed)
            );
        }
        out
    }
}
