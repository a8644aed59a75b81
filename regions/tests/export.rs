//! Region cells, GeoJSON and PNG exports against maps of the real city table (`data/cities.toml`)
//! with deterministic synthetic centroids: validity (RFC 7946), exact tiling of the extent, and
//! agreement of every cell with what `RegionIndex` returns.

use anyd_regions::{
    city_cells, city_geojson, render_png, CityTable, ExportError, GeoJsonOptions, LatLon,
    PngOptions, Region, RegionIndex, RegionMap,
};
use geo::{Area, BooleanOps, Contains, Point};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde_json::Value;

/// All cities of the city table with `k` regions each at random positions inside the extent;
/// `refine` also splits the first region of each city into 3 children, one of them into 2.
fn table_map(k: usize, refine: bool, seed: u64) -> RegionMap {
    let table = CityTable::load(&anyd_io::default_data_dir().join("cities.toml")).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut map = RegionMap::example();
    map.cities.clear();
    map.vocabulary.clear();
    let template = RegionMap::example().cities.remove(0);
    for entry in &table.cities {
        let e = entry.extent;
        let point = |rng: &mut Xoshiro256PlusPlus| LatLon {
            lat: rng.gen_range(e.south..e.north),
            lon: rng.gen_range(e.west..e.east),
        };
        let mut regions: Vec<Region> = (0..k)
            .map(|i| Region {
                id: format!("{}-{i}", entry.code),
                parent: None,
                centroid: point(&mut rng),
                points: 100 + i as u64,
                sites: Vec::new(),
            })
            .collect();
        if refine {
            let parent = regions[0].id.clone();
            for j in 0..3 {
                regions.push(Region {
                    id: format!("{parent}.{j}"),
                    parent: Some(parent.clone()),
                    centroid: point(&mut rng),
                    points: 10,
                    sites: Vec::new(),
                });
            }
            for j in 0..2 {
                regions.push(Region {
                    id: format!("{parent}.1.{j}"),
                    parent: Some(format!("{parent}.1")),
                    centroid: point(&mut rng),
                    points: 5,
                    sites: Vec::new(),
                });
            }
        }
        map.vocabulary.extend(regions.iter().map(|r| r.id.clone()));
        let mut city = template.clone();
        city.code = entry.code.clone();
        city.name = entry.name.clone();
        city.extent = e;
        city.origin = entry.center;
        city.k = k;
        city.regions = regions;
        map.cities.push(city);
    }
    map.seal();
    map
}

fn extent_area(map: &RegionMap, code: &str) -> f64 {
    let e = map.city(code).unwrap().extent;
    (e.east - e.west) * (e.north - e.south)
}

/// Shoelace area of a GeoJSON ring (positive = counter-clockwise in lon/lat).
fn ring_signed_area(ring: &[Value]) -> f64 {
    let pts: Vec<(f64, f64)> = ring
        .iter()
        .map(|p| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
        .collect();
    pts.windows(2)
        .map(|w| w[0].0 * w[1].1 - w[1].0 * w[0].1)
        .sum::<f64>()
        / 2.0
}

fn check_position(p: &Value) {
    let p = p.as_array().expect("position is an array");
    assert_eq!(p.len(), 2, "{p:?}");
    let (lon, lat) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
    assert!((-180.0..=180.0).contains(&lon), "lon {lon}");
    assert!((-90.0..=90.0).contains(&lat), "lat {lat}");
}

/// RFC 7946 checks of a FeatureCollection read back from its text; returns the cell areas.
fn check_geojson(text: &str) -> Vec<f64> {
    let fc: Value = serde_json::from_str(text).unwrap();
    assert_eq!(fc["type"], "FeatureCollection");
    let mut areas = Vec::new();
    for f in fc["features"].as_array().unwrap() {
        assert_eq!(f["type"], "Feature");
        assert!(f["properties"].is_object());
        let g = &f["geometry"];
        match g["type"].as_str().unwrap() {
            "Polygon" => {
                let rings = g["coordinates"].as_array().unwrap();
                assert_eq!(rings.len(), 1, "cells have no holes");
                let ring = rings[0].as_array().unwrap();
                assert!(ring.len() >= 4, "a closed ring has >= 4 positions");
                assert_eq!(ring.first(), ring.last(), "ring is closed");
                ring.iter().for_each(check_position);
                let a = ring_signed_area(ring);
                assert!(a > 0.0, "exterior ring must be counter-clockwise: {a}");
                assert_eq!(f["properties"]["kind"], "cell");
                areas.push(a);
            }
            "Point" => check_position(&g["coordinates"]),
            "MultiPoint" => g["coordinates"]
                .as_array()
                .unwrap()
                .iter()
                .for_each(check_position),
            other => panic!("unexpected geometry {other}"),
        }
    }
    areas
}

#[test]
fn geojson_is_valid_and_cells_tile_the_extent() {
    for (k, refine) in [(3, false), (10, false), (10, true)] {
        let map = table_map(k, refine, 7);
        for city in &map.cities {
            let fc = city_geojson(&map, &city.code, None, GeoJsonOptions::default()).unwrap();
            let areas = check_geojson(&serde_json::to_string(&fc).unwrap());
            let leaves = if refine { k - 1 + 4 } else { k };
            assert!(
                areas.len() <= leaves && areas.len() >= 2,
                "{}: {}",
                city.code,
                areas.len()
            );
            let total: f64 = areas.iter().sum();
            let want = extent_area(&map, &city.code);
            assert!(
                ((total - want) / want).abs() < 1e-6,
                "{} K={k}: cells cover {total}, extent {want}",
                city.code
            );
            let bbox: Vec<f64> = fc["bbox"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let e = city.extent;
            assert_eq!(bbox, [e.west, e.south, e.east, e.north]);
        }
    }
}

#[test]
fn cells_are_disjoint() {
    let map = table_map(10, true, 11);
    for code in ["MIA", "WDC", "SGP"] {
        let cells = city_cells(&map, code).unwrap();
        let want = extent_area(&map, code);
        for (i, a) in cells.iter().enumerate() {
            for b in &cells[i + 1..] {
                let overlap = a.polygon.intersection(&b.polygon).unsigned_area();
                assert!(overlap < 1e-9 * want, "{} ∩ {}: {overlap}", a.id, b.id);
            }
        }
    }
}

#[test]
fn the_cell_containing_a_point_is_the_region_lookup_returns() {
    let map = table_map(10, true, 3);
    let index = RegionIndex::new(&map);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(99);
    let mut checked = 0;
    for (ci, city) in map.cities.iter().enumerate() {
        let cells = city_cells(&map, &city.code).unwrap();
        let e = city.extent;
        for _ in 0..2_000 {
            let (lat, lon) = (
                rng.gen_range(e.south..e.north),
                rng.gen_range(e.west..e.east),
            );
            let containing: Vec<_> = cells
                .iter()
                .filter(|c| c.polygon.contains(&Point::new(lon, lat)))
                .collect();
            // Points exactly on a border belong to no cell's interior; random points never are.
            assert_eq!(containing.len(), 1, "{} ({lat}, {lon})", city.code);
            let hit = index.lookup_in_city(ci, lat, lon).unwrap();
            assert_eq!(
                containing[0].region, hit.region,
                "{} ({lat}, {lon})",
                city.code
            );
            // Where this city wins the point, the plain lookup agrees too.
            let plain = index.lookup(lat, lon).unwrap();
            if plain.city == ci {
                assert_eq!(plain.region, hit.region);
            }
            checked += 1;
        }
    }
    assert_eq!(checked, 2_000 * map.cities.len());
}

#[test]
fn refined_parents_have_centroids_but_no_cells() {
    let map = table_map(4, true, 5);
    let fc = city_geojson(&map, "MIA", None, GeoJsonOptions::default()).unwrap();
    let features = fc["features"].as_array().unwrap();
    let cells: Vec<&str> = features
        .iter()
        .filter(|f| f["properties"]["kind"] == "cell")
        .map(|f| f["properties"]["region"].as_str().unwrap())
        .collect();
    assert!(!cells.contains(&"MIA-0") && !cells.contains(&"MIA-0.1"));
    let centroids = features
        .iter()
        .filter(|f| f["properties"]["kind"] == "centroid")
        .count();
    assert_eq!(centroids, 4 + 5);
    for f in features
        .iter()
        .filter(|f| f["properties"]["kind"] == "cell")
    {
        let id = f["properties"]["region"].as_str().unwrap();
        let depth = f["properties"]["depth"].as_u64().unwrap();
        assert_eq!(depth as usize, id.matches('.').count(), "{id}");
    }
}

#[test]
fn trace_points_are_grouped_by_region_and_capped() {
    let map = table_map(3, false, 1);
    let city = map.city("MIA").unwrap();
    let e = city.extent;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2);
    let mut points: Vec<LatLon> = (0..5_000)
        .map(|_| LatLon {
            lat: rng.gen_range(e.south..e.north),
            lon: rng.gen_range(e.west..e.east),
        })
        .collect();
    points.push(LatLon {
        lat: 40.0,
        lon: -74.0,
    }); // outside: dropped
    points.push(LatLon {
        lat: f64::NAN,
        lon: 0.0,
    }); // invalid: dropped
    let cap = 500;
    let fc = city_geojson(
        &map,
        "MIA",
        Some(&points),
        GeoJsonOptions {
            max_points_per_region: cap,
        },
    )
    .unwrap();
    check_geojson(&fc.to_string());
    let index = RegionIndex::new(&map);
    let traces: Vec<&Value> = fc["features"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["properties"]["kind"] == "traces")
        .collect();
    assert_eq!(traces.len(), 3);
    let mut total = 0;
    for t in traces {
        let shown = t["geometry"]["coordinates"].as_array().unwrap();
        let all = t["properties"]["trace_points"].as_u64().unwrap() as usize;
        assert_eq!(shown.len(), all.min(cap));
        assert_eq!(
            t["properties"]["shown"].as_u64().unwrap() as usize,
            shown.len()
        );
        total += all;
        let region = t["properties"]["index"].as_u64().unwrap() as usize;
        for p in shown {
            let (lon, lat) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
            assert_eq!(index.lookup_in_city(2, lat, lon).unwrap().region, region);
        }
    }
    assert_eq!(total, 5_000);
}

#[test]
fn png_has_the_right_size_aspect_a_colour_per_cell_and_its_text() {
    for k in [3, 10] {
        let map = table_map(k, false, 21);
        let city = map.city("WDC").unwrap();
        let size = 600;
        let png = render_png(&map, "WDC", None, PngOptions { size_px: size }).unwrap();
        let image = image::load_from_memory(&png).unwrap().to_rgb8();
        // The longer side of the plotting area is `size`; axes, title and legend frame it.
        let (w, h) = (
            (image.width() - PngOptions::FRAME_WIDTH) as f64,
            (image.height() - PngOptions::FRAME_HEIGHT) as f64,
        );
        assert_eq!(w.max(h), size as f64);
        let proj = anyd_regions::LocalProjection::new(city.origin);
        let e = city.extent;
        let (x0, y0) = proj.to_xy(e.south, e.west);
        let (x1, y1) = proj.to_xy(e.north, e.east);
        let aspect_m = (x1 - x0) / (y1 - y0);
        assert!(
            (w / h - aspect_m).abs() < 0.01,
            "aspect {} vs {aspect_m}",
            w / h
        );

        // Every cell's translucent fill colour (alpha 80 over white) appears in the picture.
        let pixels: std::collections::HashSet<(u8, u8, u8)> =
            image.pixels().map(|p| (p.0[0], p.0[1], p.0[2])).collect();
        let cells = city_cells(&map, "WDC").unwrap();
        assert_eq!(cells.len(), k);
        for cell in &cells {
            let blend = |c: u8| (c as f64 * 80.0 / 255.0 + 255.0 * (1.0 - 80.0 / 255.0)).round();
            let want = (
                blend(cell.colour.0),
                blend(cell.colour.1),
                blend(cell.colour.2),
            );
            let found = pixels.iter().any(|&(r, g, b)| {
                (r as f64 - want.0).abs() <= 2.0
                    && (g as f64 - want.1).abs() <= 2.0
                    && (b as f64 - want.2).abs() <= 2.0
            });
            assert!(
                found,
                "K={k}: fill of {} ({:?}) not drawn",
                cell.id, cell.colour
            );
        }
        assert!(pixels.len() > 2 * k, "{} distinct colours", pixels.len());
        // Text: the title above the plot, the axis descriptions, the legend column.
        let dark = |x0: u32, y0: u32, x1: u32, y1: u32| {
            (y0..y1)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|&(x, y)| image.get_pixel(x, y).0.iter().all(|&c| c < 90))
                .count()
        };
        let (iw, ih) = (image.width(), image.height());
        assert!(dark(0, 0, iw - 250, 40) > 200, "no title");
        assert!(
            dark(0, ih - 30, iw - 250, ih) > 100,
            "no x axis description"
        );
        assert!(
            dark(iw - 250, 40, iw, 40 + 22 * k as u32) > 100 * k,
            "no legend rows"
        );
    }
}

#[test]
fn bad_inputs_get_errors_that_name_them() {
    let map = table_map(3, false, 1);
    let err = city_geojson(&map, "XYZ", None, GeoJsonOptions::default()).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.starts_with("unknown city \"XYZ\": the map has PIT, WDC, MIA"),
        "{msg}"
    );
    assert!(matches!(
        render_png(&map, "MIA", None, PngOptions { size_px: 100_000 }),
        Err(ExportError::Size { size: 100_000, .. })
    ));
    let mut empty = map.clone();
    empty.cities[2].regions.clear();
    assert!(matches!(
        city_cells(&empty, "MIA"),
        Err(ExportError::NoRegions { .. })
    ));
    let mut bad = map.clone();
    bad.cities[2].extent.west = f64::NAN;
    let err = city_cells(&bad, "MIA").unwrap_err().to_string();
    assert!(err.contains("city MIA: extent"), "{err}");
}
