//! The HTTP contract of `anyd serve`: a real server on a loopback port, real requests.

mod support;

use serde_json::{json, Value};
use support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn region_lookups_answer_with_city_region_distance_and_version() {
    let dir = tempfile::tempdir().unwrap();
    let map = example_map(dir.path());
    let server = start(config(map, dir.path().join("no-models"))).await;
    let base = format!("http://{}", server.addr);
    let version = anyd_regions::RegionMap::load(&dir.path().join("regions.json"))
        .unwrap()
        .content_hash;

    let a = get(&format!("{base}/v1/region?lat=25.86&lon=-80.2")).await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.content_type, "application/json");
    assert_eq!(a.json["city"], "MIA");
    assert_eq!(a.json["region"], "MIA-0");
    assert_eq!(a.json["region_index"], 0);
    assert_eq!(a.json["fallback"], false);
    assert_eq!(a.json["map_version"], version.as_str());
    let d = a.json["distance_m"].as_f64().unwrap();
    // 0.01° of latitude is about 1.11 km.
    assert!((1000.0..1250.0).contains(&d), "distance {d}");

    let a = get(&format!("{base}/v1/region?lat=25.69&lon=-80.26")).await;
    assert_eq!(a.json["region"], "MIA-1");
    assert_eq!(a.json["region_index"], 1);

    // Outside every city: 404 with a title saying so, naming the request in `instance`.
    let a = get(&format!("{base}/v1/region?lat=40.0&lon=-75.0")).await;
    assert_eq!(
        assert_problem(&a, 404),
        "Point is outside every city of the region map"
    );
    let id = a.headers["x-request-id"].to_str().unwrap();
    assert_eq!(a.json["instance"], format!("urn:anyd:request:{id}"));

    // ... unless a radius lets the nearest city answer: 25.45 is ~5.6 km south of Miami's extent.
    let a = get(&format!(
        "{base}/v1/region?lat=25.45&lon=-80.2&within_m=10000"
    ))
    .await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["fallback"], true);
    assert_eq!(a.json["city"], "MIA");
    let a = get(&format!(
        "{base}/v1/region?lat=25.45&lon=-80.2&within_m=1000"
    ))
    .await;
    assert_problem(&a, 404);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_coordinates_are_problems_naming_the_parameter() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(example_map(dir.path()), dir.path().join("none"))).await;
    let base = format!("http://{}", server.addr);
    let cases = [
        ("lat=91&lon=0", "lat is outside [-90, 90]"),
        ("lat=-90.5&lon=0", "lat is outside [-90, 90]"),
        ("lat=0&lon=180.01", "lon is outside [-180, 180]"),
        ("lat=NaN&lon=0", "lat is not a finite number"),
        ("lat=0&lon=inf", "lon is not a finite number"),
        ("lat=1e400&lon=0", "lat is not a finite number"),
        (
            "lat=25.8&lon=-80.2&within_m=-1",
            "within_m must be a distance in metres in [0, 20037508]",
        ),
    ];
    for (query, title) in cases {
        let a = get(&format!("{base}/v1/region?{query}")).await;
        assert_eq!(assert_problem(&a, 400), title, "{query}");
    }
    for query in ["lat=25.8", "lon=1", "lat=abc&lon=1", ""] {
        let a = get(&format!("{base}/v1/region?{query}")).await;
        assert_eq!(
            assert_problem(&a, 400),
            "Invalid query parameters",
            "{query}"
        );
        assert!(!a.json["detail"].as_str().unwrap().is_empty());
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batch_lookups_keep_order_in_both_input_forms() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(example_map(dir.path()), dir.path().join("none"));
    cfg.max_lookup_batch = 1000;
    let server = start(cfg).await;
    let url = format!("http://{}/v1/regions/lookup", server.addr);

    let points = json!([
        {"lat": 25.86, "lon": -80.2},
        {"lat": 40.0, "lon": -75.0},
        {"lat": 25.69, "lon": -80.26},
    ]);
    let a = post_json(&url, &points).await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["count"], 3);
    let r = a.json["results"].as_array().unwrap();
    assert_eq!(r[0]["region"], "MIA-0");
    assert!(r[1].is_null());
    assert_eq!(r[2]["region"], "MIA-1");

    let fc = json!({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": [-80.26, 25.69]}},
        {"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": [-80.2, 25.86]}},
    ]});
    let a = post_json(&url, &fc).await;
    let r = a.json["results"].as_array().unwrap();
    assert_eq!(r.len(), 2);
    assert_eq!(r[0]["region"], "MIA-1");
    assert_eq!(r[1]["region"], "MIA-0");

    // Many points: answers in order, one per point.
    let many: Vec<Value> = (0..1000)
        .map(|i| {
            if i % 2 == 0 {
                json!({"lat": 25.86, "lon": -80.2})
            } else {
                json!({"lat": 25.69, "lon": -80.26})
            }
        })
        .collect();
    let a = post_json(&url, &Value::Array(many)).await;
    let r = a.json["results"].as_array().unwrap();
    assert_eq!(r.len(), 1000);
    for (i, x) in r.iter().enumerate() {
        assert_eq!(x["region"], if i % 2 == 0 { "MIA-0" } else { "MIA-1" });
    }

    let too_many = Value::Array(vec![json!({"lat": 1.0, "lon": 1.0}); 1001]);
    let a = post_json(&url, &too_many).await;
    assert_eq!(assert_problem(&a, 413), "Batch too large");

    let a = post_json(
        &url,
        &json!([{"lat": 1, "lon": 2}, {"lat": 1, "lon": 2}, {"lat": "x", "lon": 2}]),
    )
    .await;
    assert_eq!(
        assert_problem(&a, 422),
        "points[2].lat is missing or not a number"
    );
    let a = post_json(&url, &json!([{"lat": 1, "lon": 2}, {"lat": 100, "lon": 2}])).await;
    assert_eq!(
        assert_problem(&a, 400),
        "points[1].lat is outside [-90, 90]"
    );
    let a = post_json(&url, &json!({"points": []})).await;
    assert_problem(&a, 422);
    let a = read(
        client()
            .post(&url)
            .header("content-type", "application/json")
            .body("[{\"lat\":")
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(assert_problem(&a, 400), "Request body is not valid JSON");
    let a = read(
        client()
            .post(&url)
            .header("content-type", "text/plain")
            .body("[]")
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(
        assert_problem(&a, 415),
        "Content-Type must be application/json"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_cities_and_geojson_are_served_and_names_never_reach_files() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(example_map(dir.path()), dir.path().join("none"))).await;
    let base = format!("http://{}", server.addr);
    let a = get(&format!("{base}/v1/regions")).await;
    assert_eq!(a.status, 200);
    assert_eq!(a.json["vocabulary"], json!(["MIA-0", "MIA-1"]));
    assert_eq!(a.json["cities"][0]["code"], "MIA");
    assert_eq!(a.json["cities"][0]["k"], 2);
    assert_eq!(a.json["cities"][0]["regions"][1]["index"], 1);

    let a = get(&format!("{base}/v1/regions/MIA.geojson")).await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.content_type, "application/geo+json");
    assert_eq!(a.json["type"], "FeatureCollection");
    let features = a.json["features"].as_array().unwrap();
    let centroids: Vec<&Value> = features
        .iter()
        .filter(|f| f["geometry"]["type"] == "Point")
        .collect();
    assert_eq!(centroids.len(), 2);
    // RFC 7946 order: [lon, lat].
    let cells: Vec<&Value> = features
        .iter()
        .filter(|f| f["geometry"]["type"] == "Polygon")
        .collect();
    assert_eq!(cells.len(), 2, "one cell per region");
    let mut cell_regions: Vec<&str> = cells
        .iter()
        .map(|f| f["properties"]["region"].as_str().unwrap())
        .collect();
    cell_regions.sort();
    assert_eq!(cell_regions, ["MIA-0", "MIA-1"]);
    let c0 = centroids
        .iter()
        .find(|f| f["properties"]["region"] == "MIA-0")
        .unwrap();
    assert_eq!(c0["geometry"]["coordinates"], json!([-80.2, 25.85]));

    for path in [
        "XXX.geojson",
        "..%2F..%2Fregions.json",
        "..%2Fregions.json.geojson",
        "%2Fetc%2Fpasswd.geojson",
        "MIA",
        "MIA.json",
    ] {
        let a = get(&format!("{base}/v1/regions/{path}")).await;
        assert_problem(&a, 404);
        assert!(
            !a.text.contains("schema"),
            "{path} leaked a file: {}",
            a.text
        );
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_routes_wrong_methods_and_large_bodies_are_problems() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(example_map(dir.path()), dir.path().join("none"));
    cfg.max_body_bytes = 4096;
    let server = start(cfg).await;
    let base = format!("http://{}", server.addr);
    assert_problem(&get(&format!("{base}/nope")).await, 404);
    assert_problem(&get(&format!("{base}/v1/admin/reload")).await, 404);
    let a = read(
        client()
            .delete(format!("{base}/v1/region"))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_problem(&a, 405);
    let a = get(&format!("{base}/v1/regions/lookup")).await;
    assert_problem(&a, 405);
    let big = Value::Array(vec![json!({"lat": 1.0, "lon": 1.0}); 1000]);
    let a = post_json(&format!("{base}/v1/regions/lookup"), &big).await;
    assert_eq!(assert_problem(&a, 413), "Request body too large");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_models_regions_serve_and_waypoints_say_why_not() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(
        example_map(dir.path()),
        dir.path().join("no-models"),
    ))
    .await;
    let base = format!("http://{}", server.addr);
    assert_eq!(get(&format!("{base}/healthz")).await.json["status"], "ok");
    let a = get(&format!("{base}/readyz")).await;
    assert_eq!(a.status, 503);
    assert_eq!(a.json["ready"], false);
    assert_eq!(a.json["map"]["loaded"], true);
    assert!(
        a.json["models"]["error"]
            .as_str()
            .unwrap()
            .contains("no-models"),
        "{}",
        a.text
    );
    let a = post_json(
        &format!("{base}/v1/waypoints"),
        &json!({"image": "AAAA", "speed": 1.0, "region": "MIA-0"}),
    )
    .await;
    assert_eq!(assert_problem(&a, 503), "No model ensemble is loaded");
    assert!(a.json["detail"].as_str().unwrap().contains("no-models"));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_map_is_reported_and_region_routes_answer_503() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(
        dir.path().join("absent.json"),
        dir.path().join("none"),
    ))
    .await;
    let base = format!("http://{}", server.addr);
    let a = get(&format!("{base}/readyz")).await;
    assert_eq!(a.status, 503);
    assert!(
        a.json["map"]["error"]
            .as_str()
            .unwrap()
            .contains("absent.json"),
        "{}",
        a.text
    );
    let a = get(&format!("{base}/v1/region?lat=25.8&lon=-80.2")).await;
    assert_eq!(assert_problem(&a, 503), "No region map is loaded");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_requests_per_route_and_lookups() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(example_map(dir.path()), dir.path().join("none"))).await;
    let base = format!("http://{}", server.addr);
    for _ in 0..3 {
        get(&format!("{base}/v1/region?lat=25.86&lon=-80.2")).await;
    }
    get(&format!("{base}/v1/region?lat=95&lon=-80.2")).await;
    post_json(
        &format!("{base}/v1/regions/lookup"),
        &json!([{"lat": 25.86, "lon": -80.2}, {"lat": 0, "lon": 0}]),
    )
    .await;
    let a = get(&format!("{base}/metrics")).await;
    assert_eq!(a.status, 200);
    assert!(a.content_type.starts_with("text/plain"));
    let m = &a.text;
    assert!(
        m.contains("anyd_http_requests_total{route=\"/v1/region\",status=\"200\"} 3"),
        "{m}"
    );
    assert!(
        m.contains("anyd_http_requests_total{route=\"/v1/region\",status=\"400\"} 1"),
        "{m}"
    );
    assert!(
        m.contains("anyd_http_request_duration_seconds_count{route=\"/v1/region\"} 4"),
        "{m}"
    );
    // 3 single hits + 2 batch points (the invalid request looked nothing up).
    assert!(m.contains("anyd_region_lookups_total 5"), "{m}");
    assert!(m.contains("anyd_region_lookup_misses_total 1"), "{m}");
    assert!(m.contains("# TYPE anyd_inference_batch_size histogram"));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_ids_are_echoed_or_made() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(example_map(dir.path()), dir.path().join("none"))).await;
    let url = format!("http://{}/healthz", server.addr);
    let a = read(
        client()
            .get(&url)
            .header("x-request-id", "abc-123")
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(a.headers["x-request-id"], "abc-123");
    // An id with odd characters is replaced, not echoed.
    let a = read(
        client()
            .get(&url)
            .header("x-request-id", "a b<script>")
            .send()
            .await
            .unwrap(),
    )
    .await;
    let made = a.headers["x-request-id"].to_str().unwrap().to_string();
    assert_ne!(made, "a b<script>");
    let b = get(&url).await;
    assert_ne!(b.headers["x-request-id"].to_str().unwrap(), made);
    server.shutdown().await.unwrap();
}
