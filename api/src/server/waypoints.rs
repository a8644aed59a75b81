//! `POST /v1/waypoints` (one frame, JSON or multipart) and `POST /v1/waypoints/batch` (JSON).
//!
//! A frame is an image plus speed, an optional command, and where it was taken: `lat`/`lon`
//! (looked up in the region map; with `city` too, a point outside every city falls back to the
//! city), a `city` code alone (no GPS: the city-level region) or a `region` id. Each frame's pixels go through the shared
//! [`Batcher`](super::batcher::Batcher), so concurrent requests share ONNX Runtime calls.

use std::io::Cursor;
use std::sync::Arc;

use anyd_pseudolabel::COMMANDS;
use anyd_regions::UnknownCity;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{header, StatusCode};
use axum::Json;
use base64::Engine as _;
use serde::Deserialize;
use serde_json::{json, Value};

use super::batcher::BatchError;
use super::extract::{check_lat_lon, ApiJson};
use super::models::{BranchStats, FrameInput, FrameStats, Models};
use super::problem::ApiError;
use super::state::{AppState, MapState};

/// Highest accepted speed, m/s (360 km/h).
pub(super) const MAX_SPEED: f64 = 100.0;

/// One frame as it arrives, before validation (the JSON form).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameJson {
    /// JPEG or PNG bytes, base64 (standard alphabet; a `data:` URL prefix is accepted).
    pub image: Option<String>,
    pub speed: Option<f64>,
    pub command: Option<String>,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub within_m: Option<f64>,
    /// Region id, e.g. `MIA-1`, instead of lat/lon.
    pub region: Option<String>,
    /// City code, e.g. `MIA`: alone, the city-level region (a frame without GPS); with lat/lon,
    /// used when the point is outside every city of the map.
    pub city: Option<String>,
}

/// The batch form.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchJson {
    pub frames: Vec<FrameJson>,
}

/// A validated frame, image not yet decoded.
#[derive(Debug)]
struct Frame {
    image: Vec<u8>,
    speed: f32,
    command: Option<usize>,
    place: Place,
}

#[derive(Debug)]
enum Place {
    Point {
        lat: f64,
        lon: f64,
        within_m: Option<f64>,
        city: Option<String>,
    },
    Region(String),
    City(String),
}

/// The region a frame was conditioned on.
struct UsedRegion {
    id: String,
    index: usize,
    city: String,
    source: &'static str,
    distance_m: Option<f64>,
}

fn field_error(prefix: &str, title: String, detail: impl Into<String>) -> ApiError {
    ApiError::unprocessable("invalid-frame", format!("{prefix}{title}"), detail)
}

impl Frame {
    /// Checks every field of the JSON form; errors name the field (`prefix` = `frames[3].` in a batch).
    fn from_json(f: FrameJson, prefix: &str, max_image_bytes: usize) -> Result<Self, ApiError> {
        let Some(b64) = f.image else {
            return Err(field_error(
                prefix,
                "image is missing".into(),
                "give the JPEG or PNG bytes as base64 in \"image\"",
            ));
        };
        let b64 = match b64.split_once(";base64,") {
            Some((head, rest)) if head.starts_with("data:") => rest,
            _ => b64.as_str(),
        };
        // Refuse before decoding: base64 is 4 characters per 3 bytes.
        if b64.len() / 4 * 3 > max_image_bytes + 3 {
            return Err(image_too_large(prefix, b64.len() / 4 * 3, max_image_bytes));
        }
        let image = base64::engine::general_purpose::STANDARD
            .decode(b64.trim())
            .map_err(|e| field_error(prefix, "image is not valid base64".into(), e.to_string()))?;
        Self::checked(
            image,
            f.speed,
            f.command.as_deref(),
            f.lat,
            f.lon,
            f.within_m,
            f.region,
            f.city,
            prefix,
            max_image_bytes,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn checked(
        image: Vec<u8>,
        speed: Option<f64>,
        command: Option<&str>,
        lat: Option<f64>,
        lon: Option<f64>,
        within_m: Option<f64>,
        region: Option<String>,
        city: Option<String>,
        prefix: &str,
        max_image_bytes: usize,
    ) -> Result<Self, ApiError> {
        if image.len() > max_image_bytes {
            return Err(image_too_large(prefix, image.len(), max_image_bytes));
        }
        if image.is_empty() {
            return Err(field_error(prefix, "image is empty".into(), "0 bytes"));
        }
        let speed = match speed {
            None => {
                return Err(field_error(
                    prefix,
                    "speed is missing".into(),
                    "give the ego speed in m/s",
                ))
            }
            Some(s) if !(s.is_finite() && (0.0..=MAX_SPEED).contains(&s)) => {
                return Err(field_error(
                    prefix,
                    format!("speed is outside [0, {MAX_SPEED}] m/s"),
                    format!("speed = {s}"),
                ))
            }
            Some(s) => s as f32,
        };
        let command = match command {
            None => None,
            Some(c) => Some(COMMANDS.iter().position(|k| *k == c).ok_or_else(|| {
                field_error(
                    prefix,
                    format!("command is not one of {}", COMMANDS.join(", ")),
                    format!("command = {:?}", truncate(c)),
                )
            })?),
        };
        let both = || {
            field_error(
                prefix,
                "give either lat/lon (and city) or region, not both".into(),
                "the region would be ambiguous",
            )
        };
        let place = match (lat, lon, region) {
            (Some(_), _, Some(_)) | (_, Some(_), Some(_)) => return Err(both()),
            (None, None, Some(_)) if city.is_some() => return Err(both()),
            (None, None, Some(r)) => Place::Region(r),
            (None, None, None) => match city {
                Some(code) => Place::City(code),
                None => return Err(field_error(
                    prefix,
                    "lat/lon, city or region is missing".into(),
                    "give lat and lon (looked up in the region map), a city code such as \"MIA\" \
                     (no GPS), or a region id such as \"MIA-1\"",
                )),
            },
            (Some(lat), Some(lon), None) => {
                check_lat_lon(lat, lon, prefix)?;
                if let Some(w) = within_m {
                    if !(w.is_finite() && w >= 0.0) {
                        return Err(field_error(
                            prefix,
                            "within_m must be a distance in metres >= 0".into(),
                            format!("within_m = {w}"),
                        ));
                    }
                }
                Place::Point {
                    lat,
                    lon,
                    within_m,
                    city,
                }
            }
            (Some(_), None, None) => {
                return Err(field_error(
                    prefix,
                    "lon is missing".into(),
                    "lat was given without lon",
                ))
            }
            (None, Some(_), None) => {
                return Err(field_error(
                    prefix,
                    "lat is missing".into(),
                    "lon was given without lat",
                ))
            }
        };
        Ok(Self {
            image,
            speed,
            command,
            place,
        })
    }
}

fn image_too_large(prefix: &str, got: usize, max: usize) -> ApiError {
    ApiError::too_large(
        "image-too-large",
        format!("{prefix}image is too large"),
        format!("{got} bytes; at most {max}"),
    )
}

fn truncate(s: &str) -> String {
    s.chars().take(64).collect()
}

fn resolve_region(map: &MapState, place: &Place, prefix: &str) -> Result<UsedRegion, ApiError> {
    match place {
        Place::Point {
            lat,
            lon,
            within_m,
            city,
        } => {
            let hit = match within_m {
                Some(w) => map.index.lookup_within(*lat, *lon, *w),
                None => map.index.lookup(*lat, *lon),
            };
            if let (None, Some(code)) = (hit, city) {
                return city_region(map, code, true, prefix);
            }
            let hit = hit.ok_or_else(|| {
                ApiError::unprocessable(
                    "outside-cities",
                    format!("{prefix}lat/lon is outside every city of the region map"),
                    format!(
                        "({lat}, {lon}) is in no city of map {}; give a region id or within_m",
                        map.map().content_hash
                    ),
                )
            })?;
            Ok(UsedRegion {
                id: map.index.region_id(&hit).to_string(),
                index: hit.region,
                city: map.index.city_code(&hit).to_string(),
                source: if hit.fallback {
                    "nearest_city"
                } else {
                    "lookup"
                },
                distance_m: Some((hit.distance_m * 100.0).round() / 100.0),
            })
        }
        Place::City(code) => city_region(map, code, false, prefix),
        Place::Region(id) => {
            let m = map.map();
            let index = m.region_index(id).ok_or_else(|| {
                ApiError::unprocessable(
                    "unknown-region",
                    format!("{prefix}region is not an id of the region map"),
                    format!(
                        "{:?} is not in the vocabulary of map {} ({} ids, e.g. {})",
                        truncate(id),
                        m.content_hash,
                        m.vocabulary.len(),
                        m.vocabulary.first().map_or("", |s| s.as_str())
                    ),
                )
            })?;
            let city = m
                .cities
                .iter()
                .find(|c| {
                    &c.code == id || c.regions.iter().any(|r| &r.id == id) || c.retired.contains(id)
                })
                .map(|c| c.code.clone())
                .unwrap_or_default();
            Ok(UsedRegion {
                id: id.clone(),
                index,
                city,
                source: "request",
                distance_m: None,
            })
        }
    }
}

/// The region of a frame whose city is known and whose position is not (no GPS, or GPS outside
/// every city): the city-level id, or with a map that has none (before anyd 0.2) the region
/// nearest the city's origin, which `source` says.
fn city_region(
    map: &MapState,
    code: &str,
    gps_outside: bool,
    prefix: &str,
) -> Result<UsedRegion, ApiError> {
    let hit = map.index.city_region(code).ok_or_else(|| {
        let m = map.map();
        ApiError::unprocessable(
            "unknown-city",
            format!("{prefix}city is not a city of the region map"),
            format!(
                "{:?} is not a city of map {} (cities: {})",
                truncate(code),
                m.content_hash,
                UnknownCity::of_map(m, code).known
            ),
        )
    })?;
    let source = map.index.city_source(&hit, gps_outside);
    Ok(UsedRegion {
        id: map.index.region_id(&hit).to_string(),
        index: hit.region,
        city: map.index.city_code(&hit).to_string(),
        source,
        distance_m: None,
    })
}

/// Decodes a JPEG/PNG within limits and preprocesses it for the models (blocking CPU work).
fn decode_and_preprocess(
    models: &Models,
    bytes: &[u8],
    prefix: &str,
) -> Result<Vec<f32>, ApiError> {
    let not_image = |detail: String| {
        ApiError::unprocessable(
            "invalid-image",
            format!("{prefix}image is not a decodable JPEG or PNG"),
            detail,
        )
    };
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| not_image(e.to_string()))?;
    match reader.format() {
        Some(image::ImageFormat::Jpeg | image::ImageFormat::Png) => {}
        Some(other) => {
            return Err(not_image(format!(
                "the bytes are {other:?}, not JPEG or PNG"
            )))
        }
        None => return Err(not_image("the bytes are not a known image format".into())),
    }
    // The pseudo-labeller's decoder (libjpeg-turbo for JPEG), so a frame served here gets the
    // same pixels as in `anyd pseudolabel run` with the same `jpeg_decoding` (exact: as in
    // training, PIL's, byte for byte).
    let [h, w] = models.info.input_size;
    let rgb = models
        .jpeg_decoding
        .decode(bytes, anyd_pseudolabel::MAX_IMAGE_SIDE, (h, w))
        .map_err(|e| not_image(e.to_string()))?;
    Ok(models.model_input(&rgb))
}

fn branch_json(b: &BranchStats, max_variance: f32) -> Value {
    json!({
        "waypoints": b.mean,
        "variance": b.variance,
        "score": b.score,
        "max_variance": b.max_variance,
        "passes_filter": b.score <= max_variance,
    })
}

fn answer_json(
    out: &FrameStats,
    used: &UsedRegion,
    command: Option<usize>,
    max_variance: f32,
) -> Value {
    let mut branches = serde_json::Map::new();
    for (name, b) in COMMANDS.iter().zip(&out.branches) {
        branches.insert(name.to_string(), branch_json(b, max_variance));
    }
    // With a command, the label would be that branch; without, every branch must pass.
    let passes = match command {
        Some(c) => out.branches[c].score <= max_variance,
        None => out.branches.iter().all(|b| b.score <= max_variance),
    };
    json!({
        "region": {"id": used.id, "index": used.index, "city": used.city, "source": used.source, "distance_m": used.distance_m},
        "command": command.map(|c| COMMANDS[c]),
        "branches": branches,
        "passes_filter": passes,
    })
}

/// Runs validated frames through decode → batcher, answering each in order.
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
    let mut used = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        let prefix = if batch {
            format!("frames[{i}].")
        } else {
            String::new()
        };
        used.push(resolve_region(&map, &f.place, &prefix)?);
    }
    let m = models.clone();
    let images: Vec<Vec<u8>> = frames
        .iter_mut()
        .map(|f| std::mem::take(&mut f.image))
        .collect();
    let pixels = tokio::task::spawn_blocking(move || {
        images
            .iter()
            .enumerate()
            .map(|(i, bytes)| {
                let prefix = if batch {
                    format!("frames[{i}].")
                } else {
                    String::new()
                };
                decode_and_preprocess(&m, bytes, &prefix)
            })
            .collect::<Result<Vec<_>, _>>()
    })
    .await
    .map_err(|e| ApiError::internal(format!("image task failed: {e}")))??;
    let mut pending = Vec::with_capacity(frames.len());
    for ((px, f), u) in pixels.into_iter().zip(&frames).zip(&used) {
        let rx = models
            .batcher
            .enqueue(FrameInput {
                pixels: px,
                speed: f.speed,
                region: u.index as i64,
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

/// Reads the multipart form: an `image` file part and text parts `speed`, `command`, `lat`,
/// `lon`, `within_m`, `region`.
async fn frame_from_multipart(
    mut form: Multipart,
    max_image_bytes: usize,
) -> Result<Frame, ApiError> {
    let bad = |e: axum::extract::multipart::MultipartError| {
        let status = e.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::too_large("body-too-large", "Request body too large", e.body_text())
        } else {
            ApiError::bad_request(
                "invalid-multipart",
                "Multipart body could not be read",
                e.body_text(),
            )
        }
    };
    let mut image = None;
    let mut text = std::collections::HashMap::<String, String>::new();
    while let Some(mut field) = form.next_field().await.map_err(bad)? {
        let name = field.name().unwrap_or("").to_string();
        match name.as_str() {
            "image" => {
                let mut bytes = Vec::new();
                while let Some(chunk) = field.chunk().await.map_err(bad)? {
                    if bytes.len() + chunk.len() > max_image_bytes {
                        return Err(image_too_large(
                            "",
                            bytes.len() + chunk.len(),
                            max_image_bytes,
                        ));
                    }
                    bytes.extend_from_slice(&chunk);
                }
                image = Some(bytes);
            }
            "speed" | "command" | "lat" | "lon" | "within_m" | "region" | "city" => {
                let value = field.text().await.map_err(bad)?;
                if value.len() > 256 {
                    return Err(field_error(
                        "",
                        format!("{name} is too long"),
                        format!("{} bytes", value.len()),
                    ));
                }
                text.insert(name, value.trim().to_string());
            }
            other => {
                return Err(field_error(
                    "",
                    "unknown form field".into(),
                    format!(
                        "{:?}; fields: image, speed, command, lat, lon, within_m, region, city",
                        truncate(other)
                    ),
                ))
            }
        }
    }
    let number = |name: &str| -> Result<Option<f64>, ApiError> {
        match text.get(name) {
            None => Ok(None),
            Some(v) => v.parse::<f64>().map(Some).map_err(|_| {
                field_error(
                    "",
                    format!("{name} is not a number"),
                    format!("{name} = {:?}", truncate(v)),
                )
            }),
        }
    };
    let Some(image) = image else {
        return Err(field_error(
            "",
            "image is missing".into(),
            "send the JPEG or PNG as the form's \"image\" file part",
        ));
    };
    Frame::checked(
        image,
        number("speed")?,
        text.get("command").map(String::as_str),
        number("lat")?,
        number("lon")?,
        number("within_m")?,
        text.get("region").cloned(),
        text.get("city").cloned(),
        "",
        max_image_bytes,
    )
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
    ApiJson(batch): ApiJson<BatchJson>,
) -> Result<Json<Value>, ApiError> {
    let max = state.config.max_frames_per_request;
    if batch.frames.len() > max {
        return Err(ApiError::too_large(
            "batch-too-large",
            "Batch too large",
            format!("{} frames; at most {max} per request", batch.frames.len()),
        ));
    }
    if batch.frames.is_empty() {
        return Err(ApiError::unprocessable(
            "invalid-body",
            "frames is empty",
            "give at least one frame",
        ));
    }
    let frames = batch
        .frames
        .into_iter()
        .enumerate()
        .map(|(i, f)| Frame::from_json(f, &format!("frames[{i}]."), state.config.max_image_bytes))
        .collect::<Result<Vec<_>, _>>()?;
    predict(&state, frames, true).await.map(Json)
}
