//! A city's regions as an RFC 7946 GeoJSON FeatureCollection.

use serde_json::{json, Value};

use super::cells::{cells_of, RegionCell};
use super::{city_position, first_of_region, group_points, ExportError};
use crate::lookup::RegionIndex;
use crate::map::{LatLon, RegionMap};

/// What goes into the GeoJSON besides cells and centroids.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeoJsonOptions {
    /// At most this many trace points per region (an even stride through the region's points, so
    /// the sample keeps their spread); 0 leaves the trace points out.
    pub max_points_per_region: usize,
}

impl Default for GeoJsonOptions {
    fn default() -> Self {
        Self {
            max_points_per_region: 2_000,
        }
    }
}

/// The regions of city `code` as a FeatureCollection, positions `[lon, lat]` (RFC 7946):
/// - per region a lookup can return, a `Polygon` feature of its cell (one per centroid for a
///   region drawn with several, `Region::sites`; `kind: "cell"`; properties
///   `city`, `region`, `index`, `parent`, `depth`, `points`, `colour`, plus simplestyle `fill`,
///   `fill-opacity`, `stroke` so geojson.io and GitHub draw it in colour);
/// - per region (refined parents included), a `Point` feature at its centroid (`kind: "centroid"`);
/// - given `traces`, per region a `MultiPoint` of its trace points inside the extent
///   (`kind: "traces"`, `trace_points` = all of them, sampled to `max_points_per_region`).
///
/// ```
/// use anyd_regions::{city_geojson, GeoJsonOptions, LatLon, RegionMap};
/// let map = RegionMap::example();
/// let traces = [LatLon { lat: 25.9, lon: -80.2 }, LatLon { lat: 25.6, lon: -80.3 }];
/// let fc = city_geojson(&map, "MIA", Some(&traces), GeoJsonOptions::default()).unwrap();
/// assert_eq!(fc["type"], "FeatureCollection");
/// let kinds: Vec<&str> = fc["features"].as_array().unwrap().iter()
///     .map(|f| f["properties"]["kind"].as_str().unwrap()).collect();
/// assert_eq!(kinds, ["cell", "cell", "centroid", "centroid", "traces", "traces"]);
/// ```
pub fn city_geojson(
    map: &RegionMap,
    code: &str,
    traces: Option<&[LatLon]>,
    options: GeoJsonOptions,
) -> Result<Value, ExportError> {
    let city = city_position(map, code)?;
    let index = RegionIndex::new(map);
    geojson_of(&index, city, traces, options)
}

/// As [`city_geojson`], with an index already built and the city by position.
pub fn geojson_of(
    index: &RegionIndex,
    city: usize,
    traces: Option<&[LatLon]>,
    options: GeoJsonOptions,
) -> Result<Value, ExportError> {
    let cells = cells_of(index, city)?;
    let map = index.map();
    let c = &map.cities[city];
    let mut features = Vec::new();
    for cell in &cells {
        features.push(cell_feature(&c.code, cell));
    }
    let colour_of = |g: usize| cells.iter().find(|cell| cell.region == g).map(|c| c.colour);
    for &g in index.regions_of(city) {
        let id = &map.vocabulary[g];
        let Some(r) = c.regions.iter().find(|r| &r.id == id) else {
            continue;
        };
        let refined =
            colour_of(g).is_none() && c.regions.iter().any(|x| x.parent.as_ref() == Some(id));
        features.push(json!({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [r.centroid.lon, r.centroid.lat]},
            "properties": {
                "kind": "centroid",
                "city": c.code,
                "region": id,
                "index": g,
                "parent": r.parent,
                "refined": refined,
                "points": r.points,
                "colour": colour_of(g).map(|c| c.hex()),
            },
        }));
    }
    if let Some(points) = traces {
        let groups = group_points(index, city, &cells, points);
        for ((cell, group), first) in cells.iter().zip(&groups).zip(first_of_region(&cells)) {
            let shown = sample(group, options.max_points_per_region);
            // One feature per region: a region of several cells has its points in its first.
            if options.max_points_per_region == 0 || !first {
                continue;
            }
            features.push(json!({
                "type": "Feature",
                "geometry": {
                    "type": "MultiPoint",
                    "coordinates": shown.iter().map(|p| [p.lon, p.lat]).collect::<Vec<_>>(),
                },
                "properties": {
                    "kind": "traces",
                    "city": c.code,
                    "region": cell.id,
                    "index": cell.region,
                    "trace_points": group.len(),
                    "shown": shown.len(),
                    "colour": cell.colour.hex(),
                    "marker-color": cell.colour.hex(),
                },
            }));
        }
    }
    let e = c.extent;
    Ok(json!({
        "type": "FeatureCollection",
        "bbox": [e.west, e.south, e.east, e.north],
        "features": features,
    }))
}

fn cell_feature(code: &str, cell: &RegionCell) -> Value {
    let ring: Vec<[f64; 2]> = cell
        .polygon
        .exterior()
        .coords()
        .map(|c| [c.x, c.y])
        .collect();
    json!({
        "type": "Feature",
        "geometry": {"type": "Polygon", "coordinates": [ring]},
        "properties": {
            "kind": "cell",
            "city": code,
            "region": cell.id,
            "index": cell.region,
            "parent": cell.parent,
            "depth": cell.depth,
            "points": cell.points,
            "colour": cell.colour.hex(),
            "fill": cell.colour.hex(),
            "fill-opacity": 0.35,
            "stroke": "#333333",
        },
    })
}

/// At most `cap` points at an even stride (deterministic, keeps the spread of the points).
fn sample(points: &[LatLon], cap: usize) -> Vec<LatLon> {
    if cap == 0 {
        return Vec::new();
    }
    if points.len() <= cap {
        return points.to_vec();
    }
    (0..cap).map(|i| points[i * points.len() / cap]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_keeps_the_cap_and_the_order() {
        let points: Vec<LatLon> = (0..10)
            .map(|i| LatLon {
                lat: i as f64,
                lon: 0.0,
            })
            .collect();
        let s = sample(&points, 4);
        assert_eq!(
            s.iter().map(|p| p.lat).collect::<Vec<_>>(),
            [0.0, 2.0, 5.0, 7.0]
        );
        assert_eq!(sample(&points, 20).len(), 10);
        assert!(sample(&points, 0).is_empty());
    }
}
