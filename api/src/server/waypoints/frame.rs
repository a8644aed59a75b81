//! A frame as it arrives (JSON, a JSON batch, or a multipart form), checked field by field into
//! a [`Frame`]: image bytes not yet decoded, speed, command and where it was taken.

use std::fmt;

use anyd_pseudolabel::COMMANDS;
use axum::extract::Multipart;
use axum::http::StatusCode;
use base64::Engine as _;
use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use serde::Deserialize;

use super::super::extract::{check_lat_lon, truncate};
use super::super::json_body::{parse_with, Stop};
use super::super::problem::ApiError;

/// Highest accepted speed, m/s (360 km/h).
pub(crate) const MAX_SPEED: f64 = 100.0;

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

/// Reads the batch form, `{"frames": [frame, ...]}`, checking each frame as it is parsed (its
/// base64 decoded, the text dropped) and refusing the `max_frames + 1`-th before it is parsed:
/// a body costs its images once, whatever else it holds.
pub(super) fn parse_batch(
    body: &[u8],
    max_frames: usize,
    max_image_bytes: usize,
) -> Result<Vec<Frame>, ApiError> {
    let stop = Stop::default();
    let seed = Batch {
        max_frames,
        max_image_bytes,
        stop: &stop,
    };
    let frames = parse_with(body, seed, &stop)?;
    if frames.is_empty() {
        return Err(ApiError::unprocessable(
            "invalid-body",
            "frames is empty",
            "give at least one frame",
        ));
    }
    Ok(frames)
}

/// The batch object, and (as a seed of its `frames` value) the array in it.
#[derive(Clone, Copy)]
struct Batch<'a> {
    max_frames: usize,
    max_image_bytes: usize,
    stop: &'a Stop,
}

impl<'de> DeserializeSeed<'de> for Batch<'_> {
    type Value = Vec<Frame>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Vec<Frame>, D::Error> {
        d.deserialize_struct("Batch", &["frames"], self)
    }
}

impl<'de> Visitor<'de> for Batch<'_> {
    type Value = Vec<Frame>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an object {\"frames\": [...]}")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Vec<Frame>, A::Error> {
        let mut frames = None;
        while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
            match &*key {
                "frames" if frames.is_none() => frames = Some(map.next_value_seed(Frames(self))?),
                "frames" => return Err(de::Error::duplicate_field("frames")),
                other => return Err(de::Error::unknown_field(other, &["frames"])),
            }
        }
        frames.ok_or_else(|| de::Error::missing_field("frames"))
    }
}

/// The `frames` array of a [`Batch`].
struct Frames<'a>(Batch<'a>);

impl<'de> DeserializeSeed<'de> for Frames<'_> {
    type Value = Vec<Frame>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Vec<Frame>, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for Frames<'_> {
    type Value = Vec<Frame>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of frames")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<Frame>, A::Error> {
        let Batch {
            max_frames,
            max_image_bytes,
            stop,
        } = self.0;
        let mut frames = Vec::new();
        while let Some(json) = seq.next_element::<FrameJson>()? {
            let i = frames.len();
            if i == max_frames {
                return Err(stop.with(ApiError::too_large(
                    "batch-too-large",
                    "Batch too large",
                    format!("more than {max_frames} frames; at most {max_frames} per request"),
                )));
            }
            let frame = Frame::from_json(json, &format!("frames[{i}]."), max_image_bytes)
                .map_err(|p| stop.with::<A::Error>(p))?;
            frames.push(frame);
        }
        Ok(frames)
    }
}

/// A validated frame, image not yet decoded.
#[derive(Debug)]
pub(super) struct Frame {
    pub(super) image: Vec<u8>,
    pub(super) speed: f32,
    pub(super) command: Option<usize>,
    pub(super) place: Place,
}

#[derive(Debug)]
pub(super) enum Place {
    Point {
        lat: f64,
        lon: f64,
        within_m: Option<f64>,
        city: Option<String>,
    },
    Region(String),
    City(String),
}

fn field_error(prefix: &str, title: String, detail: impl Into<String>) -> ApiError {
    ApiError::unprocessable("invalid-frame", format!("{prefix}{title}"), detail)
}

impl Frame {
    /// Checks every field of the JSON form; errors name the field (`prefix` = `frames[3].` in a batch).
    pub(super) fn from_json(
        f: FrameJson,
        prefix: &str,
        max_image_bytes: usize,
    ) -> Result<Self, ApiError> {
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
        // Checked whatever the place (the document's frames all say within_m >= 0), though only a
        // point uses it.
        if let Some(w) = within_m {
            if !(w.is_finite() && w >= 0.0) {
                return Err(field_error(
                    prefix,
                    "within_m must be a distance in metres >= 0".into(),
                    format!("within_m = {w}"),
                ));
            }
        }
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

/// Reads the multipart form: an `image` file part and text parts `speed`, `command`, `lat`,
/// `lon`, `within_m`, `region`.
pub(super) async fn frame_from_multipart(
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
