//! Accepting connections within limits: at most `max_connections` open at once (the next ones
//! wait in the kernel's backlog until one closes), each served by hyper with a timer, so that a
//! client that has not sent a whole request head within `header_read_timeout_s`, whether on a
//! new connection or between the requests of a kept-alive one, is disconnected: half-sent heads
//! and silent connections cannot hold the server's connections forever (slowloris). A slow body
//! is bounded by the request's own timeout (`request_timeout_s`, in the middleware).

use std::convert::Infallible;
use std::pin::pin;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use axum::response::Response;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::net::TcpListener;
use tokio::sync::{oneshot, watch, Semaphore};

use super::config::ServeConfig;

/// Serves `service` on `listener` until `stop` fires, then stops accepting, lets every open
/// connection finish its request in flight (idle ones close at once) and returns.
pub(super) async fn serve_connections<S, F>(
    listener: TcpListener,
    service: S,
    config: &ServeConfig,
    stop: oneshot::Receiver<()>,
) -> std::io::Result<()>
where
    S: tower::Service<Request, Response = Response, Error = Infallible, Future = F>
        + Clone
        + Send
        + 'static,
    F: std::future::Future<Output = Result<Response, Infallible>> + Send + 'static,
{
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(Duration::from_secs_f64(config.header_read_timeout_s));
    let open = Arc::new(Semaphore::new(config.max_connections));
    // Each connection holds a receiver; the sender's `closed()` is every connection gone.
    let (closing, closing_rx) = watch::channel(false);
    let mut stop = pin!(stop);
    loop {
        let slot = tokio::select! {
            _ = &mut stop => break,
            slot = open.clone().acquire_owned() => slot.expect("the connection semaphore is never closed"),
        };
        let stream = tokio::select! {
            _ = &mut stop => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    accept_failed(e).await;
                    continue;
                }
            },
        };
        // Answers are small and latency matters more than packet count.
        let _ = stream.set_nodelay(true);
        let service = service.clone();
        let serve = hyper::service::service_fn(move |request: hyper::Request<Incoming>| {
            // `Observe` is always ready (see its `poll_ready`), so it is called directly.
            let mut service = service.clone();
            service.call(request.map(Body::new))
        });
        let connection = http.serve_connection(TokioIo::new(stream), serve);
        let mut closing_rx = closing_rx.clone();
        tokio::spawn(async move {
            let mut connection = pin!(connection);
            tokio::select! {
                // Ends, or fails (a timed-out head, a reset): either way the connection is gone.
                _ = connection.as_mut() => {}
                _ = closing_rx.changed() => {
                    connection.as_mut().graceful_shutdown();
                    let _ = connection.await;
                }
            }
            drop(slot);
        });
    }
    drop(listener);
    let _ = closing.send(true);
    drop(closing_rx);
    closing.closed().await;
    Ok(())
}

/// An accept that failed: a connection reset before it was accepted is the client's affair; out
/// of file descriptors (or another error of the listener) is logged and waited out briefly
/// instead of spinning.
async fn accept_failed(e: std::io::Error) {
    use std::io::ErrorKind::*;
    if matches!(
        e.kind(),
        ConnectionRefused | ConnectionAborted | ConnectionReset
    ) {
        return;
    }
    tracing::error!(error = %e, "accepting a connection failed; retrying in 100 ms");
    tokio::time::sleep(Duration::from_millis(100)).await;
}
