//! `anyd serve`: the HTTP service over a region map and a model ensemble.
//!
//! The modules follow a request's path: `config` → [`service`] (`middleware`: request id,
//! timeout, metrics, logs, `problem` documents for every error) around the router of the route
//! table (`routes`: every route once, with its handler and its `openapi` operation) → handlers
//! (`regions`, `waypoints` → `batcher` → `models`, `ops`, `page`) over the swappable `state`,
//! which holds the process's limits (`admission`, `pixel_budget`).
//!
//! ```no_run
//! # async fn run() -> Result<(), anyd::ServeError> {
//! let config = anyd::ServeConfig { listen: "127.0.0.1:0".parse().unwrap(), ..Default::default() };
//! let server = anyd::spawn(config).await?;
//! println!("serving on http://{}", server.addr);
//! server.shutdown().await?;
//! # Ok(()) }
//! ```

mod admission;
mod batcher;
mod config;
mod extract;
mod json_body;
mod listener;
mod metrics;
mod middleware;
mod models;
mod openapi;
mod ops;
mod page;
mod pixel_budget;
mod points;
mod problem;
mod regions;
mod routes;
mod state;
mod waypoints;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

pub use admission::{overloaded, Admission, BodyCharge};
pub use batcher::{BatchError, Batcher};
pub use config::{ConfigError, LogFormat, ServeConfig, ServeFlags};
pub use extract::{check_lat_lon, truncate, PointQuery};
pub use json_body::JsonBody;
pub use metrics::{Histogram, Metrics};
pub use middleware::{service, Observe, ObserveFuture, REQUEST_ID_HEADER};
pub use models::Models;
pub use pixel_budget::PixelBudget;
pub use points::{parse_points, MAX_POINT_JSON_BYTES};
pub use problem::ApiError;
pub use regions::MAX_WITHIN_M;
pub use routes::{openapi_document, router, Route, ROUTES};
pub use state::{AppState, Loaded, MapState, ReloadReport};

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
    let metrics = Arc::new(Metrics::new(ROUTES.iter().map(Route::template)));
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
    let app = service(state.clone());
    let served = state.clone();
    let task = tokio::spawn(async move {
        listener::serve_connections(listener, app, &served.config, stopped).await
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
