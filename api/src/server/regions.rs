//! Region routes: point lookup, batch lookup, the map's cities, and a city's cells as GeoJSON.

use std::sync::Arc;

use anyd_regions::{RegionHit, UnknownCity};
use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::extract::{check_lat_lon, truncate, ApiPath, ApiQuery, PointQuery};
use super::json_body::JsonBody;
use super::points::parse_points;
use super::problem::ApiError;
use super::state::{AppState, MapState};

/// Largest accepted `within_m`: half the Earth's circumference.
pub const MAX_WITHIN_M: f64 = 20_037_508.0;

/// The map of the current generation, or 503 naming why there is none.
pub fn current_map(state: &AppState) -> Result<Arc<MapState>, ApiError> {
    state
        .loaded()
        .map
        .clone()
        .map_err(|cause| ApiError::unavailable("map-not-loaded", "No region map is loaded", cause))
}

/// One lookup answer.
#[derive(Debug, Clone, Serialize)]
pub struct RegionAnswer {
    /// City code, e.g. `MIA`.
    pub city: String,
    /// Region id, e.g. `MIA-1`.
    pub region: String,
    /// Index of the region in the map's vocabulary (the model's region input).
    pub region_index: usize,
    /// Distance to the region's centroid, metres.
    pub distance_m: f64,
    /// True when the point is outside every city and the nearest city within `within_m` was used.
    pub fallback: bool,
}

impl RegionAnswer {
    pub fn new(map: &MapState, hit: &RegionHit) -> Self {
        Self {
            city: map.index.city_code(hit).to_string(),
            region: map.index.region_id(hit).to_string(),
            region_index: hit.region,
            // Centimetres are far below GPS error; fewer digits keep answers short and stable.
            distance_m: (hit.distance_m * 100.0).round() / 100.0,
            fallback: hit.fallback,
        }
    }
}

fn check_within(within_m: Option<f64>) -> Result<Option<f64>, ApiError> {
    match within_m {
        Some(w) if !(w.is_finite() && (0.0..=MAX_WITHIN_M).contains(&w)) => {
            Err(ApiError::bad_request(
                "invalid-within",
                format!("within_m must be a distance in metres in [0, {MAX_WITHIN_M}]"),
                format!("within_m = {w}"),
            ))
        }
        w => Ok(w),
    }
}

fn look(map: &MapState, lat: f64, lon: f64, within_m: Option<f64>) -> Option<RegionHit> {
    match within_m {
        Some(w) => map.index.lookup_within(lat, lon, w),
        None => map.index.lookup(lat, lon),
    }
}

/// `GET /v1/region?lat=&lon=[&within_m=]`, as a handler of the router (which serves `HEAD`): the
/// answer is [`region_now`]'s.
pub async fn region(State(state): State<Arc<AppState>>, request: Request) -> Response {
    region_now(&state, &request)
}

/// `GET /v1/region?lat=&lon=[&within_m=]`, answered at once: the middleware calls it directly for
/// a `GET` (the route table's [`answered_at_once`](super::routes::Route::answered_at_once)), without
/// a second match of the path by the router or a handler future, as it awaits nothing.
///
/// The hot route, so it avoids per-request work that the others allow themselves: the query is
/// parsed by hand ([`PointQuery::parse`]), the map is borrowed rather than reference-counted, and
/// the answer is written from JSON prepared when the map was loaded ([`MapState::new`]), with only
/// the numbers formatted per request.
pub fn region_now(state: &AppState, request: &Request) -> Response {
    match region_answer(state, request.uri().query()) {
        Ok(response) => response,
        Err(problem) => problem.into_response(),
    }
}

fn region_answer(state: &AppState, query: Option<&str>) -> Result<Response, ApiError> {
    let q = PointQuery::parse(query)?;
    check_lat_lon(q.lat, q.lon, "")?;
    let within = check_within(q.within_m)?;
    let loaded = state.current();
    let map = loaded.map.as_ref().map_err(|cause| {
        ApiError::unavailable("map-not-loaded", "No region map is loaded", cause.clone())
    })?;
    let hit = look(map, q.lat, q.lon, within);
    state.metrics.observe_lookups(1, u64::from(hit.is_none()));
    let Some(hit) = hit else {
        let detail = match within {
            Some(w) => format!(
                "no city of map {} contains ({}, {}) or lies within {w} m of it",
                map.map().content_hash,
                q.lat,
                q.lon
            ),
            None => format!(
                "no city of map {} contains ({}, {}); add within_m=METRES for the nearest city",
                map.map().content_hash,
                q.lat,
                q.lon
            ),
        };
        return Err(ApiError::not_found(
            "outside-cities",
            "Point is outside every city of the region map",
            detail,
        ));
    };
    let body = point_answer_json(map, q.lat, q.lon, &hit);
    let mut response = Response::new(Body::from(body));
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    Ok(response)
}

/// The body of a `GET /v1/region` answer:
/// `{"lat","lon","city","city_name","region","region_index","distance_m","fallback","map_version"}`,
/// byte for byte what serde_json writes for [`PointAnswer`] (a test checks that).
pub fn point_answer_json(map: &MapState, lat: f64, lon: f64, hit: &RegionHit) -> Vec<u8> {
    // Centimetres are far below GPS error; fewer digits keep answers short and stable.
    let distance_m = (hit.distance_m * 100.0).round() / 100.0;
    let Some(region) = map.region_json(hit.city, hit.region) else {
        // A hit the prepared parts do not cover (none in a valid map): the plain way.
        return serde_json::to_vec(&PointAnswer::new(map, lat, lon, hit)).unwrap_or_default();
    };
    let tail = map.map_version_json();
    let mut out = Vec::with_capacity(64 + region.len() + tail.len());
    let number = |out: &mut Vec<u8>, x: f64| {
        // Finite here (checked coordinates, a distance); serde_json writes no error for an f64.
        let _ = serde_json::to_writer(&mut *out, &x);
    };
    out.extend_from_slice(b"{\"lat\":");
    number(&mut out, lat);
    out.extend_from_slice(b",\"lon\":");
    number(&mut out, lon);
    out.extend_from_slice(region.as_bytes());
    number(&mut out, distance_m);
    out.extend_from_slice(if hit.fallback {
        b",\"fallback\":true"
    } else {
        b",\"fallback\":false"
    });
    out.extend_from_slice(tail.as_bytes());
    out
}

/// A `GET /v1/region` answer, as a struct: the reference for [`point_answer_json`].
#[derive(Debug, Serialize)]
pub struct PointAnswer<'a> {
    pub lat: f64,
    pub lon: f64,
    pub city: &'a str,
    pub city_name: &'a str,
    pub region: &'a str,
    pub region_index: usize,
    pub distance_m: f64,
    pub fallback: bool,
    pub map_version: &'a str,
}

impl<'a> PointAnswer<'a> {
    pub fn new(map: &'a MapState, lat: f64, lon: f64, hit: &RegionHit) -> Self {
        let m = map.map();
        Self {
            lat,
            lon,
            city: map.index.city_code(hit),
            city_name: &m.cities[hit.city].name,
            region: map.index.region_id(hit),
            region_index: hit.region,
            distance_m: (hit.distance_m * 100.0).round() / 100.0,
            fallback: hit.fallback,
            map_version: &m.content_hash,
        }
    }
}

/// The query of `GET /v1/regions/{city}.geojson`.
#[derive(Debug, Deserialize)]
pub struct GeoJsonQuery {
    /// Add the city's trace points (`kind: "traces"` features).
    traces: Option<bool>,
}

#[derive(Debug, Deserialize)]
pub struct BatchQuery {
    within_m: Option<f64>,
}

/// `POST /v1/regions/lookup[?within_m=]`: answers in input order; `null` outside every city.
pub async fn lookup_batch(
    State(state): State<Arc<AppState>>,
    ApiQuery(q): ApiQuery<BatchQuery>,
    JsonBody(body): JsonBody,
) -> Result<Response, ApiError> {
    let within = check_within(q.within_m)?;
    let map = current_map(&state)?;
    let max = state.config.max_lookup_batch;
    let metrics = state.metrics.clone();
    // Up to 100k points: parsing and looking up is CPU work, kept off the async workers.
    let body = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, ApiError> {
        let points = parse_points(&body, max)?;
        drop(body);
        let mut misses = 0;
        let results: Vec<Option<RegionAnswer>> = points
            .iter()
            .map(|&(lat, lon)| {
                let hit = look(&map, lat, lon, within);
                misses += u64::from(hit.is_none());
                hit.map(|h| RegionAnswer::new(&map, &h))
            })
            .collect();
        metrics.observe_lookups(points.len() as u64, misses);
        serde_json::to_vec(&json!({
            "map_version": map.map().content_hash,
            "count": results.len(),
            "results": results,
        }))
        .map_err(|e| ApiError::internal(e.to_string()))
    })
    .await
    .map_err(|e| ApiError::internal(format!("lookup task failed: {e}")))??;
    Ok(([(header::CONTENT_TYPE, "application/json")], body).into_response())
}

/// `GET /v1/regions`: the map's cities, their regions and the vocabulary.
pub async fn regions(State(state): State<Arc<AppState>>) -> Result<Json<Value>, ApiError> {
    let map = current_map(&state)?;
    let m = map.map();
    let cities: Vec<Value> = m
        .cities
        .iter()
        .map(|c| {
            json!({
                "code": c.code,
                "name": c.name,
                "k": c.k,
                "extent": c.extent,
                "origin": c.origin,
                "geojson": format!("/v1/regions/{}.geojson", c.code),
                "regions": c.regions.iter().map(|r| {
                    let mut region = json!({
                        "id": r.id,
                        "index": m.region_index(&r.id),
                        "parent": r.parent,
                        "centroid": r.centroid,
                        "points": r.points,
                    });
                    if !r.sites.is_empty() {
                        region["sites"] = json!(r.sites);
                    }
                    region
                }).collect::<Vec<_>>(),
            })
        })
        .collect();
    Ok(Json(json!({
        "version": m.content_hash,
        "schema": m.schema,
        "generator": m.generator,
        "vocabulary": m.vocabulary,
        "cities": cities,
    })))
}

/// `GET /v1/regions/{city}.geojson`: the city's region cells and centroids (RFC 7946).
///
/// The city code is only ever compared with the codes of the loaded map: it never reaches the
/// file system.
pub async fn city_geojson(
    State(state): State<Arc<AppState>>,
    ApiPath(file): ApiPath<String>,
    ApiQuery(q): ApiQuery<GeoJsonQuery>,
) -> Result<Response, ApiError> {
    let Some(code) = file.strip_suffix(".geojson") else {
        return Err(ApiError::not_found(
            "not-found",
            "No such resource",
            format!(
                "/v1/regions/{} : city maps are /v1/regions/<CITY>.geojson",
                truncate(&file)
            ),
        ));
    };
    let map = current_map(&state)?;
    let m = map.map();
    let Some(city) = map.index.city_index(code) else {
        return Err(ApiError::not_found(
            "unknown-city",
            "Unknown city code",
            format!(
                "{:?} is not a city of map {}; cities: {}",
                truncate(code),
                m.content_hash,
                UnknownCity::of_map(m, code).known
            ),
        ));
    };
    // Cells and centroids; with `?traces=true`, the configured trace points too (sampled).
    let traces = q
        .traces
        .unwrap_or(false)
        .then(|| map.traces.get(city).map(Vec::as_slice).unwrap_or(&[]));
    let geojson = anyd_regions::geojson_of(
        &map.index,
        city,
        traces,
        anyd_regions::GeoJsonOptions::default(),
    )
    .map_err(|e| ApiError::internal(format!("exporting {code}: {e}")))?;
    let body = serde_json::to_vec(&geojson).map_err(|e| ApiError::internal(e.to_string()))?;
    Ok(([(header::CONTENT_TYPE, "application/geo+json")], body).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The prepared answer is the serde answer, byte for byte, for every region of the embedded
    /// map, with and without fallback, for awkward numbers.
    #[test]
    fn prepared_point_answers_match_serde() {
        let dir = anyd_io::default_data_dir();
        let map = anyd_regions::RegionMap::load(&dir.join("regions.json")).unwrap();
        let state = MapState::new(anyd_regions::RegionIndex::new(&map));
        let mut checked = 0;
        for (c, city) in map.cities.iter().enumerate() {
            for region in &city.regions {
                let r = map.region_index(&region.id).unwrap();
                for (lat, lon, d, fallback) in [
                    (25.7617, -80.1918, 1413.8449, false),
                    (-0.0, 1e-7, 0.0, true),
                    (89.999999999, -179.5, 123456789.125, false),
                ] {
                    let hit = RegionHit {
                        city: c,
                        region: r,
                        distance_m: d,
                        fallback,
                    };
                    let prepared = point_answer_json(&state, lat, lon, &hit);
                    let reference =
                        serde_json::to_vec(&PointAnswer::new(&state, lat, lon, &hit)).unwrap();
                    assert_eq!(
                        String::from_utf8(prepared).unwrap(),
                        String::from_utf8(reference).unwrap()
                    );
                    checked += 1;
                }
            }
        }
        // every region (the city-level ids are nobody's cell: a lookup never answers with one)
        let regions: usize = map.cities.iter().map(|c| c.regions.len()).sum();
        assert!(checked >= 3 * regions, "{checked}");
    }
}
