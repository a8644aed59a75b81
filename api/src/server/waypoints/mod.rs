//! `POST /v1/waypoints` (one frame, JSON or multipart) and `POST /v1/waypoints/batch` (JSON).
//!
//! A frame is an image plus speed, an optional command, and where it was taken: `lat`/`lon`
//! (looked up in the region map; with `city` too, a point outside every city falls back to the
//! city), a `city` code alone (no GPS: the city-level region) or a `region` id.
//!
//! A request's path: `frame` (read and check each frame) → `place` (its region) → `decode`
//! (sizes against the pixel budgets, then pixels, one frame at a time) → the shared
//! [`Batcher`](super::batcher::Batcher), so concurrent requests share ONNX Runtime calls →
//! `answer`. Frames are decoded one by one and each goes to inference as soon as it is decoded,
//! so a request that times out stops decoding at the frame it had reached.

mod answer;
mod decode;
mod frame;
mod place;

use std::sync::Arc;

use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{header, StatusCode};
use axum::Json;
use serde_json::{json, Value};

use super::batcher::BatchError;
use super::extract::{truncate, ApiJson};
use super::json_body::JsonBody;
use super::models::FrameInput;
use super::problem::ApiError;
use super::state::AppState;

pub(super) use frame::MAX_SPEED;

use answer::answer_json;
use decode::{decode_and_preprocess, decode_size};
use frame::{frame_from_multipart, parse_batch, Frame, FrameJson};
use place::resolve_region;

/// Runs checked frames through place → decode → batcher, answering each in order.
async fn predict(
    state: &Arc<AppState>,
    mut frames: Vec<Frame>,
    batch: bool,
) -> Result<Value, ApiError> {
    // One generation answers the whole request, even if a reload swaps in another meanwhile.
    let loaded = state.loaded();
    let models = loaded.models.clone().map_err(|cause| {
        ApiError::unavailable("models-not-loaded", "No model ensemble is loaded", cause)
    })?;
    let map = loaded.map.clone().map_err(|cause| {
        ApiError::unavailable("map-not-loaded", "No region map is loaded", cause)
    })?;
    drop(loaded);
    let prefix = |i: usize| {
        if batch {
            format!("frames[{i}].")
        } else {
            String::new()
        }
    };
    let config = &state.config;
    // Everything that can refuse the request is checked before the first pixel is decoded.
    let mut used = Vec::with_capacity(frames.len());
    let mut sizes = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        used.push(resolve_region(&map, &f.place, &prefix(i))?);
        sizes.push(decode_size(
            &f.image,
            &prefix(i),
            config.max_decoding_pixels,
        )?);
    }
    let total: usize = sizes.iter().sum();
    if total > config.max_pixels_per_request {
        return Err(ApiError::too_large(
            "too-many-pixels",
            "The request's images have too many pixels together",
            format!(
                "{} frames of {total} pixels in all; at most {} per request (max_pixels_per_request)",
                frames.len(),
                config.max_pixels_per_request
            ),
        ));
    }
    let mut pending = Vec::with_capacity(frames.len());
    for (i, (f, pixels)) in frames.iter_mut().zip(&sizes).enumerate() {
        // Waiting here ends with the request (its timeout drops this future); a decode that has
        // started finishes its one frame and lets the pixels go.
        let held = state.pixel_budget.hold(*pixels).await;
        let (m, metrics, bytes, p) = (
            models.clone(),
            state.metrics.clone(),
            std::mem::take(&mut f.image),
            prefix(i),
        );
        let input = tokio::task::spawn_blocking(move || {
            let input = decode_and_preprocess(&m, &metrics, &bytes, &p);
            drop(held);
            input
        })
        .await
        .map_err(|e| ApiError::internal(format!("image task failed: {e}")))??;
        let rx = models
            .batcher
            .enqueue(FrameInput {
                pixels: input,
                speed: f.speed,
                region: used[i].index as i64,
            })
            .map_err(|e| batch_error(state, e))?;
        pending.push(rx);
    }
    let mut results = Vec::with_capacity(pending.len());
    for ((rx, f), u) in pending.into_iter().zip(&frames).zip(&used) {
        let out = rx
            .await
            .map_err(|_| batch_error(state, BatchError::Stopped))?
            .map_err(|e| batch_error(state, e))?;
        results.push(answer_json(&out, u, f.command, models.filter_max_variance));
    }
    state
        .metrics
        .frames_predicted
        .fetch_add(results.len() as u64, std::sync::atomic::Ordering::Relaxed);
    let head = json!({
        "filter_max_variance": models.filter_max_variance,
        "map_version": map.map().content_hash,
        "models": models.info,
    });
    let mut answer = if batch {
        json!({ "results": results })
    } else {
        results.pop().unwrap_or(Value::Null)
    };
    if let (Value::Object(a), Value::Object(h)) = (&mut answer, head) {
        a.extend(h);
    }
    Ok(answer)
}

fn batch_error(state: &AppState, e: BatchError) -> ApiError {
    match e {
        BatchError::QueueFull(_) => {
            state
                .metrics
                .queue_full
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            ApiError::unavailable(
                "queue-full",
                "The inference queue is full; retry later",
                e.to_string(),
            )
        }
        BatchError::Stopped => ApiError::unavailable(
            "inference-stopped",
            "Inference is not running",
            e.to_string(),
        ),
        BatchError::Inference(_) => ApiError::internal(e.to_string()),
    }
}

/// `POST /v1/waypoints`: one frame, as `multipart/form-data` or `application/json`.
pub async fn waypoints(
    State(state): State<Arc<AppState>>,
    request: Request,
) -> Result<Json<Value>, ApiError> {
    let content_type = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    let max_image = state.config.max_image_bytes;
    let frame = if content_type.starts_with("multipart/form-data") {
        let form = Multipart::from_request(request, &state)
            .await
            .map_err(|e| {
                ApiError::bad_request(
                    "invalid-multipart",
                    "Multipart body could not be read",
                    e.body_text(),
                )
            })?;
        frame_from_multipart(form, max_image).await?
    } else if content_type.starts_with("application/json") {
        let ApiJson(f) = ApiJson::<FrameJson>::from_request(request, &state).await?;
        Frame::from_json(f, "", max_image)?
    } else {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
            "Content-Type must be multipart/form-data or application/json",
            format!("got {:?}", truncate(&content_type)),
        ));
    };
    predict(&state, vec![frame], false).await.map(Json)
}

/// `POST /v1/waypoints/batch`: `{"frames": [frame, ...]}`, answers in order.
pub async fn waypoints_batch(
    State(state): State<Arc<AppState>>,
    JsonBody(body): JsonBody,
) -> Result<Json<Value>, ApiError> {
    let (max_frames, max_image) = (
        state.config.max_frames_per_request,
        state.config.max_image_bytes,
    );
    // Parsing and base64 decoding megabytes is CPU work, kept off the async workers.
    let frames = tokio::task::spawn_blocking(move || parse_batch(&body, max_frames, max_image))
        .await
        .map_err(|e| ApiError::internal(format!("body task failed: {e}")))??;
    predict(&state, frames, true).await.map(Json)
}
