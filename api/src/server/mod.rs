//! `anyd serve`: the HTTP service over a region map and a model ensemble.
//!
//! The modules follow a request's path: [`config`] → [`router`] with its middleware (request id,
//! timeout, metrics, logs, [`problem`] documents for every error) → handlers ([`regions`],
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

use std::future::Future;
use std::hash::{BuildHasher, Hasher};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{HeaderName, HeaderValue};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tracing::Instrument as _;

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

/// Builds the service's one router over its state.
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
    let api = api
        .fallback(|| async {
            ApiError::not_found(
                "not-found",
                "No such resource",
                "see /openapi.json for the routes",
            )
        })
        .layer(DefaultBodyLimit::max(config.max_body_bytes))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            |_: Box<dyn std::any::Any + Send>| {
                ApiError::internal("the handler panicked; this is a bug").into_response()
            },
        ))
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .with_state(state.clone());
    if state.config.bench_constant_route {
        // The benchmark's peer: a bare axum route, outside every layer above.
        api.merge(Router::new().route("/bench/constant", get(|| async { "ok" })))
    } else {
        api
    }
}

/// A request id: the client's `x-request-id` when it is short and plain, else a fresh one.
fn request_id(request: &Request) -> String {
    if let Some(given) = request
        .headers()
        .get(REQUEST_ID_HEADER)
        .and_then(|v| v.to_str().ok())
    {
        let plain = |c: char| c.is_ascii_alphanumeric() || "-_.:".contains(c);
        if !given.is_empty() && given.len() <= 64 && given.chars().all(plain) {
            return given.to_string();
        }
    }
    static PREFIX: OnceLock<u32> = OnceLock::new();
    static NEXT: AtomicU64 = AtomicU64::new(1);
    let prefix = PREFIX.get_or_init(|| {
        std::collections::hash_map::RandomState::new()
            .build_hasher()
            .finish() as u32
    });
    format!("{prefix:08x}-{:x}", NEXT.fetch_add(1, Relaxed))
}

/// Request id, timeout, metrics and one log line per request.
async fn observe(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    let started = Instant::now();
    let id = request_id(&request);
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_owned());
    let method = request.method().clone();
    let route_label = route.as_deref().unwrap_or("unmatched");
    // A debug span: handler events carry the request id when debugging, and the common case (info
    // level) pays nothing for it; the one line per request below names the request itself.
    let span = tracing::debug_span!("request", id = %id, method = %method, route = route_label);
    let timeout = Duration::from_secs_f64(state.config.request_timeout_s);
    let mut response = problem::REQUEST_ID
        .scope(id.clone(), async move {
            match tokio::time::timeout(timeout, next.run(request)).await {
                // Inside the request-id scope, so that problems made here name the request.
                Ok(response) => problem::ensure_problem(response),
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
    if let Ok(v) = HeaderValue::from_str(&id) {
        response
            .headers_mut()
            .insert(HeaderName::from_static(REQUEST_ID_HEADER), v);
    }
    let status = response.status();
    let elapsed = started.elapsed();
    state.metrics.observe_request(
        route.as_deref().unwrap_or("unmatched"),
        status.as_u16(),
        elapsed,
    );
    let ms = elapsed.as_secs_f64() * 1e3;
    let code = status.as_u16();
    if status.is_server_error() {
        tracing::warn!(%id, %method, route = route_label, status = code, ms, "answered");
    } else if status.is_client_error() {
        tracing::info!(%id, %method, route = route_label, status = code, ms, "answered");
    } else {
        tracing::debug!(%id, %method, route = route_label, status = code, ms, "answered");
    }
    response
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
    let app = router(state.clone());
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
    let server = spawn(config).await?;
    #[cfg(unix)]
    {
        let state = server.state.clone();
        let mut hangups = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())?;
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

/// Resolves on SIGTERM or Ctrl-C: the shutdown signal of `anyd serve`.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
