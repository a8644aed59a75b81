//! Operations routes: liveness, readiness, metrics, and the token-protected reload.

use std::sync::Arc;
use std::time::UNIX_EPOCH;

use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

use super::problem::{ApiError, NotAProblem};
use super::state::AppState;

/// `GET /healthz`: the process answers.
pub async fn healthz() -> Json<serde_json::Value> {
    Json(json!({ "status": "ok" }))
}

/// `GET /readyz`: 200 when map and models are loaded; otherwise 503 saying what is missing.
pub async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    let loaded = state.loaded();
    let map = match &loaded.map {
        Ok(m) => {
            json!({ "loaded": true, "version": m.map().content_hash, "cities": m.map().cities.len(), "regions": m.map().vocabulary.len() })
        }
        Err(e) => json!({ "loaded": false, "error": e }),
    };
    let models = match &loaded.models {
        Ok(m) => json!({ "loaded": true, "members": m.info.members }),
        Err(e) => json!({ "loaded": false, "error": e }),
    };
    let ready = loaded.map.is_ok() && loaded.models.is_ok();
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    let since = loaded
        .loaded_at
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    // Not a problem document on purpose: readiness is a status report, read by probes and people.
    let mut response = (
        status,
        Json(json!({
            "ready": ready,
            "generation": loaded.generation,
            "loaded_at_unix_s": since,
            "map": map,
            "models": models,
        })),
    )
        .into_response();
    response.extensions_mut().insert(NotAProblem);
    response
}

/// `GET /metrics`: Prometheus text format.
pub async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.metrics.render(),
    )
        .into_response()
}

/// Compares in time independent of where the strings differ, so the token cannot be guessed
/// byte by byte from response times.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for (i, x) in a.iter().enumerate() {
        diff |= usize::from(x ^ b.get(i % b.len().max(1)).copied().unwrap_or(0));
    }
    diff == 0
}

/// Checks `Authorization: Bearer <admin_token>`.
pub fn authorize(state: &AppState, headers: &HeaderMap) -> Result<(), ApiError> {
    let unauthorized = |detail: &str| {
        ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "Admin routes need the configured bearer token",
            detail,
        )
    };
    let Some(token) = state.config.admin_token.as_deref() else {
        // The route is not mounted without a token; this is belt and braces.
        return Err(ApiError::not_found(
            "not-found",
            "No such resource",
            "admin routes are off",
        ));
    };
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .ok_or_else(|| unauthorized("send Authorization: Bearer <token>"))?;
    if !same_secret(given.trim().as_bytes(), token.as_bytes()) {
        return Err(unauthorized("the token does not match"));
    }
    Ok(())
}

/// `POST /v1/admin/reload`: loads the configured map and models again, atomically.
pub async fn reload(State(state): State<Arc<AppState>>, headers: HeaderMap) -> Response {
    if let Err(e) = authorize(&state, &headers) {
        let mut r = e.into_response();
        if r.status() == StatusCode::UNAUTHORIZED {
            r.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        return r;
    }
    match state.reload().await {
        Ok(report) => Json(report).into_response(),
        Err(e) => ApiError::new(
            StatusCode::CONFLICT,
            "reload-refused",
            "Reload refused; the previous map and models keep serving",
            e,
        )
        .into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::same_secret;

    #[test]
    fn secrets_compare_exactly() {
        assert!(same_secret(b"s3cret", b"s3cret"));
        assert!(!same_secret(b"s3cret", b"s3cre"));
        assert!(!same_secret(b"s3cre", b"s3cret"));
        assert!(!same_secret(b"", b"x"));
        assert!(!same_secret(b"s3creT", b"s3cret"));
    }
}
