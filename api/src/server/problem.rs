//! [`ApiError`]: the one error type of the service, answered as RFC 9457 `application/problem+json`.
//!
//! Axum's own rejections are plain text, so the extractors in `extract` and a
//! last resort in the request middleware ([`ensure_problem`]) turn every error answer into a problem document.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// The media type of every error answer.
pub const PROBLEM_JSON: &str = "application/problem+json";

tokio::task_local! {
    /// The id of the request being answered, so that problems can name it as `instance`.
    pub(crate) static REQUEST_ID: RequestId;
}

/// A request id held inline: set for every request, so it must cost no allocation.
#[derive(Clone, Copy)]
pub(crate) struct RequestId {
    len: u8,
    bytes: [u8; RequestId::MAX_LEN],
}

impl RequestId {
    /// The longest id accepted from a client.
    pub(crate) const MAX_LEN: usize = 64;

    /// The id when `given` is a plain id (1 to 64 of `[A-Za-z0-9-_.:]`), else `None`.
    pub(crate) fn plain(given: &[u8]) -> Option<Self> {
        let plain = |c: &u8| c.is_ascii_alphanumeric() || b"-_.:".contains(c);
        if given.is_empty() || given.len() > Self::MAX_LEN || !given.iter().all(plain) {
            return None;
        }
        let mut id = Self {
            len: given.len() as u8,
            bytes: [0; Self::MAX_LEN],
        };
        id.bytes[..given.len()].copy_from_slice(given);
        Some(id)
    }

    /// `{prefix:08x}-{n:x}`: a per-process prefix and a counter, in lowercase hex.
    pub(crate) fn fresh(prefix: u32, n: u64) -> Self {
        let mut id = Self {
            len: 0,
            bytes: [0; Self::MAX_LEN],
        };
        id.push_hex(u64::from(prefix), 8);
        id.bytes[id.len as usize] = b'-';
        id.len += 1;
        id.push_hex(n, 1);
        id
    }

    /// Appends `value` in lowercase hex, zero-padded to `min_digits` (at most 16 + 1 + 16 bytes
    /// in all, well within `MAX_LEN`).
    fn push_hex(&mut self, value: u64, min_digits: u32) {
        let digits = (64 - value.leading_zeros()).div_ceil(4).max(min_digits);
        for d in (0..digits).rev() {
            self.bytes[self.len as usize] = b"0123456789abcdef"[(value >> (4 * d)) as usize & 0xf];
            self.len += 1;
        }
    }

    pub(crate) fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len as usize]
    }

    pub(crate) fn as_str(&self) -> &str {
        // Only ever built from ASCII (checked in `plain`, hex digits in `fresh`).
        std::str::from_utf8(self.as_bytes()).unwrap_or("")
    }
}

impl std::fmt::Display for RequestId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An error answer: HTTP status, a stable `type` slug, a title naming what was wrong, and detail.
///
/// ```
/// use anyd::ApiError;
/// let e = ApiError::bad_request("invalid-coordinate", "lat is outside [-90, 90]", "lat = 91");
/// assert_eq!(e.status.as_u16(), 400);
/// assert_eq!(e.problem_type(), "/problems/invalid-coordinate");
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: StatusCode,
    /// Short kebab-case slug; the problem's `type` is `/problems/<kind>`.
    pub kind: &'static str,
    pub title: String,
    pub detail: String,
}

/// The RFC 9457 body.
#[derive(Debug, Serialize)]
struct Problem<'a> {
    #[serde(rename = "type")]
    kind: String,
    title: &'a str,
    status: u16,
    detail: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    instance: Option<String>,
}

impl ApiError {
    pub fn new(
        status: StatusCode,
        kind: &'static str,
        title: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        Self {
            status,
            kind,
            title: title.into(),
            detail: detail.into(),
        }
    }
    pub fn bad_request(
        kind: &'static str,
        title: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        Self::new(StatusCode::BAD_REQUEST, kind, title, detail)
    }
    pub fn unprocessable(
        kind: &'static str,
        title: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, kind, title, detail)
    }
    pub fn not_found(
        kind: &'static str,
        title: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        Self::new(StatusCode::NOT_FOUND, kind, title, detail)
    }
    pub fn too_large(
        kind: &'static str,
        title: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, kind, title, detail)
    }
    pub fn unavailable(
        kind: &'static str,
        title: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, kind, title, detail)
    }
    pub fn internal(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "Internal server error",
            detail,
        )
    }

    /// The problem's `type` URI reference.
    pub fn problem_type(&self) -> String {
        format!("/problems/{}", self.kind)
    }

    /// A generic problem for a bare status code (used when a layer answered without a body).
    pub fn from_status(status: StatusCode) -> Self {
        let (kind, title) = match status {
            StatusCode::NOT_FOUND => ("not-found", "No such resource"),
            StatusCode::METHOD_NOT_ALLOWED => {
                ("method-not-allowed", "Method not allowed on this path")
            }
            StatusCode::PAYLOAD_TOO_LARGE => ("body-too-large", "Request body too large"),
            StatusCode::REQUEST_TIMEOUT => ("timeout", "Request timed out"),
            StatusCode::UNSUPPORTED_MEDIA_TYPE => {
                ("unsupported-media-type", "Unsupported content type")
            }
            s if s.is_server_error() => ("internal", "Internal server error"),
            _ => ("bad-request", "Bad request"),
        };
        Self::new(status, kind, title, status.canonical_reason().unwrap_or(""))
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} {}: {}",
            self.status.as_u16(),
            self.title,
            self.detail
        )
    }
}

impl std::error::Error for ApiError {}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let instance = REQUEST_ID
            .try_with(|id| format!("urn:anyd:request:{}", id.as_str()))
            .ok();
        let body = Problem {
            kind: self.problem_type(),
            title: &self.title,
            status: self.status.as_u16(),
            detail: &self.detail,
            instance,
        };
        let bytes = serde_json::to_vec(&body).unwrap_or_else(|_| b"{}".to_vec());
        let mut response = (self.status, bytes).into_response();
        response
            .headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        response
    }
}

/// Marks an error-status answer that is deliberately not a problem document (`/readyz`'s report).
#[derive(Debug, Clone, Copy)]
pub struct NotAProblem;

/// Last resort: any error answer that is not already a problem document (a 405 from the router, a
/// layer's bare status) becomes one, so clients only ever see one error format.
pub fn ensure_problem(response: Response) -> Response {
    let status = response.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let is_problem = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(PROBLEM_JSON.as_bytes()));
    if is_problem || response.extensions().get::<NotAProblem>().is_some() {
        return response;
    }
    let allow = response.headers().get(header::ALLOW).cloned();
    let mut replaced = ApiError::from_status(status).into_response();
    if let Some(allow) = allow {
        replaced.headers_mut().insert(header::ALLOW, allow);
    }
    replaced
}

#[cfg(test)]
mod tests {
    use super::RequestId;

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
