//! The points of a `POST /v1/regions/lookup` body, read element by element: a JSON array of
//! `{"lat", "lon"}` objects, or a GeoJSON FeatureCollection of Points (`coordinates: [lon, lat]`).
//!
//! Each element is first taken as raw JSON text (no allocation), counted against the batch limit,
//! refused when it is larger than any point could be, and only then parsed; so a body costs its
//! points (16 bytes each, at most `max_lookup_batch`) plus one element at a time, whatever it holds.

use std::fmt;

use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde_json::value::RawValue;
use serde_json::Value;

use super::extract::{check_lat_lon, truncate};
use super::json_body::{parse_with, Stop};
use super::problem::ApiError;

/// The most JSON text one point or feature may take, bytes: ample for any coordinate pair with
/// properties, far below what would be costly to parse.
pub const MAX_POINT_JSON_BYTES: usize = 64 << 10;

/// Reads the points of a batch body, refusing more than `max` of them as soon as the `max + 1`-th
/// arrives. Errors name the offending element.
///
/// ```
/// # use anyd::parse_points;
/// let points = parse_points(br#"[{"lat": 25.7, "lon": -80.2}, {"lat": 1, "lon": 2}]"#, 10).unwrap();
/// assert_eq!(points, vec![(25.7, -80.2), (1.0, 2.0)]);
/// let geojson = br#"{"features": [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [-80.2, 25.7]}}], "type": "FeatureCollection"}"#;
/// assert_eq!(parse_points(geojson, 10).unwrap(), vec![(25.7, -80.2)]);
/// let three = br#"[{"lat": 1, "lon": 2}, {"lat": 1, "lon": 2}, {"lat": 1, "lon": 2}]"#;
/// let e = parse_points(three, 2).unwrap_err();
/// assert_eq!((e.status.as_u16(), e.title.as_str()), (413, "Batch too large"));
/// ```
pub fn parse_points(body: &[u8], max: usize) -> Result<Vec<(f64, f64)>, ApiError> {
    let stop = Stop::default();
    parse_with(body, Points { max, stop: &stop }, &stop)
}

/// The body: an array of points, or an object that must be a FeatureCollection.
struct Points<'a> {
    max: usize,
    stop: &'a Stop,
}

fn shape_error() -> ApiError {
    ApiError::unprocessable(
        "invalid-body",
        "Body must be a JSON array of {lat, lon} points or a GeoJSON FeatureCollection of Points",
        "got neither an array nor an object with \"type\": \"FeatureCollection\"",
    )
}

impl<'de> DeserializeSeed<'de> for Points<'_> {
    type Value = Vec<(f64, f64)>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for Points<'_> {
    type Value = Vec<(f64, f64)>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of points or a GeoJSON FeatureCollection")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<Self::Value, A::Error> {
        Elements {
            max: self.max,
            stop: self.stop,
            name: "points",
            point: point_of_item,
        }
        .visit_seq(seq)
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let (mut kind, mut points) = (None, None);
        while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
            match &*key {
                "type" => {
                    kind = Some(map.next_value::<&'de RawValue>()?.get() == "\"FeatureCollection\"")
                }
                "features" if points.is_none() => {
                    points = Some(map.next_value_seed(Elements {
                        max: self.max,
                        stop: self.stop,
                        name: "features",
                        point: point_of_feature,
                    })?);
                }
                "features" => {
                    return Err(self.stop.with(ApiError::unprocessable(
                        "invalid-body",
                        "FeatureCollection has two features arrays",
                        "give \"features\" once",
                    )))
                }
                _ => {
                    map.next_value::<IgnoredAny>()?;
                }
            }
        }
        if kind != Some(true) {
            return Err(self.stop.with(shape_error()));
        }
        points.ok_or_else(|| {
            self.stop.with(ApiError::unprocessable(
                "invalid-body",
                "FeatureCollection has no features array",
                "expected \"features\": [...]",
            ))
        })
    }

    // Anything else is neither form.
    fn visit_bool<E: de::Error>(self, _: bool) -> Result<Self::Value, E> {
        Err(self.stop.with(shape_error()))
    }
    fn visit_i64<E: de::Error>(self, _: i64) -> Result<Self::Value, E> {
        Err(self.stop.with(shape_error()))
    }
    fn visit_u64<E: de::Error>(self, _: u64) -> Result<Self::Value, E> {
        Err(self.stop.with(shape_error()))
    }
    fn visit_f64<E: de::Error>(self, _: f64) -> Result<Self::Value, E> {
        Err(self.stop.with(shape_error()))
    }
    fn visit_str<E: de::Error>(self, _: &str) -> Result<Self::Value, E> {
        Err(self.stop.with(shape_error()))
    }
    fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
        Err(self.stop.with(shape_error()))
    }
}

/// An array whose elements are points, each read by `point` from its own small JSON value.
struct Elements<'a> {
    max: usize,
    stop: &'a Stop,
    /// `points` or `features`, for the errors.
    name: &'static str,
    point: ReadPoint,
}

/// Reads the point of element `i` from its JSON value.
type ReadPoint = fn(&Value, usize) -> Result<(f64, f64), ApiError>;

impl<'de> DeserializeSeed<'de> for Elements<'_> {
    type Value = Vec<(f64, f64)>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for Elements<'_> {
    type Value = Vec<(f64, f64)>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "an array of {}", self.name)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut points = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(self.max));
        while let Some(raw) = seq.next_element::<&'de RawValue>()? {
            let i = points.len();
            if i == self.max {
                return Err(self.stop.with(ApiError::too_large(
                    "batch-too-large",
                    "Batch too large",
                    format!(
                        "more than {} points; at most {} per request",
                        self.max, self.max
                    ),
                )));
            }
            let text = raw.get();
            if text.len() > MAX_POINT_JSON_BYTES {
                return Err(self.stop.with(ApiError::unprocessable(
                    "invalid-point",
                    format!("{}[{i}] is too large for a point", self.name),
                    format!(
                        "{} bytes of JSON; at most {MAX_POINT_JSON_BYTES}",
                        text.len()
                    ),
                )));
            }
            // Valid JSON already (the parser checked it as it went), so this cannot fail.
            let value: Value = serde_json::from_str(text).map_err(de::Error::custom)?;
            points.push((self.point)(&value, i).map_err(|p| self.stop.with::<A::Error>(p))?);
        }
        Ok(points)
    }
}

fn number(v: Option<&Value>, what: String) -> Result<f64, ApiError> {
    v.and_then(Value::as_f64).ok_or_else(|| {
        ApiError::unprocessable(
            "invalid-point",
            format!("{what} is missing or not a number"),
            format!(
                "{what} = {}",
                v.map_or("(missing)".to_string(), |v| truncate(&v.to_string()))
            ),
        )
    })
}

/// `{"lat": …, "lon": …}`.
fn point_of_item(item: &Value, i: usize) -> Result<(f64, f64), ApiError> {
    if !item.is_object() {
        return Err(ApiError::unprocessable(
            "invalid-point",
            format!("points[{i}] is not an object with lat and lon"),
            format!("points[{i}] = {}", truncate(&item.to_string())),
        ));
    }
    let lat = number(item.get("lat"), format!("points[{i}].lat"))?;
    let lon = number(item.get("lon"), format!("points[{i}].lon"))?;
    check_lat_lon(lat, lon, &format!("points[{i}]."))?;
    Ok((lat, lon))
}

/// `{"geometry": {"type": "Point", "coordinates": [lon, lat]}}`.
fn point_of_feature(feature: &Value, i: usize) -> Result<(f64, f64), ApiError> {
    let geometry = feature.get("geometry");
    if geometry.and_then(|g| g.get("type")).and_then(Value::as_str) != Some("Point") {
        return Err(ApiError::unprocessable(
            "invalid-point",
            format!("features[{i}] is not a Point feature"),
            "every feature needs \"geometry\": {\"type\": \"Point\", \"coordinates\": [lon, lat]}",
        ));
    }
    let coords = geometry
        .and_then(|g| g.get("coordinates"))
        .and_then(Value::as_array);
    let lon = number(
        coords.and_then(|c| c.first()),
        format!("features[{i}].geometry.coordinates[0]"),
    )?;
    let lat = number(
        coords.and_then(|c| c.get(1)),
        format!("features[{i}].geometry.coordinates[1]"),
    )?;
    check_lat_lon(lat, lon, &format!("features[{i}]."))?;
    Ok((lat, lon))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_bodies_are_refused_naming_the_element() {
        let title = |body: &[u8]| parse_points(body, 5).unwrap_err().title;
        assert_eq!(
            title(b"[{\"lat\": 1, \"lon\": 2}, 7]"),
            "points[1] is not an object with lat and lon"
        );
        assert_eq!(
            title(b"[{\"lat\": \"x\", \"lon\": 2}]"),
            "points[0].lat is missing or not a number"
        );
        assert_eq!(
            title(b"[{\"lat\": 91, \"lon\": 2}]"),
            "points[0].lat is outside [-90, 90]"
        );
        assert!(title(b"{\"points\": []}").starts_with("Body must be"));
        assert!(title(b"\"MIA\"").starts_with("Body must be"));
        assert!(title(b"{\"type\": \"FeatureCollection\"}").contains("no features array"));
        assert!(title(b"{\"type\": \"Feature\", \"features\": []}").starts_with("Body must be"));
        let line =
            br#"{"type": "FeatureCollection", "features": [{"geometry": {"type": "LineString"}}]}"#;
        assert_eq!(title(line), "features[0] is not a Point feature");
        let big = format!(
            "[{{\"lat\": 1, \"lon\": 2, \"pad\": \"{}\"}}]",
            "x".repeat(MAX_POINT_JSON_BYTES)
        );
        assert_eq!(title(big.as_bytes()), "points[0] is too large for a point");
        assert_eq!(
            parse_points(b"[{\"lat\":", 5).unwrap_err().status.as_u16(),
            400
        );
    }

    #[test]
    fn the_limit_stops_the_parser_before_the_rest_of_the_body() {
        // A million elements after the limit, and broken JSON at the end: the answer is 413,
        // reached at the sixth element.
        let mut body = b"[".to_vec();
        for _ in 0..1_000_000 {
            body.extend_from_slice(br#"{"lat":1,"lon":2},"#);
        }
        body.extend_from_slice(b"oops");
        let e = parse_points(&body, 5).unwrap_err();
        assert_eq!(
            (e.status.as_u16(), e.detail.as_str()),
            (413, "more than 5 points; at most 5 per request")
        );
        let exact = br#"[{"lat":1,"lon":2},{"lat":1,"lon":2}]"#;
        assert_eq!(parse_points(exact, 2).unwrap().len(), 2);
    }
}
