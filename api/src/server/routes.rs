//! The route table: every route of the service once, with its method, its handler and its OpenAPI
//! operation. The router ([`router`]), the metrics' route labels, the middleware's route matching
//! ([`route_of`]) and the paths of `/openapi.json` ([`openapi_document`]) are all read off
//! [`ROUTES`], so adding a route is adding one entry.

use std::sync::{Arc, Mutex};

use anyd_regions::RegionIndex;
use axum::body::Bytes;
use axum::extract::{Request, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::{on, MethodFilter, MethodRouter};
use axum::Router;
use serde_json::Value;

use super::config::ServeConfig;
use super::openapi::Served;
use super::problem::ApiError;
use super::state::AppState;
use super::{openapi, ops, page, regions, waypoints};

/// Every route, in the order the metrics number them: template, handler, OpenAPI operation.
#[rustfmt::skip]
pub const ROUTES: &[Route] = &[
    Route::get("/", |m| on(m, page::index), openapi::page),
    Route::get("/assets/{file}", |m| on(m, page::assets), openapi::asset),
    Route::get("/healthz", |m| on(m, ops::healthz), openapi::healthz).probe(),
    Route::get("/readyz", |m| on(m, ops::readyz), openapi::readyz).probe(),
    Route::get("/metrics", |m| on(m, ops::metrics), openapi::metrics),
    Route::document("/openapi.json", openapi::openapi),
    Route::get("/v1/region", |m| on(m, regions::region), openapi::region)
        .answered_at_once(regions::region_now),
    Route::get("/v1/regions", |m| on(m, regions::regions), openapi::regions),
    Route::post("/v1/regions/lookup", |m| on(m, regions::lookup_batch), openapi::lookup_batch),
    // axum's router cannot match a parameter followed by a suffix, so the handler matches the
    // `.geojson` itself.
    Route::get("/v1/regions/{file}", |m| on(m, regions::city_geojson), openapi::city_geojson)
        .documented_as("/v1/regions/{city}.geojson"),
    Route::post("/v1/waypoints", |m| on(m, waypoints::waypoints), openapi::waypoints),
    // The same handler (it takes either body): documented apart, so that each operation has one
    // media type, as generated clients need.
    Route::post("/v1/waypoints/upload", |m| on(m, waypoints::waypoints), openapi::waypoints_upload),
    Route::post("/v1/waypoints/batch", |m| on(m, waypoints::waypoints_batch), openapi::waypoints_batch),
    Route::post("/v1/admin/reload", |m| on(m, ops::reload), openapi::reload).admin_only(),
];

/// A route's handler, mounted for the route's method: `|m| on(m, handler)`.
type Mount = fn(MethodFilter) -> MethodRouter<Arc<AppState>>;

/// A route's OpenAPI operation object, for a configuration (some limits are configured) and a map.
type Operation = fn(&Served) -> Value;

/// A route's answer computed at once, without awaiting: see [`Route::answered_at_once`].
pub type AnswerNow = fn(&AppState, &Request) -> Response;

/// One route of the service.
#[derive(Debug, Clone, Copy)]
pub struct Route {
    template: &'static str,
    documented_path: &'static str,
    method: Method,
    answer: Answer,
    operation: Operation,
    admin_only: bool,
    /// A health probe: answered even at the limit of concurrent requests, so that a busy
    /// server is not taken for a dead one.
    probe: bool,
    /// Where the template's `{param}` starts, if it has one (always its last segment: see
    /// [`Route::new`]).
    param_at: Option<usize>,
    /// The answer of the route's method without the router (see [`Route::answered_at_once`]).
    now: Option<AnswerNow>,
}

/// How a route answers.
#[derive(Debug, Clone, Copy)]
enum Answer {
    Handler(Mount),
    /// The document [`openapi_document`] reads off this table: made once per generation of the
    /// map (it lists the map's cities and region ids), so it cannot be a handler of the table
    /// itself.
    OpenApiDocument,
}

/// The methods the routes use.
#[derive(Debug, Clone, Copy)]
enum Method {
    Get,
    Post,
}

impl Method {
    fn filter(self) -> MethodFilter {
        match self {
            Method::Get => MethodFilter::GET,
            Method::Post => MethodFilter::POST,
        }
    }

    /// The key of an operation in an OpenAPI path item.
    fn openapi_key(self) -> &'static str {
        match self {
            Method::Get => "get",
            Method::Post => "post",
        }
    }
}

impl Route {
    /// A route whose template is fixed segments and at most one `{param}`, the last segment: the
    /// only shapes [`route_of`] matches (checked when the table is compiled).
    const fn new(
        template: &'static str,
        method: Method,
        answer: Answer,
        operation: Operation,
    ) -> Self {
        let bytes = template.as_bytes();
        let mut param_at = None;
        let mut i = 0;
        while i < bytes.len() {
            if bytes[i] == b'{' {
                assert!(
                    param_at.is_none() && i > 0 && bytes[i - 1] == b'/',
                    "a route template has at most one parameter, a whole segment"
                );
                param_at = Some(i);
            }
            if bytes[i] == b'/' {
                assert!(
                    param_at.is_none(),
                    "a route's parameter is its last segment"
                );
            }
            i += 1;
        }
        assert!(
            param_at.is_none() || bytes[bytes.len() - 1] == b'}',
            "a route's parameter is its last segment"
        );
        Self {
            template,
            documented_path: template,
            method,
            answer,
            operation,
            admin_only: false,
            probe: false,
            param_at,
            now: None,
        }
    }

    const fn get(template: &'static str, mount: Mount, operation: Operation) -> Self {
        Self::new(template, Method::Get, Answer::Handler(mount), operation)
    }

    const fn post(template: &'static str, mount: Mount, operation: Operation) -> Self {
        Self::new(template, Method::Post, Answer::Handler(mount), operation)
    }

    /// `GET`: the document read off this table.
    const fn document(template: &'static str, operation: Operation) -> Self {
        Self::new(template, Method::Get, Answer::OpenApiDocument, operation)
    }

    /// Documented under another spelling of its path than the router's template.
    const fn documented_as(mut self, path: &'static str) -> Self {
        self.documented_path = path;
        self
    }

    /// Mounted, and documented, only when an admin token is configured.
    const fn admin_only(mut self) -> Self {
        self.admin_only = true;
        self
    }

    /// A route whose handler awaits nothing: the middleware, which has matched the path already
    /// ([`route_of`]), calls `now` directly for the route's own method, rather than have the router
    /// match it again, set its extensions and run a handler future. `now` must answer as the
    /// mounted handler does (the handler calls it); `HEAD` still goes through the router.
    const fn answered_at_once(mut self, now: AnswerNow) -> Self {
        assert!(
            matches!(self.method, Method::Get),
            "only GET routes answer at once"
        );
        self.now = Some(now);
        self
    }

    /// The answer at once for a request of `method`, if this route has one (see
    /// [`Route::answered_at_once`]).
    pub fn answer_now(&self, method: &axum::http::Method) -> Option<AnswerNow> {
        self.now.filter(|_| *method == axum::http::Method::GET)
    }

    /// A health probe (see [`Route::is_probe`]).
    const fn probe(mut self) -> Self {
        self.probe = true;
        self
    }

    /// Answered without a slot among `max_concurrent_requests`: the liveness and readiness probes.
    pub fn is_probe(&self) -> bool {
        self.probe
    }

    /// The path template as axum's router and `MatchedPath` spell it: the metrics' `route` label.
    pub fn template(&self) -> &'static str {
        self.template
    }

    /// The path as `/openapi.json` documents it.
    pub fn documented_path(&self) -> &'static str {
        self.documented_path
    }

    /// Whether the route is mounted (`admin`: an admin token is configured).
    fn mounted(&self, admin: bool) -> bool {
        admin || !self.admin_only
    }

    /// Whether this route's template ends in a `{param}` that takes `path`: the fixed part, then
    /// one non-empty segment, as the parameter matches in axum.
    fn takes_param(&self, path: &str) -> bool {
        self.param_at.is_some_and(|at| {
            let path = path.as_bytes();
            path.len() > at
                && path[..at] == self.template.as_bytes()[..at]
                && !path[at..].contains(&b'/')
        })
    }
}

/// The routes mounted under `config`.
fn mounted_under(config: &ServeConfig) -> impl Iterator<Item = &'static Route> {
    let admin = config.admin_token.is_some();
    ROUTES.iter().filter(move |r| r.mounted(admin))
}

/// The index into [`ROUTES`] of the route that answers `path`, as axum's router matches it
/// (`None`: the fallback answers; `admin`: the admin routes are mounted). The metrics and logs
/// name a request's route from this, so the middleware can wrap the whole router once: inside
/// the router, as a layer, it would wrap (and box) every route separately, and its cost per
/// request was the largest part of `/v1/region`'s. Two scans of the table, mostly length
/// comparisons: as fast as the `match` it replaces, and no allocation.
pub(super) fn route_of(path: &str, admin: bool) -> Option<usize> {
    // Fixed templates first, as axum's router prefers them to a parameter: `/v1/regions/lookup`
    // is not a `/v1/regions/{file}`.
    let fixed = ROUTES
        .iter()
        .position(|r| r.param_at.is_none() && r.template == path && r.mounted(admin));
    fixed.or_else(|| {
        ROUTES
            .iter()
            .position(|r| r.takes_param(path) && r.mounted(admin))
    })
}

/// The service's routes over its state, without the request middleware: [`super::service`] wraps
/// this router in it, once, from outside.
pub fn router(state: Arc<AppState>) -> Router {
    let mut api = Router::new();
    for route in mounted_under(&state.config) {
        let method = route.method.filter();
        let answer = match route.answer {
            Answer::Handler(mount) => mount(method),
            Answer::OpenApiDocument => {
                let written = Arc::new(Mutex::new(None));
                on(method, move |State(state): State<Arc<AppState>>| {
                    let written = written.clone();
                    async move { served_document(&state, &written) }
                })
            }
        };
        api = api.route(route.template, answer);
    }
    api.fallback(|| async {
        ApiError::not_found(
            "not-found",
            "No such resource",
            "see /openapi.json for the routes",
        )
    })
    .with_state(state)
}

/// The document of the current generation (its map's cities and region ids), written once per
/// generation: `written` keeps the last one.
fn served_document(state: &AppState, written: &Mutex<Option<(u64, Bytes)>>) -> Response {
    let loaded = state.current();
    let mut written = written
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    let bytes = match &*written {
        Some((generation, bytes)) if *generation == loaded.generation => bytes.clone(),
        _ => {
            let map = loaded.map.as_ref().ok().map(|m| &m.index);
            let document = openapi_document(&state.config, map);
            let bytes = Bytes::from(serde_json::to_vec(&document).unwrap_or_default());
            *written = Some((loaded.generation, bytes.clone()));
            bytes
        }
    };
    ([(header::CONTENT_TYPE, "application/json")], bytes).into_response()
}

/// The OpenAPI document for a configuration and the map it serves: the operations of the mounted
/// routes (limits and the admin route depend on the configuration) under their documented paths,
/// and the map's city codes and region ids as the enums of the places a request may name (`None`:
/// no map, any string).
///
/// ```
/// let doc = anyd::openapi_document(&anyd::ServeConfig::default(), None);
/// assert_eq!(doc["openapi"], "3.1.0");
/// assert!(doc["paths"]["/v1/region"]["get"].is_object());
/// // Without an admin token the admin routes are off, and not documented.
/// assert!(doc["paths"].get("/v1/admin/reload").is_none());
/// // With a map, the places a frame may name are the map's.
/// let map = anyd_regions::RegionMap::example();
/// let doc = anyd::openapi_document(&anyd::ServeConfig::default(), Some(&anyd_regions::RegionIndex::new(&map)));
/// assert_eq!(doc["components"]["schemas"]["City"]["enum"], serde_json::json!(["MIA"]));
/// ```
pub fn openapi_document(config: &ServeConfig, map: Option<&RegionIndex>) -> Value {
    let served = Served::new(config, map);
    let mut paths = serde_json::Map::new();
    for route in mounted_under(config) {
        let item = paths
            .entry(route.documented_path)
            .or_insert_with(|| Value::Object(serde_json::Map::new()));
        item[route.method.openapi_key()] = (route.operation)(&served);
    }
    openapi::document(&served, Value::Object(paths))
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::extract::Request;
    use axum::routing::get;
    use tower::ServiceExt as _;

    /// `route_of` names the route axum's own router matches: a router over the same templates
    /// answers each path with its `MatchedPath`, and the two must agree on every path.
    #[tokio::test]
    async fn route_of_agrees_with_axum_matching() {
        let mut router = Router::new();
        for route in ROUTES {
            router = router.route(
                route.template,
                get(|m: axum::extract::MatchedPath| async move { m.as_str().to_owned() }),
            );
        }
        let router = router.fallback(|| async { "unmatched" });
        let paths = [
            "/",
            "/healthz",
            "/readyz",
            "/metrics",
            "/openapi.json",
            "/v1/region",
            "/v1/regions",
            "/v1/regions/",
            "/v1/regions/lookup",
            "/v1/regions/MIA.geojson",
            "/v1/regions/a/b",
            "/v1/regions//",
            "/v1/region/",
            "/v1/waypoints",
            "/v1/waypoints/batch",
            "/v1/waypoints/upload",
            "/v1/waypoints/batch/",
            "/v1/admin/reload",
            "/assets/app.js",
            "/assets/",
            "/assets/a/b",
            "/assets/%2e%2e",
            "//healthz",
            "/healthz/",
            "/nope",
            "/v1",
        ];
        for path in paths {
            let request = Request::get(path).body(axum::body::Body::empty()).unwrap();
            let response = router.clone().oneshot(request).await.unwrap();
            let body = axum::body::to_bytes(response.into_body(), 1024)
                .await
                .unwrap();
            let axum_says = std::str::from_utf8(&body).unwrap().to_owned();
            let ours = route_of(path, true).map_or("unmatched", |i| ROUTES[i].template);
            assert_eq!(ours, axum_says, "{path}");
        }
        // Without an admin token the reload route is not mounted, so it is unmatched.
        assert_eq!(route_of("/v1/admin/reload", false), None);
    }
}
