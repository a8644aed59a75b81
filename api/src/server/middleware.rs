//! The request middleware: [`Observe`], one hand-written service around the whole router (request
//! id, timeout, catch-panic, body limit, problem documents, metrics, one log line per request),
//! and [`service`], the router of the route table inside it.

use std::convert::Infallible;
use std::future::Future;
use std::hash::{BuildHasher, Hasher};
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
use axum::routing::get;
use axum::Router;
use tower::Layer as _;
use tracing::Instrument as _;

use super::admission::BodyCharge;
use super::problem::{self, ApiError, RequestId, REQUEST_ID};
use super::routes::{route_of, router, ROUTES};
use super::state::AppState;

/// The header that carries the request id in and out.
pub const REQUEST_ID_HEADER: &str = "x-request-id";

/// The whole HTTP service: [`router`] inside the request middleware ([`Observe`]: request id,
/// timeout, catch-panic, body limit, problem documents, metrics, logs). With
/// `bench_constant_route`, `GET /bench/constant` is answered by a bare axum router outside all of
/// it: the benchmark's peer.
///
/// ```
/// # tokio::runtime::Runtime::new().unwrap().block_on(async {
/// use tower::{Service, ServiceExt};
/// let config = anyd::ServeConfig { map: "/nonexistent.json".into(), ..Default::default() };
/// let state = anyd::load_state(config).await.unwrap();
/// let mut service = anyd::service(state);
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
    type Future = ObserveFuture;

    fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        // The router is always ready.
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: Request) -> Self::Future {
        if let Some(bench) = &mut self.bench_constant {
            if request.uri().path() == "/bench/constant" {
                let answer = bench.call(request);
                return ObserveFuture(Pending(Box::pin(answer)));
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
        let route_label = route.map_or("unmatched", |i| ROUTES[i].template());
        let method = request.method().clone();
        let bodiless = matches!(method, Method::GET | Method::HEAD);
        // The probes, which must answer under load, take no slot.
        let probe = route.is_some_and(|i| ROUTES[i].is_probe());
        let entered = if probe {
            Ok(())
        } else {
            self.state.admission.try_enter()
        };
        let state = InFlight {
            counted: !probe && entered.is_ok(),
            state: self.state.clone(),
        };
        let done = Done {
            started,
            id,
            id_header,
            route,
            route_label,
            method,
        };
        let answer = match entered.and_then(|()| self.admit_body(request, bodiless)) {
            Ok((request, admitted)) => {
                if let Some(now) = route.and_then(|i| ROUTES[i].answer_now(&done.method)) {
                    // Answered here and now: no router, no handler future, no box. The same
                    // scope, span and catch as a routed answer; nothing to time out.
                    let span = done.span();
                    let response = span.in_scope(|| {
                        REQUEST_ID.sync_scope(id, || {
                            match std::panic::catch_unwind(AssertUnwindSafe(|| {
                                now(&self.state, &request)
                            })) {
                                Ok(response) => problem::ensure_problem(response),
                                Err(_) => panicked(),
                            }
                        })
                    });
                    drop((request, admitted));
                    let response = done.finish(&state, response, false);
                    drop(state); // the slot is given back once the request is answered
                    return ObserveFuture(Ready(Some(response)));
                }
                // Inside the request-id scope and caught: the router may run a handler's first
                // steps here.
                let routed = REQUEST_ID.sync_scope(id, || {
                    std::panic::catch_unwind(AssertUnwindSafe(|| {
                        if bodiless {
                            self.without_body.call(request)
                        } else {
                            self.with_body.call(request)
                        }
                    }))
                });
                Answer::Routed(routed, admitted)
            }
            Err(refused) => {
                self.state.metrics.overloaded.fetch_add(1, Relaxed);
                Answer::Refused(refused)
            }
        };
        let timeout = self.timeout;
        ObserveFuture(Pending(Box::pin(async move {
            let span = done.span();
            let (response, body_refused) = REQUEST_ID
                .scope(id, async move {
                    let (answered, admitted) = match answer {
                        Answer::Routed(Ok(answer), admitted) => {
                            (within(timeout, caught(answer)).await, admitted)
                        }
                        Answer::Routed(Err(_), admitted) => (Ok(Err(())), admitted),
                        Answer::Refused(refused) => return (overloaded_response(refused), false),
                    };
                    // The body was cut because the server's body budget was spent: whatever
                    // the handler made of that, the answer is the 503.
                    if let Some(refused) = admitted.body_refusal() {
                        return (overloaded_response(refused), true);
                    }
                    // Inside the request-id scope, so that problems made here name the request.
                    let response = match answered {
                        Ok(Ok(Ok(response))) => problem::ensure_problem(response),
                        Ok(Ok(Err(never))) => match never {},
                        Ok(Err(())) => panicked(),
                        Err(_) => ApiError::unavailable(
                            "timeout",
                            "Request timed out",
                            format!(
                                "no answer within request_timeout_s = {}",
                                timeout.as_secs_f64()
                            ),
                        )
                        .into_response(),
                    };
                    (response, false)
                })
                .instrument(span)
                .await;
            Ok(done.finish(&state, response, body_refused))
        })))
    }
}

/// The future of [`Observe`]: an answer made at once (a route
/// [`answered_at_once`](super::routes::Route::answered_at_once)), or one still being made.
pub struct ObserveFuture(ObserveState);

enum ObserveState {
    Ready(Option<Response>),
    Pending(Pin<Box<dyn Future<Output = Result<Response, Infallible>> + Send>>),
}
use ObserveState::{Pending, Ready};

impl Future for ObserveFuture {
    type Output = Result<Response, Infallible>;

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        match &mut self.0 {
            Ready(response) => Poll::Ready(Ok(response
                .take()
                .expect("ObserveFuture polled after it completed"))),
            Pending(future) => future.as_mut().poll(cx),
        }
    }
}

/// What the middleware does with every answer, however it was made: the request id on it, the
/// metrics, the log line.
struct Done {
    started: Instant,
    id: RequestId,
    /// The client's own `x-request-id`, when it was a plain one (echoed as it came).
    id_header: Option<HeaderValue>,
    route: Option<usize>,
    route_label: &'static str,
    method: Method,
}

impl Done {
    /// A debug span: handler events carry the request id when debugging, and the common case
    /// (info level) pays nothing for it; the one line per request ([`Done::finish`]) names the
    /// request itself.
    fn span(&self) -> tracing::Span {
        tracing::debug_span!("request", id = %self.id, method = %self.method, route = self.route_label)
    }

    fn finish(self, state: &AppState, mut response: Response, body_refused: bool) -> Response {
        let (id, method, route_label) = (self.id, &self.method, self.route_label);
        if body_refused {
            state.metrics.overloaded.fetch_add(1, Relaxed);
        }
        let id_value = self
            .id_header
            .or_else(|| HeaderValue::from_bytes(id.as_bytes()).ok());
        if let Some(v) = id_value {
            response.headers_mut().insert(REQUEST_ID_NAME, v);
        }
        let status = response.status();
        let elapsed = self.started.elapsed();
        state
            .metrics
            .observe_route(self.route, status.as_u16(), elapsed);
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
        response
    }
}

/// The 500 of a handler that panicked.
fn panicked() -> Response {
    ApiError::internal("the handler panicked; this is a bug").into_response()
}

/// The request's state, holding its slot among the concurrent requests (unless it is a probe)
/// until the request is answered or dropped.
struct InFlight {
    state: Arc<AppState>,
    counted: bool,
}

impl std::ops::Deref for InFlight {
    type Target = AppState;
    fn deref(&self) -> &AppState {
        &self.state
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        if self.counted {
            self.state.admission.leave();
        }
    }
}

/// What a request's body holds while it is served: the bytes it took from the body budget.
struct Admitted {
    body: Option<Arc<BodyCharge>>,
}

impl Admitted {
    /// The 503 of a body cut because the body budget was spent.
    fn body_refusal(&self) -> Option<ApiError> {
        self.body
            .as_ref()
            .filter(|c| c.refused())
            .map(|c| c.refusal())
    }
}

/// A request routed (the router's future, or its panic) or refused before routing.
enum Answer<F> {
    Routed(std::thread::Result<F>, Admitted),
    Refused(ApiError),
}

impl<S> Observe<S> {
    /// Charges a request that can have a body against `max_buffered_body_bytes`
    /// ([`super::admission`]).
    fn admit_body(
        &self,
        request: Request,
        bodiless: bool,
    ) -> Result<(Request, Admitted), ApiError> {
        if bodiless {
            return Ok((request, Admitted { body: None }));
        }
        let declared = request
            .headers()
            .get(axum::http::header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse::<u64>().ok());
        let (parts, body) = request.into_parts();
        let (body, charge) = self.state.admission.charge_body(body, declared)?;
        let admitted = Admitted { body: Some(charge) };
        Ok((Request::from_parts(parts, body), admitted))
    }
}

/// The 503 of a refused request, telling the client when to try again.
fn overloaded_response(refused: ApiError) -> Response {
    let mut response = refused.into_response();
    response.headers_mut().insert(
        axum::http::header::RETRY_AFTER,
        HeaderValue::from_static("1"),
    );
    response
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

#[cfg(test)]
mod tests {
    use axum::body::Body;
    use axum::http::header::CONTENT_TYPE;
    use tower::{Service as _, ServiceExt as _};

    use super::*;
    use crate::ServeConfig;

    async fn parts(response: Response) -> (u16, Option<HeaderValue>, Vec<u8>) {
        let status = response.status().as_u16();
        let content_type = response.headers().get(CONTENT_TYPE).cloned();
        let body = axum::body::to_bytes(response.into_body(), usize::MAX)
            .await
            .unwrap();
        (status, content_type, body.to_vec())
    }

    /// A route answered at once by the middleware gives the router's own answer, byte for byte,
    /// for answers, bad queries, points outside the map and a server without a map.
    #[tokio::test]
    async fn answers_at_once_are_the_routers_answers() {
        let region = route_of("/v1/region", false).unwrap();
        assert!(ROUTES[region].answer_now(&Method::GET).is_some());
        assert!(ROUTES[region].answer_now(&Method::HEAD).is_none());
        let map = anyd_io::default_data_dir().join("regions.json");
        let mut statuses = std::collections::BTreeSet::new();
        for map in [map, "/nonexistent.json".into()] {
            let config = ServeConfig {
                map,
                ..Default::default()
            };
            let state = crate::load_state(config).await.unwrap();
            let mut service = service(state.clone());
            let routed = router(state);
            for query in [
                "lat=25.7617&lon=-80.1918",
                "lon=-80.1918&lat=25.7617&within_m=5000&x=1",
                "lat=%32%35.7617&lon=-80.1918",
                "lat=0&lon=0",
                "lat=0&lon=0&within_m=1e3",
                "lat=91&lon=0",
                "lat=NaN&lon=1",
                "lat=25.76&lon=-80.19&within_m=-1",
                "lat=1",
                "",
                "lat=1&lat=2&lon=3",
            ] {
                let uri = format!("/v1/region?{query}");
                let request = || {
                    Request::get(&uri)
                        .header(REQUEST_ID_HEADER, "same-id")
                        .body(Body::empty())
                        .unwrap()
                };
                let at_once = service
                    .ready()
                    .await
                    .unwrap()
                    .call(request())
                    .await
                    .unwrap();
                assert_eq!(at_once.headers()[REQUEST_ID_HEADER], "same-id");
                let id = RequestId::plain(b"same-id").unwrap();
                let by_router = REQUEST_ID
                    .scope(id, async {
                        problem::ensure_problem(routed.clone().oneshot(request()).await.unwrap())
                    })
                    .await;
                let (at_once, by_router) = (parts(at_once).await, parts(by_router).await);
                assert_eq!(at_once, by_router, "{uri}");
                statuses.insert(at_once.0);
            }
        }
        // Every kind of answer was compared.
        assert_eq!(
            statuses.into_iter().collect::<Vec<_>>(),
            [200, 400, 404, 503]
        );
    }
}
