//! HTTP to the API: one GET at a time per permit, request starts spaced to the rate limit, and
//! retries with bounded exponential backoff that honour `Retry-After`. Knows nothing of GPX: the
//! caller's `accept` decides whether a body is usable.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime};

use reqwest::StatusCode;
use tokio::sync::Semaphore;
use tokio::time::Instant;

use super::{FetchConfig, FetchError};

/// The longest `Retry-After` honoured; a longer one is cut to this so a fetch never stalls silently.
pub const MAX_RETRY_AFTER: Duration = Duration::from_secs(15 * 60);

/// The largest response body read: a full page of 5,000 points is about 1 MB of GPX, so anything
/// near this is not a trackpoints page, and memory stays bounded whatever a server sends.
pub const MAX_BODY_BYTES: usize = 32 << 20;

/// How one attempt failed.
pub(super) enum Failure {
    /// Worth another attempt; `retry_after` is the server's `Retry-After`, if any.
    Retry {
        reason: String,
        retry_after: Option<Duration>,
    },
    /// A 4xx other than 429: asking again gets the same answer.
    Refused {
        status: u16,
        message: String,
    },
    Fatal(FetchError),
}

/// Why [`Client::get_retrying`] stopped asking.
pub(super) enum GaveUp {
    /// A 4xx other than 429.
    Refused {
        status: u16,
        message: String,
    },
    /// Every attempt failed in a retryable way; `last` is the last reason.
    RetriesExhausted {
        attempts: u32,
        last: String,
    },
    Fatal(FetchError),
}

/// The HTTP client shared by all workers of one fetch.
pub(super) struct Client {
    http: reqwest::Client,
    base_url: String,
    in_flight: Semaphore,
    limiter: RateLimiter,
    retry: RetryPolicy,
}

impl Client {
    pub(super) fn new(config: &FetchConfig) -> Result<Client, FetchError> {
        let http = crate::http_client()
            .user_agent(config.user_agent.clone())
            .timeout(config.timeout)
            .build()
            .map_err(FetchError::Client)?;
        Ok(Client {
            http,
            base_url: config.base_url.clone(),
            in_flight: Semaphore::new(config.max_in_flight),
            limiter: RateLimiter::new(config.requests_per_second),
            retry: RetryPolicy::of(config),
        })
    }

    /// The API root requests go to.
    pub(super) fn base_url(&self) -> &str {
        &self.base_url
    }

    /// GETs `url` until `accept` takes a body, returning its value and the attempts it took.
    /// Before each retry `on_retry(attempt, delay, reason)` is called and the delay slept; `None`
    /// when `stop` was set during that sleep (the fetch is failing anyway: nobody waits for this
    /// page).
    pub(super) async fn get_retrying<T>(
        &self,
        url: &str,
        mut accept: impl FnMut(Vec<u8>) -> Result<T, Failure>,
        mut on_retry: impl FnMut(u32, Duration, String),
        stop: &AtomicBool,
    ) -> Result<Option<(T, u32)>, GaveUp> {
        let mut attempt = 0u32;
        loop {
            attempt += 1;
            let outcome = {
                let _permit = self.in_flight.acquire().await.expect("semaphore open");
                self.limiter.wait().await;
                request(&self.http, url).await
            };
            let failure = match outcome.and_then(&mut accept) {
                Ok(value) => return Ok(Some((value, attempt))),
                Err(failure) => failure,
            };
            let (reason, retry_after) = match failure {
                Failure::Refused { status, message } => {
                    return Err(GaveUp::Refused { status, message })
                }
                Failure::Fatal(e) => return Err(GaveUp::Fatal(e)),
                Failure::Retry {
                    reason,
                    retry_after,
                } => (reason, retry_after),
            };
            if attempt > self.retry.max_retries {
                return Err(GaveUp::RetriesExhausted {
                    attempts: attempt,
                    last: reason,
                });
            }
            let delay = retry_after
                .unwrap_or_else(|| self.retry.backoff(attempt))
                .min(MAX_RETRY_AFTER);
            tracing::debug!(%url, attempt, ?delay, %reason, "retrying");
            // The server asked for less traffic (429, 5xx): every worker waits, not only this one.
            self.limiter.hold(Instant::now() + delay).await;
            on_retry(attempt, delay, reason);
            tokio::time::sleep(delay).await;
            if stop.load(Ordering::SeqCst) {
                return Ok(None);
            }
        }
    }
}

/// How often and how patiently one page is asked for again.
struct RetryPolicy {
    max_retries: u32,
    backoff_base: Duration,
    backoff_cap: Duration,
}

impl RetryPolicy {
    fn of(config: &FetchConfig) -> RetryPolicy {
        RetryPolicy {
            max_retries: config.max_retries,
            backoff_base: config.backoff_base,
            backoff_cap: config.backoff_cap,
        }
    }

    /// `base × 2^(attempt-1)`, capped. No jitter: with at most a couple of requests in flight
    /// there is no herd to spread, and fixed delays keep runs reproducible.
    fn backoff(&self, attempt: u32) -> Duration {
        let factor = 2u32.saturating_pow(attempt.saturating_sub(1));
        self.backoff_base
            .saturating_mul(factor)
            .min(self.backoff_cap)
    }
}

/// One GET: the body of a 2xx, or how it failed.
async fn request(client: &reqwest::Client, url: &str) -> Result<Vec<u8>, Failure> {
    let response = client.get(url).send().await.map_err(|e| {
        if e.is_builder() {
            Failure::Fatal(FetchError::Config(format!("request URL {url}: {e}")))
        } else {
            Failure::Retry {
                reason: error_chain(&e),
                retry_after: None,
            }
        }
    })?;
    let status = response.status();
    let retry_after = response
        .headers()
        .get(reqwest::header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| parse_retry_after(v, SystemTime::now()));
    let body = match read_body(response).await {
        Ok(body) => Ok(body),
        // Too large is final, whatever the status: another try gets the same body.
        Err(BodyError::TooLarge(declared)) => {
            return Err(Failure::Refused {
                status: status.as_u16(),
                message: match declared {
                    Some(n) => format!(
                        "the response body is {n} bytes, over the {MAX_BODY_BYTES} a page may be"
                    ),
                    None => format!(
                        "the response body is over the {MAX_BODY_BYTES} bytes a page may be"
                    ),
                },
            })
        }
        Err(BodyError::Read(e)) => Err(Failure::Retry {
            reason: format!("HTTP {status}, reading the body: {}", error_chain(&e)),
            retry_after: None,
        }),
    };
    if status.is_success() {
        return body;
    }
    let message = body
        .map(|b| short_message(&b))
        .unwrap_or_else(|_| String::new());
    if status == StatusCode::TOO_MANY_REQUESTS || status.is_server_error() {
        return Err(Failure::Retry {
            reason: format!("HTTP {status}: {message}"),
            retry_after,
        });
    }
    Err(Failure::Refused {
        status: status.as_u16(),
        message,
    })
}

enum BodyError {
    /// Over [`MAX_BODY_BYTES`], with the size the server declared, if it did.
    TooLarge(Option<u64>),
    Read(reqwest::Error),
}

/// The body, read chunk by chunk and abandoned past [`MAX_BODY_BYTES`] (a declared
/// `Content-Length` over it is refused before reading).
async fn read_body(mut response: reqwest::Response) -> Result<Vec<u8>, BodyError> {
    if let Some(n) = response
        .content_length()
        .filter(|&n| n > MAX_BODY_BYTES as u64)
    {
        return Err(BodyError::TooLarge(Some(n)));
    }
    let mut body = Vec::new();
    while let Some(chunk) = response.chunk().await.map_err(BodyError::Read)? {
        if body.len() + chunk.len() > MAX_BODY_BYTES {
            return Err(BodyError::TooLarge(None));
        }
        body.extend_from_slice(&chunk);
    }
    Ok(body)
}

/// The server's error text (OSM sends plain text such as "The maximum bbox size is 0.25…"), on one
/// line and bounded.
fn short_message(body: &[u8]) -> String {
    let text = String::from_utf8_lossy(body);
    let line = text.split_whitespace().collect::<Vec<_>>().join(" ");
    if line.is_empty() {
        return "(empty body)".to_string();
    }
    match line.char_indices().nth(300) {
        Some((cut, _)) => format!("{}…", &line[..cut]),
        None => line,
    }
}

/// reqwest's errors say "error sending request"; the cause (timeout, refused, reset) is below.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// `Retry-After` as delay-seconds or an HTTP date (RFC 9110 §10.2.3); a date in the past is 0.
fn parse_retry_after(value: &str, now: SystemTime) -> Option<Duration> {
    let value = value.trim();
    if let Ok(secs) = value.parse::<u64>() {
        return Some(Duration::from_secs(secs));
    }
    let at = httpdate::parse_http_date(value).ok()?;
    Some(at.duration_since(now).unwrap_or(Duration::ZERO))
}

/// Spaces request starts at least `1 / rate` apart, across all workers.
struct RateLimiter {
    interval: Duration,
    next: tokio::sync::Mutex<Option<Instant>>,
}

impl RateLimiter {
    fn new(requests_per_second: f64) -> Self {
        RateLimiter {
            interval: Duration::from_secs_f64(1.0 / requests_per_second),
            next: tokio::sync::Mutex::new(None),
        }
    }

    async fn wait(&self) {
        let at = {
            let mut next = self.next.lock().await;
            let now = Instant::now();
            let at = next.map_or(now, |n| n.max(now));
            *next = Some(at + self.interval);
            at
        };
        tokio::time::sleep_until(at).await;
    }

    /// No request starts before `until` (a back-off every worker shares).
    async fn hold(&self, until: Instant) {
        let mut next = self.next.lock().await;
        *next = Some(next.map_or(until, |n| n.max(until)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_after_reads_seconds_and_dates() {
        let now = SystemTime::UNIX_EPOCH + Duration::from_secs(1_700_000_000);
        assert_eq!(parse_retry_after("7", now), Some(Duration::from_secs(7)));
        let later = httpdate::fmt_http_date(now + Duration::from_secs(30));
        assert_eq!(
            parse_retry_after(&later, now),
            Some(Duration::from_secs(30))
        );
        let earlier = httpdate::fmt_http_date(now - Duration::from_secs(30));
        assert_eq!(parse_retry_after(&earlier, now), Some(Duration::ZERO));
        assert_eq!(parse_retry_after("soon", now), None);
    }

    #[test]
    fn backoff_doubles_up_to_the_cap() {
        let retry = RetryPolicy::of(&FetchConfig {
            backoff_base: Duration::from_millis(100),
            backoff_cap: Duration::from_millis(500),
            ..FetchConfig::default()
        });
        let delays: Vec<u128> = (1..=5).map(|a| retry.backoff(a).as_millis()).collect();
        assert_eq!(delays, [100, 200, 400, 500, 500]);
        assert_eq!(retry.backoff(1000), Duration::from_millis(500));
    }
}
