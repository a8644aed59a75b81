//! Where a frame was taken, resolved to the region it is conditioned on.

use anyd_regions::UnknownCity;

use super::super::extract::truncate;
use super::super::problem::ApiError;
use super::super::state::MapState;
use super::frame::Place;

/// The region a frame was conditioned on.
pub(super) struct UsedRegion {
    pub(super) id: String,
    pub(super) index: usize,
    pub(super) city: String,
    pub(super) source: &'static str,
    pub(super) distance_m: Option<f64>,
}

pub(super) fn resolve_region(
    map: &MapState,
    place: &Place,
    prefix: &str,
) -> Result<UsedRegion, ApiError> {
    match place {
        Place::Point {
            lat,
            lon,
            within_m,
            city,
        } => {
            // A city the map does not have is refused even when the point needs no fallback: the
            // document's frames name only the map's cities.
            if let Some(code) = city {
                if map.index.city_region(code).is_none() {
                    return Err(unknown_city(map, code, prefix));
                }
            }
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
    let hit = map
        .index
        .city_region(code)
        .ok_or_else(|| unknown_city(map, code, prefix))?;
    let source = map.index.city_source(&hit, gps_outside);
    Ok(UsedRegion {
        id: map.index.region_id(&hit).to_string(),
        index: hit.region,
        city: map.index.city_code(&hit).to_string(),
        source,
        distance_m: None,
    })
}

/// The problem of a frame whose `city` the map does not have.
fn unknown_city(map: &MapState, code: &str, prefix: &str) -> ApiError {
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
}
