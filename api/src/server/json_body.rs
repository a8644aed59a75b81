//! JSON bodies read within limits. [`JsonBody`] takes the bytes (at most `max_body_bytes`, the
//! router's body limit); [`parse_with`] then parses them with a seed that counts and checks as it
//! goes, so that a body is refused as soon as it crosses a limit. Building the whole body into
//! values first and counting afterwards let a 20 MB array of `{}` grow into gigabytes.

use std::cell::RefCell;

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, HeaderMap, StatusCode};
use serde::de::{self, DeserializeSeed};
use serde_json::error::Category;

use super::extract::body_rejection;
use super::problem::ApiError;

/// The raw bytes of a JSON request body (`Content-Type: application/json` or `application/*+json`),
/// within the configured body limit.
#[derive(Debug, Clone)]
pub struct JsonBody(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for JsonBody {
    type Rejection = ApiError;

    async fn from_request(request: Request, state: &S) -> Result<Self, ApiError> {
        if !is_json(request.headers()) {
            return Err(not_json());
        }
        Bytes::from_request(request, state)
            .await
            .map(JsonBody)
            .map_err(|r| body_rejection(r.status(), r.body_text()))
    }
}

/// The 415 of a body that is not declared as JSON.
pub fn not_json() -> ApiError {
    ApiError::new(
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported-media-type",
        "Content-Type must be application/json",
        "Expected request with `Content-Type: application/json`",
    )
}

/// `application/json` or `application/<anything>+json`, parameters allowed.
fn is_json(headers: &HeaderMap) -> bool {
    let Some(value) = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
    else {
        return false;
    };
    let essence = value
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    match essence.split_once('/') {
        Some(("application", sub)) => sub == "json" || sub.ends_with("+json"),
        _ => false,
    }
}

/// Where a seed leaves the problem that made it stop: that problem, not the serde error the seed
/// raised to stop, is the answer.
#[derive(Debug, Default)]
pub struct Stop(RefCell<Option<ApiError>>);

impl Stop {
    /// Records `problem` and returns the error that stops the parser.
    pub fn with<E: de::Error>(&self, problem: ApiError) -> E {
        *self.0.borrow_mut() = Some(problem);
        E::custom("stopped")
    }
}

/// Parses `bytes` with `seed`, which reports its own refusals through `stop`; other errors are
/// the problems of a JSON body that is not JSON (400) or not of the expected shape (422).
pub fn parse_with<'de, T: DeserializeSeed<'de>>(
    bytes: &'de [u8],
    seed: T,
    stop: &Stop,
) -> Result<T::Value, ApiError> {
    let mut parser = serde_json::Deserializer::from_slice(bytes);
    let parsed = seed
        .deserialize(&mut parser)
        .and_then(|value| parser.end().map(|()| value));
    parsed.map_err(|e| stop.0.take().unwrap_or_else(|| json_error(&e)))
}

/// The problem of a body that serde_json could not read, worded as for a typed JSON body.
pub fn json_error(e: &serde_json::Error) -> ApiError {
    match e.classify() {
        Category::Data => ApiError::unprocessable(
            "invalid-body",
            "Request body has missing or wrongly typed fields",
            format!("Failed to deserialize the JSON body into the target type: {e}"),
        ),
        Category::Syntax | Category::Eof | Category::Io => ApiError::bad_request(
            "invalid-json",
            "Request body is not valid JSON",
            format!("Failed to parse the request body as JSON: {e}"),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    /// Counts a sequence's elements and stops at the `max`-th + 1.
    struct Count<'a> {
        max: usize,
        stop: &'a Stop,
    }

    impl<'de> DeserializeSeed<'de> for Count<'_> {
        type Value = usize;
        fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<usize, D::Error> {
            d.deserialize_seq(self)
        }
    }

    impl<'de> de::Visitor<'de> for Count<'_> {
        type Value = usize;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an array")
        }
        fn visit_seq<A: de::SeqAccess<'de>>(self, mut seq: A) -> Result<usize, A::Error> {
            let mut n = 0;
            while seq.next_element::<de::IgnoredAny>()?.is_some() {
                n += 1;
                if n > self.max {
                    return Err(self.stop.with(ApiError::too_large("x", "too many", "")));
                }
            }
            Ok(n)
        }
    }

    #[test]
    fn a_seed_stops_at_its_limit_and_its_problem_is_the_answer() {
        let stop = Stop::default();
        let seed = |stop| Count { max: 3, stop };
        assert_eq!(parse_with(b"[1, {}, []]", seed(&stop), &stop).unwrap(), 3);
        // The fourth element stops it, however much JSON (even broken) follows.
        let e = parse_with(b"[1, 2, 3, 4, 5, oops", seed(&stop), &stop).unwrap_err();
        assert_eq!((e.status.as_u16(), e.title.as_str()), (413, "too many"));
        let e = parse_with(b"[1, 2", seed(&stop), &stop).unwrap_err();
        assert_eq!((e.status.as_u16(), e.kind), (400, "invalid-json"));
        let e = parse_with(b"{\"a\": 1}", seed(&stop), &stop).unwrap_err();
        assert_eq!((e.status.as_u16(), e.kind), (422, "invalid-body"));
        let e = parse_with(b"[] []", seed(&stop), &stop).unwrap_err();
        assert_eq!(e.status.as_u16(), 400, "trailing data: {e:?}");
    }

    #[test]
    fn json_content_types_are_recognised() {
        let with = |v: &'static str| {
            let mut h = HeaderMap::new();
            h.insert(header::CONTENT_TYPE, HeaderValue::from_static(v));
            is_json(&h)
        };
        assert!(with("application/json"));
        assert!(with("Application/JSON; charset=utf-8"));
        assert!(with("application/geo+json"));
        assert!(!with("text/plain"));
        assert!(!with("application/jsonx"));
        assert!(!is_json(&HeaderMap::new()));
    }
}
