//! Extractors that wrap axum's `Json`, `Query` and `Path` so that their rejections (plain text in
//! axum) become [`ApiError`] problem documents with a title naming the input.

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

/// Checks a latitude/longitude pair, naming the field (`what`, e.g. `lat` or `points[3].lat`).
///
/// ```
/// use anyd::server::check_lat_lon;
/// assert!(check_lat_lon(25.7, -80.2, "").is_ok());
/// let e = check_lat_lon(91.0, 0.0, "").unwrap_err();
/// assert_eq!(e.title, "lat is outside [-90, 90]");
/// assert_eq!(check_lat_lon(f64::NAN, 0.0, "").unwrap_err().title, "lat is not a finite number");
/// ```
pub fn check_lat_lon(lat: f64, lon: f64, prefix: &str) -> Result<(), ApiError> {
    for (name, value, limit) in [("lat", lat, 90.0), ("lon", lon, 180.0)] {
        if !value.is_finite() {
            return Err(ApiError::bad_request(
                "invalid-coordinate",
                format!("{prefix}{name} is not a finite number"),
                format!("{prefix}{name} = {value}"),
            ));
        }
        if !(-limit..=limit).contains(&value) {
            return Err(ApiError::bad_request(
                "invalid-coordinate",
                format!("{prefix}{name} is outside [-{limit}, {limit}]"),
                format!("{prefix}{name} = {value}"),
            ));
        }
    }
    Ok(())
}
