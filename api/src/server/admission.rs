//! Admission: what a request must get before the router sees it, so that the memory and work of
//! all requests together stay bounded, not only each one's: a slot among
//! `max_concurrent_requests`, and for a request body, its bytes from the process's
//! `max_buffered_body_bytes` as they arrive. A request that cannot get them is answered 503 with
//! `Retry-After` at once, instead of queueing memory or work without bound.
//!
//! (Connections are bounded where they are accepted, by `max_connections`: see `listener`.)

use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};

use axum::body::{Body, Bytes};
use http_body::{Frame, SizeHint};

use super::config::ServeConfig;
use super::problem::ApiError;

/// The process's limits of concurrent work.
///
/// ```
/// let config = anyd::ServeConfig { max_concurrent_requests: 1, ..Default::default() };
/// let admission = anyd::Admission::new(&config);
/// admission.try_enter().unwrap();
/// assert_eq!(admission.try_enter().unwrap_err().status, 503);
/// admission.leave();
/// assert!(admission.try_enter().is_ok());
/// ```
#[derive(Debug)]
pub struct Admission {
    /// Requests being served. A plain counter, not a semaphore: tokio's semaphore takes a mutex
    /// to give permits back, which the hot route measurably paid for on every request.
    in_flight: AtomicUsize,
    max_requests: usize,
    body_bytes: Arc<BodyBudget>,
}

/// Body bytes being read or held by requests, against a limit.
#[derive(Debug)]
struct BodyBudget {
    limit: usize,
    used: AtomicUsize,
}

impl BodyBudget {
    /// Takes `n` bytes if they fit.
    fn take(&self, n: usize) -> bool {
        self.used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |used| {
                used.checked_add(n).filter(|&total| total <= self.limit)
            })
            .is_ok()
    }

    fn free(&self) -> usize {
        self.limit.saturating_sub(self.used.load(Ordering::Acquire))
    }
}

/// The 503 of a request refused for the server's load.
pub fn overloaded(detail: String) -> ApiError {
    ApiError::unavailable(
        "overloaded",
        "The server is at its limit of concurrent work; retry later",
        detail,
    )
}

impl Admission {
    pub fn new(config: &ServeConfig) -> Self {
        Self {
            in_flight: AtomicUsize::new(0),
            max_requests: config.max_concurrent_requests,
            body_bytes: Arc::new(BodyBudget {
                limit: config.max_buffered_body_bytes,
                used: AtomicUsize::new(0),
            }),
        }
    }

    /// Takes a slot among `max_concurrent_requests`, or answers the 503. Every `Ok` must be
    /// followed by one [`Admission::leave`] when the request is done.
    pub fn try_enter(&self) -> Result<(), ApiError> {
        let before = self.in_flight.fetch_add(1, Ordering::AcqRel);
        if before < self.max_requests {
            return Ok(());
        }
        self.in_flight.fetch_sub(1, Ordering::AcqRel);
        Err(overloaded(format!(
            "{} requests are being served (max_concurrent_requests)",
            self.max_requests
        )))
    }

    /// Gives back the slot of [`Admission::try_enter`].
    pub fn leave(&self) {
        self.in_flight.fetch_sub(1, Ordering::AcqRel);
    }

    /// A request body charged against `max_buffered_body_bytes` as it arrives; `declared` is its
    /// `Content-Length`, if any, refused at once when it cannot fit. The [`BodyCharge`] keeps the
    /// bytes charged until it and the body are both dropped (the handler holds what it read).
    pub fn charge_body(
        &self,
        body: Body,
        declared: Option<u64>,
    ) -> Result<(Body, Arc<BodyCharge>), ApiError> {
        let budget = &self.body_bytes;
        if declared.is_some_and(|n| n > budget.free() as u64) {
            return Err(body_refusal(budget.limit));
        }
        let charge = Arc::new(BodyCharge {
            budget: budget.clone(),
            charged: AtomicUsize::new(0),
            refused: AtomicBool::new(false),
        });
        let body = Body::new(ChargedBody {
            inner: body,
            charge: charge.clone(),
        });
        Ok((body, charge))
    }
}

/// The 503 of a body that did not fit the budget of `limit` bytes.
fn body_refusal(limit: usize) -> ApiError {
    overloaded(format!(
        "the request bodies being read would exceed max_buffered_body_bytes = {limit}"
    ))
}

/// The bytes one request's body has taken from the budget; given back when dropped.
#[derive(Debug)]
pub struct BodyCharge {
    budget: Arc<BodyBudget>,
    charged: AtomicUsize,
    refused: AtomicBool,
}

impl BodyCharge {
    /// Whether the body was cut off because the budget was spent: then the answer is the 503,
    /// whatever the handler made of the cut body.
    pub fn refused(&self) -> bool {
        self.refused.load(Ordering::Acquire)
    }

    /// The 503 to answer when [`BodyCharge::refused`].
    pub fn refusal(&self) -> ApiError {
        body_refusal(self.budget.limit)
    }
}

impl Drop for BodyCharge {
    fn drop(&mut self) {
        let n = *self.charged.get_mut();
        self.budget.used.fetch_sub(n, Ordering::AcqRel);
    }
}

/// Why a charged body stopped.
#[derive(Debug, thiserror::Error)]
#[error("the server's budget of buffered request bytes is spent")]
struct BudgetSpent;

/// A body that takes each data frame's bytes from the budget before passing it on.
struct ChargedBody {
    inner: Body,
    charge: Arc<BodyCharge>,
}

impl http_body::Body for ChargedBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled {
            let n = frame.data_ref().map_or(0, Bytes::len);
            if !self.charge.budget.take(n) {
                self.charge.refused.store(true, Ordering::Release);
                return Poll::Ready(Some(Err(axum::Error::new(BudgetSpent))));
            }
            self.charge.charged.fetch_add(n, Ordering::AcqRel);
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body_util::BodyExt as _;

    fn admission(max_buffered_body_bytes: usize) -> Admission {
        Admission::new(&ServeConfig {
            max_buffered_body_bytes,
            ..Default::default()
        })
    }

    #[tokio::test]
    async fn bodies_take_their_bytes_until_dropped_and_are_cut_when_the_budget_is_spent() {
        let a = admission(10);
        let (body, charge) = a.charge_body(Body::from("123456"), None).unwrap();
        let bytes = body.collect().await.unwrap().to_bytes();
        assert_eq!((bytes.len(), a.body_bytes.free()), (6, 4));
        // Declared too large: refused before a byte is read.
        assert_eq!(
            a.charge_body(Body::empty(), Some(5)).unwrap_err().status,
            503
        );
        // Undeclared: cut at the frame that does not fit, and marked as refused.
        let (body, second) = a.charge_body(Body::from("12345"), None).unwrap();
        assert!(body.collect().await.is_err());
        assert!(second.refused());
        drop(second);
        assert_eq!(a.body_bytes.free(), 4);
        drop(charge);
        assert_eq!(a.body_bytes.free(), 10);
    }
}
