//! Exports of maps clustered from the embedded real/simulated traces (`data/traces/`), K = 3 and
//! K = 10, like the paper's Miami/Washington figure. The pictures are written to
//! `$ANYD_EXPORT_OUT` (when set) so a person can look at them.

use anyd_regions::{
    cells_of, city_geojson, read_city, render_png, CityTable, Clusterer, GeoJsonOptions,
    GridKMeans, LatLon, LocalProjection, PngOptions, Region, RegionIndex, RegionMap,
    WeightedPoints,
};

/// A one-city map clustered from the city's embedded traces, and those trace points.
fn clustered(code: &str, k: usize) -> (RegionMap, Vec<LatLon>) {
    let data = anyd_io::default_data_dir();
    let table = CityTable::load(&data.join("cities.toml")).unwrap();
    let entry = table.get(code).unwrap();
    let traces = read_city(&data.join("traces"), entry).unwrap();
    assert!(traces.len() > 100, "{code}: {} points", traces.len());
    let proj = LocalProjection::new(entry.center);
    let xy: Vec<f64> = traces
        .points()
        .flat_map(|p| {
            let (x, y) = proj.to_xy(p.lat, p.lon);
            [x, y]
        })
        .collect();
    let fit = GridKMeans::default()
        .fit(&WeightedPoints::new(2, xy).unwrap(), k, 0)
        .unwrap();
    let mut map = RegionMap::example();
    let city = &mut map.cities[0];
    city.code = entry.code.clone();
    city.name = entry.name.clone();
    city.extent = entry.extent;
    city.origin = entry.center;
    city.k = k;
    city.regions = (0..k)
        .map(|j| {
            let c = fit.centroid(j);
            Region {
                id: format!("{code}-{j}"),
                parent: None,
                centroid: proj.to_latlon(c[0], c[1]),
                points: fit.sizes[j] as u64,
                sites: Vec::new(),
            }
        })
        .collect();
    map.vocabulary = city.regions.iter().map(|r| r.id.clone()).collect();
    map.seal();
    let points = traces
        .points()
        .map(|p| LatLon {
            lat: p.lat,
            lon: p.lon,
        })
        .collect();
    (map, points)
}

#[test]
fn real_traces_k3_and_k10_export_consistently() {
    let out = std::env::var_os("ANYD_EXPORT_OUT").map(std::path::PathBuf::from);
    for code in ["MIA", "WDC", "DEN"] {
        for k in [3, 10] {
            let (map, points) = clustered(code, k);
            let index = RegionIndex::new(&map);
            let cells = cells_of(&index, 0).unwrap();
            assert_eq!(cells.len(), k, "{code} K={k}");

            // Trace points in the GeoJSON are the points K-means assigned to each cluster: the
            // lookup's nearest centroid is K-means' assignment rule.
            let fc = city_geojson(&map, code, Some(&points), GeoJsonOptions::default()).unwrap();
            let counts: Vec<u64> = fc["features"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|f| f["properties"]["kind"] == "traces")
                .map(|f| f["properties"]["trace_points"].as_u64().unwrap())
                .collect();
            let sizes: Vec<u64> = map.cities[0].regions.iter().map(|r| r.points).collect();
            let total: u64 = counts.iter().sum();
            assert_eq!(total, points.len() as u64);
            for (got, want) in counts.iter().zip(&sizes) {
                // Points exactly on a boundary may go either way; allow a handful.
                assert!(
                    got.abs_diff(*want) <= 3,
                    "{code} K={k}: {counts:?} vs {sizes:?}"
                );
            }

            let png = render_png(&map, code, Some(&points), PngOptions { size_px: 800 }).unwrap();
            let image = image::load_from_memory(&png).unwrap();
            assert_eq!(
                (image.width() - PngOptions::FRAME_WIDTH)
                    .max(image.height() - PngOptions::FRAME_HEIGHT),
                800
            );
            if let Some(dir) = &out {
                std::fs::create_dir_all(dir).unwrap();
                std::fs::write(dir.join(format!("{code}-k{k}.png")), &png).unwrap();
                std::fs::write(dir.join(format!("{code}-k{k}.geojson")), fc.to_string()).unwrap();
            }
        }
    }
}
