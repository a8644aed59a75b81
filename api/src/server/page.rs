//! The map page at `GET /` and its assets, embedded in the binary: the service needs no files and
//! the browser loads nothing from elsewhere (Leaflet is vendored from npm, see `api/web/`).

use std::sync::Arc;

use axum::extract::State;
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use serde_json::json;

use super::extract::ApiPath;
use super::problem::ApiError;
use super::state::AppState;

const INDEX_HTML: &str = include_str!("../../web/src/index.html");
const APP_JS: &str = include_str!("../../web/src/app.js");
const STYLE_CSS: &str = include_str!("../../web/src/style.css");
const LEAFLET_JS: &str = include_str!("../../web/vendor/leaflet.js");
const LEAFLET_CSS: &str = include_str!("../../web/vendor/leaflet.css");

/// The files under `/assets/`: name, content type, body.
const ASSETS: [(&str, &str, &str); 4] = [
    ("app.js", "text/javascript; charset=utf-8", APP_JS),
    ("style.css", "text/css; charset=utf-8", STYLE_CSS),
    ("leaflet.js", "text/javascript; charset=utf-8", LEAFLET_JS),
    ("leaflet.css", "text/css; charset=utf-8", LEAFLET_CSS),
];
/// The one asset written per request: the page's settings from the configuration.
const CONFIG_JSON: &str = "config.json";

/// Every name under `/assets/`, as the 404 answer and `/openapi.json` list them.
pub(super) fn asset_names() -> impl Iterator<Item = &'static str> {
    ASSETS.iter().map(|(name, _, _)| *name).chain([CONFIG_JSON])
}

/// Only this server and, when configured, the tile server (images) may be contacted by the page.
fn security_headers(response: &mut Response, tile_url: Option<&str>) {
    let tiles = tile_url.and_then(tile_origin).unwrap_or_default();
    let csp = format!(
        "default-src 'self'; img-src 'self' data: {tiles}; style-src 'self' 'unsafe-inline'; script-src 'self'; connect-src 'self'; frame-ancestors 'none'"
    );
    let h = response.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&csp) {
        h.insert(header::CONTENT_SECURITY_POLICY, v);
    }
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
}

/// `https://tile.example/{z}/{x}/{y}.png` → `https://tile.example`.
fn tile_origin(url: &str) -> Option<String> {
    let (scheme, rest) = url.split_once("://")?;
    let host = rest.split('/').next()?;
    // `{s}` subdomain templates become a wildcard.
    let host = host.replace("{s}", "*");
    let ok = |c: char| c.is_ascii_alphanumeric() || "-.:*".contains(c);
    (matches!(scheme, "http" | "https") && !host.is_empty() && host.chars().all(ok))
        .then(|| format!("{scheme}://{host}"))
}

fn asset(content_type: &'static str, body: &'static str, tile_url: Option<&str>) -> Response {
    let mut r = ([(header::CONTENT_TYPE, content_type)], body).into_response();
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    security_headers(&mut r, tile_url);
    r
}

/// `GET /`
pub async fn index(State(state): State<Arc<AppState>>) -> Response {
    asset(
        "text/html; charset=utf-8",
        INDEX_HTML,
        state.config.tile_url.as_deref(),
    )
}

/// `GET /assets/{file}`: a fixed set of names, matched exactly (never a file-system path).
pub async fn assets(
    State(state): State<Arc<AppState>>,
    ApiPath(file): ApiPath<String>,
) -> Result<Response, ApiError> {
    if file == CONFIG_JSON {
        let traces = state
            .loaded()
            .map
            .as_ref()
            .is_ok_and(|m| m.traces.iter().any(|t| !t.is_empty()));
        return Ok(axum::Json(json!({
            "tile_url": state.config.tile_url,
            "tile_attribution": state.config.tile_attribution,
            "traces": traces,
        }))
        .into_response());
    }
    let tile = state.config.tile_url.as_deref();
    match ASSETS.iter().find(|(name, _, _)| *name == file) {
        Some((_, content_type, body)) => Ok(asset(content_type, body, tile)),
        None => Err(ApiError::not_found(
            "not-found",
            "No such asset",
            format!("assets: {}", asset_names().collect::<Vec<_>>().join(", ")),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::tile_origin;

    #[test]
    fn tile_origins_are_reduced_to_scheme_and_host() {
        assert_eq!(
            tile_origin("https://{s}.tile.example/{z}/{x}/{y}.png").as_deref(),
            Some("https://*.tile.example")
        );
        assert_eq!(tile_origin("javascript:alert(1)"), None);
        assert_eq!(tile_origin("https://a b/{z}"), None);
    }
}
