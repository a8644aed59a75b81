//! `/openapi.json` matches the handlers: every documented path and method is requested (valid and
//! invalid inputs) and each answer's status and content type must be among the documented ones;
//! every route the router has is documented.

mod support;

use base64::Engine as _;
use serde_json::{json, Value};
use support::*;

/// Requests to send for one documented operation: (concrete path, content type, body).
fn samples(
    path: &str,
    method: &str,
    frame: &Value,
) -> Vec<(String, Option<&'static str>, Vec<u8>)> {
    let j = |v: Value| (Some("application/json"), serde_json::to_vec(&v).unwrap());
    let mut out: Vec<(String, Option<&'static str>, Vec<u8>)> = Vec::new();
    let mut add =
        |p: &str, (ct, body): (Option<&'static str>, Vec<u8>)| out.push((p.to_string(), ct, body));
    match (path, method) {
        ("/v1/region", "get") => {
            for q in [
                "lat=25.76&lon=-80.19",
                "lat=0&lon=0",
                "lat=91&lon=0",
                "lat=x",
                "lat=25.6&lon=-80.19&within_m=50000",
            ] {
                add(&format!("/v1/region?{q}"), (None, vec![]));
            }
        }
        ("/assets/{file}", "get") => {
            for f in [
                "app.js",
                "style.css",
                "leaflet.js",
                "leaflet.css",
                "config.json",
                "nope.txt",
            ] {
                add(&format!("/assets/{f}"), (None, vec![]));
            }
        }
        ("/v1/regions/{city}.geojson", "get") => {
            add("/v1/regions/MIA.geojson", (None, vec![]));
            add("/v1/regions/XXX.geojson", (None, vec![]));
        }
        ("/v1/regions/lookup", "post") => {
            add(
                path,
                j(json!([{"lat": 25.76, "lon": -80.19}, {"lat": 0, "lon": 0}])),
            );
            add(
                path,
                j(json!({"type": "FeatureCollection", "features": []})),
            );
            add(path, j(json!([{"lat": 95, "lon": 0}])));
            add(path, j(json!({"nope": 1})));
            add(path, j(Value::Array(vec![json!({"lat": 0, "lon": 0}); 11])));
            add(path, (Some("text/plain"), b"[]".to_vec()));
            add(path, (Some("application/json"), b"[{".to_vec()));
        }
        ("/v1/waypoints", "post") => {
            add(path, j(frame.clone()));
            let mut bad = frame.clone();
            bad["region"] = json!("NOPE-1");
            bad.as_object_mut().unwrap().remove("lat");
            bad.as_object_mut().unwrap().remove("lon");
            add(path, j(bad));
            add(
                path,
                j(json!({"image": "AAAA", "speed": 1, "lat": 95, "lon": 0})),
            );
            add(path, (Some("image/png"), vec![1, 2, 3]));
            add(path, (Some("application/json"), b"{".to_vec()));
        }
        ("/v1/waypoints/upload", "post") => {
            let png = base64::engine::general_purpose::STANDARD
                .decode(frame["image"].as_str().unwrap())
                .unwrap();
            add(
                path,
                form(&png, &[("speed", "3"), ("lat", "25.76"), ("lon", "-80.19")]),
            );
            add(path, form(&png, &[("speed", "3"), ("region", "MIA-1")]));
            add(
                path,
                form(&png, &[("speed", "3"), ("lat", "95"), ("lon", "0")]),
            );
            add(path, form(&png, &[("speed", "3")]));
            add(
                path,
                form(b"not an image", &[("speed", "3"), ("city", "MIA")]),
            );
            add(path, (Some(FORM), b"--nope".to_vec()));
            add(path, (Some("text/plain"), b"x".to_vec()));
        }
        ("/v1/waypoints/batch", "post") => {
            add(path, j(json!({"frames": [frame, frame]})));
            add(path, j(json!({"frames": vec![frame.clone(); 5]})));
            add(path, j(json!({"frames": []})));
            add(
                path,
                j(json!({"frames": [{"image": "AAAA", "speed": 1, "lat": 95, "lon": 0}]})),
            );
            add(path, (Some("text/plain"), b"{}".to_vec()));
            add(path, (Some("application/json"), b"nope".to_vec()));
        }
        ("/v1/admin/reload", "post") => {
            add(path, (None, vec![]));
        }
        (p, _) => add(p, (None, vec![])),
    }
    out
}

/// The content type of [`form`]'s bodies.
const FORM: &str = "multipart/form-data; boundary=anyd-test-boundary";

/// A multipart form of an `image` file part and text parts.
fn form(image: &[u8], fields: &[(&str, &str)]) -> (Option<&'static str>, Vec<u8>) {
    let mut body = Vec::new();
    for (name, value) in fields {
        body.extend_from_slice(
            format!("--anyd-test-boundary\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n")
                .as_bytes(),
        );
    }
    body.extend_from_slice(b"--anyd-test-boundary\r\nContent-Disposition: form-data; name=\"image\"; filename=\"f.png\"\r\nContent-Type: image/png\r\n\r\n");
    body.extend_from_slice(image);
    body.extend_from_slice(b"\r\n--anyd-test-boundary--\r\n");
    (Some(FORM), body)
}

fn media_matches(documented: &str, got: &str) -> bool {
    let got = got.split(';').next().unwrap_or("").trim();
    documented == got
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_documented_operation_answers_as_documented() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(fixture_map(dir.path()), fixtures_dir().join("models"));
    cfg.admin_token = Some("doc-token".into());
    cfg.max_lookup_batch = 10;
    cfg.max_frames_per_request = 4;
    // Not the default ONNX Runtime settings: the waypoint answers below show the ensemble
    // loads and runs with them.
    cfg.ensemble = anyd_pseudolabel::EnsembleOptions {
        ort_threads: Some(2),
        sequential_members: true,
        ort_spinning: true,
        graph_optimization: anyd_pseudolabel::GraphOptimization::Basic,
    };
    let server = start(cfg).await;
    let base = format!("http://{}", server.addr);
    let doc = get(&format!("{base}/openapi.json")).await;
    assert_eq!(doc.status, 200);
    assert_eq!(doc.json["openapi"], "3.1.0");

    let img = image::RgbImage::from_fn(32, 24, |x, y| image::Rgb([x as u8 * 8, y as u8 * 10, 40]));
    let mut png = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut png, image::ImageFormat::Png)
        .unwrap();
    let frame = json!({"image": base64::engine::general_purpose::STANDARD.encode(png.into_inner()), "speed": 3.0, "lat": 25.76, "lon": -80.19});

    let paths = doc.json["paths"].as_object().unwrap();
    let mut checked = 0;
    let mut statuses_seen = std::collections::BTreeSet::new();
    for (path, ops) in paths {
        for (method, op) in ops.as_object().unwrap() {
            let responses = op["responses"].as_object().unwrap();
            for (concrete, ct, body) in samples(path, method, &frame) {
                let m = reqwest::Method::from_bytes(method.to_uppercase().as_bytes()).unwrap();
                let mut r = client().request(m, format!("{base}{concrete}")).body(body);
                if let Some(ct) = ct {
                    r = r.header("content-type", ct);
                }
                let a = read(r.send().await.unwrap()).await;
                let status = a.status.to_string();
                let documented = responses.get(&status).unwrap_or_else(|| {
                    panic!(
                        "{method} {concrete} answered {status}, documented: {:?}; body {}",
                        responses.keys().collect::<Vec<_>>(),
                        a.text
                    )
                });
                let types: Vec<&String> = documented["content"]
                    .as_object()
                    .map(|c| c.keys().collect())
                    .unwrap_or_default();
                assert!(
                    types.iter().any(|t| media_matches(t, &a.content_type)),
                    "{method} {concrete} {status}: content type {:?} not among {types:?}",
                    a.content_type
                );
                statuses_seen.insert((path.clone(), status));
                checked += 1;
            }
        }
    }
    assert!(checked >= 30, "only {checked} requests checked");
    // The documented successes were all reached.
    for (path, ops) in paths {
        for (_, op) in ops.as_object().unwrap() {
            if op["responses"].get("200").is_some() && path != "/v1/admin/reload" {
                assert!(
                    statuses_seen.contains(&(path.clone(), "200".to_string())),
                    "{path}: 200 never reached"
                );
            }
        }
    }
    // Every route of the router is documented (the geojson route under its public spelling).
    for route in anyd::ROUTES {
        let documented = match route.template() {
            "/v1/regions/{file}" => "/v1/regions/{city}.geojson",
            r => r,
        };
        assert!(
            paths.contains_key(documented),
            "route {} is not in /openapi.json",
            route.template()
        );
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_an_admin_token_the_admin_route_is_neither_served_nor_documented() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(example_map(dir.path()), dir.path().join("none"))).await;
    let base = format!("http://{}", server.addr);
    let doc = get(&format!("{base}/openapi.json")).await;
    assert!(doc.json["paths"].get("/v1/admin/reload").is_none());
    let a = read(
        client()
            .post(format!("{base}/v1/admin/reload"))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_problem(&a, 404);
    server.shutdown().await.unwrap();
}

/// The one answer that is not a problem document: a request hyper cannot parse (here a bare
/// `GARBAGE` request line) never reaches axum, so hyper itself writes `400 Bad Request` with an
/// empty body and closes the connection (hyper 1 has no hook for that answer; see README, API
/// limits). What matters is that nothing else breaks: the server keeps serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_malformed_request_line_gets_hypers_bare_400_and_the_server_keeps_serving() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(example_map(dir.path()), dir.path().join("none"))).await;
    for garbage in [
        &b"GARBAGE\r\n\r\n"[..],
        b"GET /v1/region HTTP/9.9\r\n\r\n",
        b"\x00\x01\x02\xff\r\n\r\n",
    ] {
        let mut tcp = tokio::net::TcpStream::connect(server.addr).await.unwrap();
        tcp.write_all(garbage).await.unwrap();
        let mut answer = Vec::new();
        // hyper closes the connection after its answer, so reading to the end terminates.
        tokio::time::timeout(
            std::time::Duration::from_secs(10),
            tcp.read_to_end(&mut answer),
        )
        .await
        .expect("the server closes the connection")
        .unwrap();
        let text = String::from_utf8_lossy(&answer);
        assert!(
            text.starts_with("HTTP/1.1 400 Bad Request\r\n"),
            "{garbage:?} → {text:?}"
        );
        let (head, body) = text.split_once("\r\n\r\n").expect("a complete head");
        assert!(body.is_empty(), "hyper's answer has no body: {text:?}");
        assert!(
            !head.to_ascii_lowercase().contains("content-type"),
            "{text:?}"
        );
    }
    // Still serving, with problem documents for everything axum sees.
    let a = get(&format!("http://{}/v1/region?lat=95&lon=0", server.addr)).await;
    assert_problem(&a, 400);
    assert_eq!(
        get(&format!("http://{}/healthz", server.addr)).await.status,
        200
    );
    server.shutdown().await.unwrap();
}

/// The committed copy of the served document (default limits, admin route on).
const SNAPSHOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/snapshots/openapi.json");

/// `/openapi.json` byte for byte as committed: the document is built in code, so a refactoring
/// that changes a number's spelling (`90` vs `90.0`) or a key must show up here. After a change
/// meant to alter the document, rewrite the snapshot with
/// `UPDATE_SNAPSHOTS=1 cargo test -p anyd --test openapi` and review its diff.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_served_document_is_byte_identical_to_its_snapshot() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(example_map(dir.path()), dir.path().join("none"));
    cfg.admin_token = Some("doc-token".into());
    let server = start(cfg).await;
    let served = client()
        .get(format!("http://{}/openapi.json", server.addr))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    server.shutdown().await.unwrap();
    if std::env::var_os("UPDATE_SNAPSHOTS").is_some_and(|v| v == "1") {
        std::fs::create_dir_all(std::path::Path::new(SNAPSHOT).parent().unwrap()).unwrap();
        std::fs::write(SNAPSHOT, &served).unwrap();
        return;
    }
    let committed = std::fs::read(SNAPSHOT).unwrap_or_else(|e| {
        panic!(
            "{SNAPSHOT}: {e}; write it with `UPDATE_SNAPSHOTS=1 cargo test -p anyd --test openapi`"
        )
    });
    if served != committed {
        let at = served
            .iter()
            .zip(&committed)
            .position(|(a, b)| a != b)
            .unwrap_or(served.len().min(committed.len()));
        let around = |b: &[u8]| {
            String::from_utf8_lossy(&b[at.saturating_sub(80)..(at + 80).min(b.len())]).into_owned()
        };
        panic!(
            "/openapi.json differs from {SNAPSHOT} at byte {at} (served {} bytes, committed {}):\n  served:    …{}…\n  committed: …{}…\n\
             If the change is meant, rewrite the snapshot with `UPDATE_SNAPSHOTS=1 cargo test -p anyd --test openapi` and review its diff.",
            served.len(),
            committed.len(),
            around(&served),
            around(&committed),
        );
    }
}

/// The document names the places of the map being served: none without a map, the map's cities
/// and region ids once a reload has loaded one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_document_follows_the_loaded_map() {
    let dir = tempfile::tempdir().unwrap();
    let map = dir.path().join("regions.json");
    let mut cfg = config(map.clone(), dir.path().join("no-models"));
    cfg.admin_token = Some("doc-token".into());
    let server = start(cfg).await;
    let base = format!("http://{}", server.addr);
    let schemas = |doc: &Value| doc["components"]["schemas"].clone();
    let before = schemas(&get(&format!("{base}/openapi.json")).await.json);
    assert_eq!(before["City"]["type"], "string");
    assert!(before["City"].get("enum").is_none(), "{}", before["City"]);
    assert!(before["RegionId"].get("enum").is_none());

    example_map(dir.path());
    let reloaded = read(
        client()
            .post(format!("{base}/v1/admin/reload"))
            .bearer_auth("doc-token")
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(reloaded.status, 200, "{}", reloaded.text);
    let after = get(&format!("{base}/openapi.json")).await.json;
    let map = anyd_regions::RegionMap::load(&map).unwrap();
    assert_eq!(schemas(&after)["City"]["enum"], json!(["MIA"]));
    assert_eq!(schemas(&after)["RegionId"]["enum"], json!(map.vocabulary));
    assert_eq!(
        after["paths"]["/v1/regions/{city}.geojson"]["get"]["parameters"][0]["schema"]["enum"],
        json!(["MIA"])
    );
    server.shutdown().await.unwrap();
}
