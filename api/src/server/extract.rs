//! Extractors that wrap axum's `Json`, `Query` and `Path` so that their rejections (plain text in
//! axum) become [`ApiError`] problem documents with a title naming the input.

use anyd_regions::{valid_lat_lon, LAT_LIMIT, LON_LIMIT};
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::StatusCode;
use serde::de::DeserializeOwned;

use super::problem::ApiError;

/// A JSON request body (`Content-Type: application/json`).
#[derive(Debug, Clone)]
pub struct ApiJson<T>(pub T);

impl<S, T> FromRequest<S> for ApiJson<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        axum::Json::<T>::from_request(req, state)
            .await
            .map(|axum::Json(v)| ApiJson(v))
            .map_err(json_rejection)
    }
}

/// Turns axum's JSON rejection into a problem naming what was wrong with the body.
pub fn json_rejection(rejection: JsonRejection) -> ApiError {
    let detail = rejection.body_text();
    match rejection {
        JsonRejection::JsonDataError(_) => ApiError::unprocessable(
            "invalid-body",
            "Request body has missing or wrongly typed fields",
            detail,
        ),
        JsonRejection::JsonSyntaxError(_) => {
            ApiError::bad_request("invalid-json", "Request body is not valid JSON", detail)
        }
        JsonRejection::MissingJsonContentType(_) => ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
            "Content-Type must be application/json",
            detail,
        ),
        other => body_rejection(other.status(), other.body_text()),
    }
}

/// A rejection while reading the body: too large (413) or cut off (400).
pub fn body_rejection(status: StatusCode, detail: String) -> ApiError {
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large("body-too-large", "Request body too large", detail)
    } else {
        ApiError::new(
            if status.is_client_error() {
                status
            } else {
                StatusCode::BAD_REQUEST
            },
            "unreadable-body",
            "Request body could not be read",
            detail,
        )
    }
}

/// Query-string parameters.
#[derive(Debug, Clone)]
pub struct ApiQuery<T>(pub T);

impl<S, T> FromRequestParts<S> for ApiQuery<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        axum::extract::Query::<T>::from_request_parts(parts, state)
            .await
            .map(|axum::extract::Query(v)| ApiQuery(v))
            .map_err(|e: QueryRejection| {
                ApiError::bad_request("invalid-query", "Invalid query parameters", e.body_text())
            })
    }
}

/// Path parameters.
#[derive(Debug, Clone)]
pub struct ApiPath<T>(pub T);

impl<S, T> FromRequestParts<S> for ApiPath<T>
where
    T: DeserializeOwned + Send,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|axum::extract::Path(v)| ApiPath(v))
            .map_err(|e: PathRejection| {
                ApiError::bad_request("invalid-path", "Invalid path parameter", e.body_text())
            })
    }
}

/// Checks a latitude/longitude pair ([`anyd_regions::valid_lat_lon`]), naming the field that is
/// wrong after `prefix` (e.g. `lat`, or `points[3].lat` with the prefix `points[3].`).
///
/// ```
/// use anyd::check_lat_lon;
/// assert!(check_lat_lon(25.7, -80.2, "").is_ok());
/// let e = check_lat_lon(91.0, 0.0, "").unwrap_err();
/// assert_eq!(e.title, "lat is outside [-90, 90]");
/// assert_eq!(check_lat_lon(f64::NAN, 0.0, "").unwrap_err().title, "lat is not a finite number");
/// assert_eq!(check_lat_lon(0.0, -181.0, "points[3].").unwrap_err().title, "points[3].lon is outside [-180, 180]");
/// ```
pub fn check_lat_lon(lat: f64, lon: f64, prefix: &str) -> Result<(), ApiError> {
    if valid_lat_lon(lat, lon) {
        return Ok(());
    }
    // Name the first wrong one: the latitude, checked with a longitude that is surely valid.
    let (name, value, limit) = if valid_lat_lon(lat, 0.0) {
        ("lon", lon, LON_LIMIT)
    } else {
        ("lat", lat, LAT_LIMIT)
    };
    let title = if value.is_finite() {
        format!("{prefix}{name} is outside [-{limit}, {limit}]")
    } else {
        format!("{prefix}{name} is not a finite number")
    };
    Err(ApiError::bad_request(
        "invalid-coordinate",
        title,
        format!("{prefix}{name} = {value}"),
    ))
}

/// The query of `GET /v1/region`: `lat`, `lon` and an optional `within_m`, all numbers.
///
/// Parsed by hand rather than by [`ApiQuery`] (serde_urlencoded through serde_path_to_error): this
/// is the hot route, and the generic path allocated the name of every key it read. Same rules:
/// `&`-separated `key=value` pairs, `+` and `%XX` decoded, unknown keys ignored, a key given twice
/// refused, numbers as Rust's `f64` parser reads them (so `NaN` parses, and is refused by
/// [`check_lat_lon`]).
///
/// ```
/// use anyd::PointQuery;
/// let q = PointQuery::parse(Some("lat=25.76&lon=-80.19&x=1")).unwrap();
/// assert_eq!((q.lat, q.lon, q.within_m), (25.76, -80.19, None));
/// assert_eq!(PointQuery::parse(Some("lat=1&lon=%2D2&within_m=5e3")).unwrap().within_m, Some(5000.0));
/// let e = PointQuery::parse(Some("lat=abc&lon=1")).unwrap_err();
/// assert_eq!((e.status.as_u16(), e.title.as_str()), (400, "Invalid query parameters"));
/// assert!(e.detail.contains("lat"), "{}", e.detail);
/// assert!(PointQuery::parse(None).unwrap_err().detail.contains("missing field `lat`"));
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointQuery {
    pub lat: f64,
    pub lon: f64,
    pub within_m: Option<f64>,
}

impl PointQuery {
    /// Reads the query string (without the `?`; `None` when the URL has none).
    pub fn parse(query: Option<&str>) -> Result<Self, ApiError> {
        let invalid = |detail: String| {
            ApiError::bad_request(
                "invalid-query",
                "Invalid query parameters",
                format!("Failed to deserialize query string: {detail}"),
            )
        };
        let (mut lat, mut lon, mut within_m) = (None, None, None);
        for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
            let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
            let key = form_decoded(key);
            let slot = match &*key {
                "lat" => &mut lat,
                "lon" => &mut lon,
                "within_m" => &mut within_m,
                _ => continue,
            };
            if slot.is_some() {
                return Err(invalid(format!("duplicate field `{key}`")));
            }
            let number = form_decoded(value)
                .parse::<f64>()
                .map_err(|e| invalid(format!("{key}: {e}")))?;
            *slot = Some(number);
        }
        let lat = lat.ok_or_else(|| invalid("missing field `lat`".into()))?;
        let lon = lon.ok_or_else(|| invalid("missing field `lon`".into()))?;
        Ok(Self { lat, lon, within_m })
    }
}

/// One `application/x-www-form-urlencoded` component decoded: `+` is a space, `%XX` a byte
/// (invalid UTF-8 replaced, as the `form_urlencoded` crate does). Borrowed when there is nothing
/// to decode, the common case.
fn form_decoded(raw: &str) -> std::borrow::Cow<'_, str> {
    if !raw.bytes().any(|b| b == b'+' || b == b'%') {
        return std::borrow::Cow::Borrowed(raw);
    }
    let hex = |b: u8| (b as char).to_digit(16).map(|d| d as u8);
    let bytes = raw.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'+' => out.push(b' '),
            b'%' => match (
                bytes.get(i + 1).and_then(|&b| hex(b)),
                bytes.get(i + 2).and_then(|&b| hex(b)),
            ) {
                (Some(hi), Some(lo)) => {
                    out.push(hi << 4 | lo);
                    i += 2;
                }
                // A `%` without two hex digits stays as it is.
                _ => out.push(b'%'),
            },
            b => out.push(b),
        }
        i += 1;
    }
    std::borrow::Cow::Owned(String::from_utf8_lossy(&out).into_owned())
}

/// At most the first 80 bytes of `s` (cut at a character boundary, `…` when cut): a client's
/// value quoted in an error, never the whole of a huge one.
///
/// ```
/// assert_eq!(anyd::truncate("MIA"), "MIA");
/// assert_eq!(anyd::truncate(&"é".repeat(100)).chars().count(), 41);
/// ```
pub fn truncate(s: &str) -> String {
    const MAX: usize = 80;
    if s.len() <= MAX {
        return s.to_string();
    }
    let mut end = MAX;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &s[..end])
}
