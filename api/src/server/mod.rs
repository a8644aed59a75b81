//! `anyd serve`: the HTTP service over a region map and a model ensemble.
//!
//! The modules follow a request's path: [`config`] → [`service`], the request middleware (request
//! id, timeout, metrics, logs, [`problem`] documents for every error) around the [`router`] → handlers ([`regions`],
//! [`waypoints`] → [`batcher`] → [`models`], [`ops`], [`page`]) over the swappable
//! [`state`].
//!
//! ```no_run
//! # async fn run() -> Result<(), anyd::server::ServeError> {
//! let config = anyd::server::ServeConfig { listen: "127.0.0.1:0".parse().unwrap(), ..Default::default() };
//! let server = anyd::server::spawn(config).await?;
//! println!("serving on http://{}", server.addr);
//! server.shutdown().await?;
//! # Ok(()) }
//! ```

pub mod batcher;
pub mod config;
pub mod extract;
pub mod metrics;
pub mod models;
pub mod openapi;
pub mod ops;
pub mod page;
pub mod problem;
pub mod regions;
pub mod state;
pub mod waypoints;

use std::convert::Infallible;
use std::future::Future;
use std::hash::{BuildHasher, Hasher};
use std::net::SocketAddr;
use std::panic::AssertUnwindSafe;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, Request};
use axum::http::{HeaderName, HeaderValue, Method};
use axum::response::{IntoResponse, Response};
use axum::routing::future::RouteFuture;
use axum::routing::{get, post};
use axum::{Json, Router};
use tower::Layer as _;
use tracing::Instrument as _;

use problem::{RequestId, REQUEST_ID};

pub use batcher::{BatchError, Batcher};
pub use config::{ConfigArgs, ConfigError, LogFormat, ServeConfig};
pub use extract::check_lat_lon;
pub use metrics::Metrics;
pub use models::Models;
pub use openapi::openapi_document;
pub use problem::ApiError;
pub use state::{AppState, Loaded};

/// The header that carries the request id in and out.
pub const REQUEST_ID_HEADER: &str = "x-request-id";

/// Every route template, as `MatchedPath` spells it (the metrics' `route` label).
pub const ROUTES: &[&str] = &[
    "/",
    "/assets/{file}",
    "/healthz",
    "/readyz",
    "/metrics",
    "/openapi.json",
    "/v1/region",
    "/v1/regions",
    "/v1/regions/lookup",
    "/v1/regions/{file}",
    "/v1/waypoints",
    "/v1/waypoints/batch",
    "/v1/admin/reload",
];

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("invalid configuration: {0}")]
    Config(#[from] ConfigError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("server failed: {0}")]
    Io(#[from] std::io::Error),
    #[error("server task failed: {0}")]
    Task(String),
}

/// The service's routes over its state, without the request middleware: [`service`] wraps this
/// router in it, once, from outside.
pub fn router(state: Arc<AppState>) -> Router {
    let config = &state.config;
    let openapi = Arc::new(openapi_document(config));
    let mut api = Router::new()
        .route("/", get(page::index))
        .route("/assets/{file}", get(page::assets))
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .route(
            "/openapi.json",
            get(move || {
                let doc = openapi.clone();
                async move { Json((*doc).clone()) }
            }),
        )
        .route("/v1/region", get(regions::region))
        .route("/v1/regions", get(regions::regions))
        .route("/v1/regions/lookup", post(regions::lookup_batch))
        .route("/v1/regions/{file}", get(regions::city_geojson))
        .route("/v1/waypoints", post(waypoints::waypoints))
        .route("/v1/waypoints/batch", post(waypoints::waypoints_batch));
    if config.admin_token.is_some() {
        api = api.route("/v1/admin/reload", post(ops::reload));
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

/// The whole HTTP service: [`router`] inside the request middleware ([`Observe`]: request id,
/// timeout, catch-panic, body limit, problem documents, metrics, logs). With
/// `bench_constant_route`, `GET /bench/constant` is answered by a bare axum router outside all of
/// it: the benchmark's peer.
///
/// ```
/// # tokio::runtime::Runtime::new().unwrap().block_on(async {
/// use tower::{Service, ServiceExt};
/// let config = anyd::server::ServeConfig { map: "/nonexistent.json".into(), ..Default::default() };
/// let state = anyd::server::load_state(config).await.unwrap();
/// let mut service = anyd::server::service(state);
/// let request = axum::http::Request::get("/healthz").body(axum::body::Body::empty()).unwrap();
/// let response = service.ready().await.unwrap().call(request).await.unwrap();
/// assert_eq!(response.status(), 200);
/// assert!(response.headers().contains_key("x-request-id"));
/// # });
/// ```
pub fn service(
    state: Arc<AppState>,
) -> Observe<
    impl tower::Service<
            Request,
            Response = Response,
            Error = Infallible,
            Future = RouteFuture<Infallible>,
        > + Clone
        + Send
        + Sync
        + 'static,
> {
    let body_limit = DefaultBodyLimit::max(state.config.max_body_bytes);
    let bench_constant = state
        .config
        .bench_constant_route
        .then(|| Router::new().route("/bench/constant", get(|| async { "ok" })));
    let routes = router(state.clone());
    Observe {
        admin: state.config.admin_token.is_some(),
        timeout: Duration::from_secs_f64(state.config.request_timeout_s),
        with_body: body_limit.layer(routes.clone()),
        without_body: routes,
        bench_constant,
        state,
    }
}

/// The index into [`ROUTES`] of the route that answers `path`, as axum's router matches it
/// (`None`: the fallback answers). The metrics and logs name a request's route from this, so the
/// middleware can wrap the whole router once: inside the router, as a layer, it would wrap (and
/// box) every route separately, and its cost per request was the largest part of `/v1/region`'s.
fn route_of(path: &str, admin: bool) -> Option<usize> {
    // One path segment, as a `{param}` matches: not empty and no `/`.
    let segment = |rest: &str| !rest.is_empty() && !rest.contains('/');
    let template = match path {
        "/"
        | "/healthz"
        | "/readyz"
        | "/metrics"
        | "/openapi.json"
        | "/v1/region"
        | "/v1/regions"
        | "/v1/regions/lookup"
        | "/v1/waypoints"
        | "/v1/waypoints/batch" => path,
        "/v1/admin/reload" if admin => path,
        _ => match (
            path.strip_prefix("/assets/"),
            path.strip_prefix("/v1/regions/"),
        ) {
            (Some(file), _) if segment(file) => "/assets/{file}",
            (_, Some(file)) if segment(file) => "/v1/regions/{file}",
            _ => return None,
        },
    };
    ROUTES.iter().position(|r| *r == template)
}

/// The request middleware, one hand-written service around the whole router: request id,
/// timeout, catch-panic, problem documents for every error answer, metrics and one log line per
/// request. One service instead of a stack of layers: every boxed layer costs allocations and
/// dynamic calls per request, which on `/v1/region` outweighed the handler.
#[derive(Clone)]
pub struct Observe<S> {
    state: Arc<AppState>,
    /// The router with the configured body limit, for requests that can have a body.
    with_body: S,
    /// The same router for GET and HEAD, whose handlers read no body: the limit is an entry in
    /// the request's extensions, which costs a map allocation per request on the hot route.
    without_body: Router,
    bench_constant: Option<Router>,
    admin: bool,
    timeout: Duration,
}

impl<S> tower::Service<Request> for Observe<S>
where
    // The router's own future: the body limit only adds an extension on the way in.
    S: tower::Service<
        Request,
        Response = Response,
        Error = Infallible,
        Future = RouteFuture<Infallible>,
    >,
{
    type Response = Response;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Response, Infallible>> + Send>>;

    fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        // The router is always ready.
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: Request) -> Self::Future {
        if let Some(bench) = &mut self.bench_constant {
            if request.uri().path() == "/bench/constant" {
                let answer = bench.call(request);
                return Box::pin(answer);
            }
        }
        let started = Instant::now();
        let given = request.headers().get(REQUEST_ID_HEADER);
        let (id, id_header) = match given.and_then(|v| RequestId::plain(v.as_bytes())) {
            // The client's own header value, shared, not copied.
            Some(id) => (id, given.cloned()),
            None => (fresh_request_id(), None),
        };
        let route = route_of(request.uri().path(), self.admin);
        let route_label = route.map_or("unmatched", |i| ROUTES[i]);
        let method = request.method().clone();
        // Inside the request-id scope and caught: the router may run a handler's first steps here.
        let bodiless = matches!(method, Method::GET | Method::HEAD);
        let answer = REQUEST_ID.sync_scope(id, || {
            std::panic::catch_unwind(AssertUnwindSafe(|| {
                if bodiless {
                    self.without_body.call(request)
                } else {
                    self.with_body.call(request)
                }
            }))
        });
        let state = self.state.clone();
        let timeout = self.timeout;
        Box::pin(async move {
            // A debug span: handler events carry the request id when debugging, and the common
            // case (info level) pays nothing for it; the one line per request below names the
            // request itself.
            let span =
                tracing::debug_span!("request", id = %id, method = %method, route = route_label);
            let mut response = REQUEST_ID
                .scope(id, async move {
                    let answered = match answer {
                        Ok(answer) => within(timeout, caught(answer)).await,
                        Err(_) => Ok(Err(())),
                    };
                    // Inside the request-id scope, so that problems made here name the request.
                    match answered {
                        Ok(Ok(Ok(response))) => problem::ensure_problem(response),
                        Ok(Ok(Err(never))) => match never {},
                        Ok(Err(())) => ApiError::internal("the handler panicked; this is a bug")
                            .into_response(),
                        Err(_) => ApiError::unavailable(
                            "timeout",
                            "Request timed out",
                            format!(
                                "no answer within request_timeout_s = {}",
                                timeout.as_secs_f64()
                            ),
                        )
                        .into_response(),
                    }
                })
                .instrument(span)
                .await;
            let id_value = id_header.or_else(|| HeaderValue::from_bytes(id.as_bytes()).ok());
            if let Some(v) = id_value {
                response.headers_mut().insert(REQUEST_ID_NAME, v);
            }
            let status = response.status();
            let elapsed = started.elapsed();
            state.metrics.observe_route(route, status.as_u16(), elapsed);
            let code = status.as_u16();
            if status.is_server_error() {
                let ms = elapsed.as_secs_f64() * 1e3;
                tracing::warn!(%id, %method, route = route_label, status = code, ms, "answered");
            } else if status.is_client_error() {
                let ms = elapsed.as_secs_f64() * 1e3;
                tracing::info!(%id, %method, route = route_label, status = code, ms, "answered");
            } else {
                tracing::debug!(%id, %method, route = route_label, status = code, ms = elapsed.as_secs_f64() * 1e3, "answered");
            }
            Ok(response)
        })
    }
}

/// `x-request-id` as a header name, made once.
const REQUEST_ID_NAME: HeaderName = HeaderName::from_static(REQUEST_ID_HEADER);

/// A fresh request id: a random per-process prefix and a counter.
fn fresh_request_id() -> RequestId {
    static PREFIX: OnceLock<u32> = OnceLock::new();
    static NEXT: AtomicU64 = AtomicU64::new(1);
    let prefix = PREFIX.get_or_init(|| {
        std::collections::hash_map::RandomState::new()
            .build_hasher()
            .finish() as u32
    });
    RequestId::fresh(*prefix, NEXT.fetch_add(1, Relaxed))
}

/// `tokio::time::timeout`, with the timer armed only when the first poll is not already the
/// answer: most answers (every `/v1/region` one) are ready at once, and a timer costs a clock
/// read, a handle to the runtime and the timer wheel's lock to set and clear.
async fn within<F: Future>(
    limit: Duration,
    future: F,
) -> Result<F::Output, tokio::time::error::Elapsed> {
    let mut future = std::pin::pin!(future);
    match std::future::poll_fn(|cx| Poll::Ready(future.as_mut().poll(cx))).await {
        Poll::Ready(output) => Ok(output),
        Poll::Pending => tokio::time::timeout(limit, future).await,
    }
}

/// Polls `future`, turning a panic in it into `Err(())`.
async fn caught<F: Future>(future: F) -> Result<F::Output, ()> {
    let mut future = std::pin::pin!(future);
    std::future::poll_fn(move |cx| {
        match std::panic::catch_unwind(AssertUnwindSafe(|| future.as_mut().poll(cx))) {
            Ok(Poll::Ready(output)) => Poll::Ready(Ok(output)),
            Ok(Poll::Pending) => Poll::Pending,
            Err(_) => Poll::Ready(Err(())),
        }
    })
    .await
}

/// A server running on a background task.
pub struct RunningServer {
    /// The bound address (the real port when `listen` had port 0).
    pub addr: SocketAddr,
    pub state: Arc<AppState>,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl RunningServer {
    /// Stops accepting, lets in-flight requests finish, and waits for the server to end.
    pub async fn shutdown(self) -> Result<(), ServeError> {
        let _ = self.stop.send(());
        self.task
            .await
            .map_err(|e| ServeError::Task(e.to_string()))?
            .map_err(ServeError::Io)
    }
}

/// Loads map and models (blocking work, off the async workers) into a fresh state.
pub async fn load_state(config: ServeConfig) -> Result<Arc<AppState>, ServeError> {
    config.validate()?;
    let metrics = Arc::new(Metrics::new(ROUTES.iter().copied()));
    tokio::task::spawn_blocking(move || Arc::new(AppState::load(config, metrics)))
        .await
        .map_err(|e| ServeError::Task(e.to_string()))
}

/// Loads, binds `config.listen` and serves on a background task until [`RunningServer::shutdown`].
/// For tests and `anyd demo`: `listen = 127.0.0.1:0` picks a free port, see [`RunningServer::addr`].
pub async fn spawn(config: ServeConfig) -> Result<RunningServer, ServeError> {
    let state = load_state(config).await?;
    spawn_with_state(state).await
}

/// As [`spawn`], over an already loaded state.
pub async fn spawn_with_state(state: Arc<AppState>) -> Result<RunningServer, ServeError> {
    let addr = state.config.listen;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| ServeError::Bind { addr, source })?;
    let addr = listener.local_addr()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let app = axum::ServiceExt::<Request>::into_make_service(service(state.clone()));
    let task = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async move {
                let _ = stopped.await;
            })
            .await
    });
    tracing::info!(%addr, "anyd serving");
    Ok(RunningServer {
        addr,
        state,
        stop,
        task,
    })
}

/// Serves until `shutdown` resolves (then in-flight requests finish); reloads map and models on
/// SIGHUP. This is `anyd serve`.
pub async fn serve<F>(config: ServeConfig, shutdown: F) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send + 'static,
{
    // The SIGHUP handler goes in before the server binds and logs its address: a hangup sent as
    // soon as the server answers must reload it, not kill it (SIGHUP's default action).
    #[cfg(unix)]
    let mut hangups = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())?;
    let server = spawn(config).await?;
    #[cfg(unix)]
    {
        let state = server.state.clone();
        tokio::spawn(async move {
            while hangups.recv().await.is_some() {
                tracing::info!("SIGHUP: reloading map and models");
                let _ = state.reload().await;
            }
        });
    }
    shutdown.await;
    tracing::info!("shutting down: finishing in-flight requests");
    server.shutdown().await
}

/// Resolves on SIGTERM or Ctrl-C (SIGINT): the shutdown signal of `anyd serve`.
///
/// The handlers are installed by this call, not when the future is first polled, so a signal
/// that arrives while the server is still loading asks for a clean shutdown once it is up rather
/// than killing the process unannounced. Call it inside a Tokio runtime.
pub fn shutdown_signal() -> impl Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let streams = signal(SignalKind::terminate()).and_then(|term| {
            let interrupt = signal(SignalKind::interrupt())?;
            Ok((term, interrupt))
        });
        async move {
            match streams {
                Ok((mut term, mut interrupt)) => {
                    tokio::select! {
                        _ = term.recv() => {},
                        _ = interrupt.recv() => {},
                    }
                }
                // No signal handling to be had: Ctrl-C as tokio offers it, or never.
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
        }
    }
    #[cfg(not(unix))]
    async {
        let _ = tokio::signal::ctrl_c().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tower::ServiceExt as _;

    /// `route_of` names the route axum's own router matches: a router over the same templates
    /// answers each path with its `MatchedPath`, and the two must agree on every path.
    #[tokio::test]
    async fn route_of_agrees_with_axum_matching() {
        let mut router = Router::new();
        for template in ROUTES {
            router = router.route(
                template,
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
            let ours = route_of(path, true).map_or("unmatched", |i| ROUTES[i]);
            assert_eq!(ours, axum_says, "{path}");
        }
        // Without an admin token the reload route is not mounted, so it is unmatched.
        assert_eq!(route_of("/v1/admin/reload", false), None);
    }

    #[test]
    fn fresh_request_ids_are_prefix_dash_counter() {
        let id = RequestId::fresh(0xab, 0x1f);
        assert_eq!(id.as_str(), "000000ab-1f");
        assert_eq!(RequestId::fresh(u32::MAX, 0).as_str(), "ffffffff-0");
        assert_eq!(
            RequestId::fresh(1, u64::MAX).as_str(),
            "00000001-ffffffffffffffff"
        );
        assert!(RequestId::plain(b"abc-123").is_some());
        assert!(RequestId::plain(b"a b").is_none());
        assert!(RequestId::plain(&[b'a'; 65]).is_none());
        assert!(RequestId::plain(b"").is_none());
    }
}
