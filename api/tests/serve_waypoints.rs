//! `POST /v1/waypoints[/batch]` on the pseudo-labeller's tiny fixture ensemble, through a real
//! server and a real ONNX Runtime; answers are checked against the ensemble called directly.

mod support;

use anyd_pseudolabel::{Ensemble, FrameInput};
use base64::Engine as _;
use serde_json::{json, Value};
use support::*;

fn fixture_config(dir: &std::path::Path) -> anyd::ServeConfig {
    let mut c = config(fixture_map(dir), fixture_models());
    c.max_image_bytes = 64 * 1024;
    c.max_frames_per_request = 4;
    c.max_wait_ms = 20;
    c
}

/// A test picture: a colour gradient, so that the model's per-channel means depend on it.
fn picture(w: u32, h: u32, seed: u8, format: image::ImageFormat) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 7) as u8 ^ seed, (y * 5) as u8, seed.wrapping_mul(3)])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut out, format)
        .unwrap();
    out.into_inner()
}

fn b64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// What the ensemble says for an image, called directly (the oracle).
fn direct(bytes: &[u8], speed: f32, region: i64) -> anyd_pseudolabel::FrameStats {
    direct_with(bytes, speed, region, anyd_pseudolabel::JpegDecoding::Exact)
}

/// [`direct`] with the given JPEG decoding.
fn direct_with(
    bytes: &[u8],
    speed: f32,
    region: i64,
    decoding: anyd_pseudolabel::JpegDecoding,
) -> anyd_pseudolabel::FrameStats {
    anyd_pseudolabel::init_runtime().expect("ONNX Runtime (scripts/setup.sh)");
    let e = Ensemble::from_toml(&fixtures_dir().join("models/ensemble.toml")).unwrap();
    // The pseudo-labeller's own decoder: the server must give the models the same pixels.
    let (h, w) = e.spec().input_size;
    let rgb = match decoding {
        anyd_pseudolabel::JpegDecoding::Exact => anyd_pseudolabel::decode(bytes),
        anyd_pseudolabel::JpegDecoding::Draft => {
            anyd_pseudolabel::decode_draft(bytes, usize::MAX, (w, h))
        }
    };
    let pixels = anyd_pseudolabel::model_input(&rgb.unwrap(), (h, w));
    e.predict(&[FrameInput {
        pixels,
        speed,
        region,
    }])
    .unwrap()
    .remove(0)
}

fn assert_matches(answer: &Value, expected: &anyd_pseudolabel::FrameStats) {
    for (b, name) in ["left", "forward", "right"].iter().enumerate() {
        let got = &answer["branches"][name];
        let want = &expected.branches[b];
        for t in 0..5 {
            for k in 0..2 {
                let g = got["waypoints"][t][k].as_f64().unwrap();
                assert!(
                    (g - f64::from(want.mean[t][k])).abs() < 1e-5,
                    "{name}[{t}][{k}]: {g} vs {}",
                    want.mean[t][k]
                );
            }
            let v = got["variance"][t].as_f64().unwrap();
            assert!((v - f64::from(want.variance[t])).abs() < 1e-5);
        }
        assert!((got["score"].as_f64().unwrap() - f64::from(want.score)).abs() < 1e-5);
        assert!(
            (got["max_variance"].as_f64().unwrap() - f64::from(want.max_variance)).abs() < 1e-5
        );
        assert_eq!(got["passes_filter"], want.score <= 0.5);
    }
}

fn multipart(parts: &[(&str, &[u8])], boundary: &str) -> Vec<u8> {
    let mut body = Vec::new();
    for (name, value) in parts {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        if *name == "image" {
            body.extend_from_slice(b"Content-Disposition: form-data; name=\"image\"; filename=\"f.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n");
        } else {
            body.extend_from_slice(
                format!("Content-Disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes(),
            );
        }
        body.extend_from_slice(value);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    body
}

async fn post_multipart(url: &str, body: Vec<u8>, boundary: &str) -> Answer {
    read(
        client()
            .post(url)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await
            .unwrap(),
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_frame_as_json_or_multipart_gets_the_ensemble_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(fixture_config(dir.path())).await;
    let url = format!("http://{}/v1/waypoints", server.addr);
    let jpeg = picture(64, 48, 11, image::ImageFormat::Jpeg);

    // lat/lon in MIA-1 (centroid 25.79, -80.19): region index 1.
    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 6.5, "command": "left", "lat": 25.8, "lon": -80.19}),
    )
    .await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["region"]["id"], "MIA-1");
    assert_eq!(a.json["region"]["index"], 1);
    assert_eq!(a.json["region"]["source"], "lookup");
    assert_eq!(a.json["command"], "left");
    assert_eq!(a.json["filter_max_variance"], 0.5);
    assert_eq!(a.json["models"]["members"].as_array().unwrap().len(), 3);
    assert!(a.json["models"]["members"][0]["sha256"]
        .as_str()
        .unwrap()
        .starts_with("sha256:"));
    let expected = direct(&jpeg, 6.5, 1);
    assert_matches(&a.json, &expected);
    assert_eq!(a.json["passes_filter"], expected.branches[0].score <= 0.5);

    // The same frame as multipart, with a region id instead of a point.
    let png = picture(40, 30, 99, image::ImageFormat::Png);
    let body = multipart(
        &[("image", &png), ("speed", b"3"), ("region", b"PIT-0")],
        "XyZ",
    );
    let a = post_multipart(&url, body, "XyZ").await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["region"]["id"], "PIT-0");
    assert_eq!(a.json["region"]["index"], 2);
    assert_eq!(a.json["region"]["source"], "request");
    assert!(a.json["command"].is_null());
    assert_matches(&a.json, &direct(&png, 3.0, 2));
    server.shutdown().await.unwrap();
}

/// `jpeg_decoding = "draft"`: a JPEG four times the model input gets the pixels of
/// `pixels::decode_draft`, so the answer is the ensemble on those (and not the exact one).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn draft_decoding_serves_the_draft_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = fixture_config(dir.path());
    config.decode.jpeg_decoding = anyd_pseudolabel::JpegDecoding::Draft;
    let server = start(config).await;
    let url = format!("http://{}/v1/waypoints", server.addr);
    let jpeg = picture(96, 64, 23, image::ImageFormat::Jpeg);
    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 4.0, "region": "PIT-0"}),
    )
    .await;
    assert_eq!(a.status, 200, "{}", a.text);
    let draft = direct_with(&jpeg, 4.0, 2, anyd_pseudolabel::JpegDecoding::Draft);
    assert_matches(&a.json, &draft);
    let exact = direct(&jpeg, 4.0, 2);
    assert_ne!(draft.branches[0].mean, exact.branches[0].mean);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batches_answer_in_order_and_concurrent_frames_share_inference_calls() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(fixture_config(dir.path())).await;
    let base = format!("http://{}", server.addr);
    let images: Vec<Vec<u8>> = (0..4)
        .map(|i| picture(32, 24, i * 40, image::ImageFormat::Png))
        .collect();
    let regions = ["MIA-0", "PIT-1", "MIA-1", "PIT-0"];
    let frames: Vec<Value> = images
        .iter()
        .zip(regions)
        .map(|(img, r)| json!({"image": b64(img), "speed": 4.0, "region": r, "command": "forward"}))
        .collect();
    let a = post_json(
        &format!("{base}/v1/waypoints/batch"),
        &json!({"frames": frames}),
    )
    .await;
    assert_eq!(a.status, 200, "{}", a.text);
    let results = a.json["results"].as_array().unwrap();
    assert_eq!(results.len(), 4);
    for (i, r) in results.iter().enumerate() {
        assert_eq!(r["region"]["id"], regions[i]);
        let index = [0, 3, 1, 2][i];
        assert_matches(r, &direct(&images[i], 4.0, index));
    }
    let five: Vec<Value> = (0..5).map(|_| frames[0].clone()).collect();
    let a = post_json(
        &format!("{base}/v1/waypoints/batch"),
        &json!({"frames": five}),
    )
    .await;
    assert_eq!(assert_problem(&a, 413), "Batch too large");
    let a = post_json(
        &format!("{base}/v1/waypoints/batch"),
        &json!({"frames": [frames[0], {"speed": 1, "region": "MIA-0"}]}),
    )
    .await;
    assert_eq!(assert_problem(&a, 422), "frames[1].image is missing");

    // 32 clients at once: every answer right, and fewer ONNX Runtime calls than frames.
    let before = get(&format!("{base}/metrics")).await.text;
    let calls_before = metric(&before, "anyd_inference_batch_size_count");
    let url = format!("{base}/v1/waypoints");
    let body = json!({"image": b64(&images[1]), "speed": 4.0, "region": "PIT-1"});
    let tasks: Vec<_> = (0..32)
        .map(|_| {
            let (url, body) = (url.clone(), body.clone());
            tokio::spawn(async move { post_json(&url, &body).await })
        })
        .collect();
    let expected = direct(&images[1], 4.0, 3);
    for t in tasks {
        let a = t.await.unwrap();
        assert_eq!(a.status, 200, "{}", a.text);
        assert_matches(&a.json, &expected);
    }
    let after = get(&format!("{base}/metrics")).await.text;
    let calls = metric(&after, "anyd_inference_batch_size_count") - calls_before;
    assert!(
        calls < 32.0,
        "32 concurrent frames took {calls} inference calls"
    );
    assert!(metric(&after, "anyd_frames_predicted_total") >= 36.0);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_frames_are_problems_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(fixture_config(dir.path())).await;
    let url = format!("http://{}/v1/waypoints", server.addr);
    let img = b64(&picture(32, 24, 1, image::ImageFormat::Png));
    let cases: Vec<(Value, u16, &str)> = vec![
        (
            json!({"image": img, "speed": 1, "region": "ZZZ-9"}),
            422,
            "region is not an id of the region map",
        ),
        (
            json!({"image": b64(b"GIF89a not really"), "speed": 1, "region": "MIA-0"}),
            422,
            "image is not a decodable JPEG or PNG",
        ),
        (
            json!({"image": b64(&[0x89, b'P', b'N', b'G', 13, 10, 26, 10, 0, 0]), "speed": 1, "region": "MIA-0"}),
            422,
            "image is not a decodable JPEG or PNG",
        ),
        (
            json!({"image": "%%%", "speed": 1, "region": "MIA-0"}),
            422,
            "image is not valid base64",
        ),
        (
            json!({"image": b64(&vec![0u8; 100_000]), "speed": 1, "region": "MIA-0"}),
            413,
            "image is too large",
        ),
        (
            json!({"image": img, "region": "MIA-0"}),
            422,
            "speed is missing",
        ),
        (
            json!({"image": img, "speed": -2, "region": "MIA-0"}),
            422,
            "speed is outside [0, 100] m/s",
        ),
        (
            json!({"image": img, "speed": 1, "command": "back", "region": "MIA-0"}),
            422,
            "command is not one of left, forward, right",
        ),
        (
            json!({"image": img, "speed": 1}),
            422,
            "lat/lon, city or region is missing",
        ),
        (
            json!({"image": img, "speed": 1, "lat": 25.8, "lon": -80.19, "region": "MIA-0"}),
            422,
            "give either lat/lon (and city) or region, not both",
        ),
        (
            json!({"image": img, "speed": 1, "lat": 95, "lon": 0}),
            400,
            "lat is outside [-90, 90]",
        ),
        (
            json!({"image": img, "speed": 1, "lat": 0, "lon": 0}),
            422,
            "lat/lon is outside every city of the region map",
        ),
        (
            json!({"image": img, "speed": "fast", "region": "MIA-0"}),
            422,
            "Request body has missing or wrongly typed fields",
        ),
        (
            json!({"image": img, "speed": 1, "region": "MIA-0", "extra": 1}),
            422,
            "Request body has missing or wrongly typed fields",
        ),
        (
            json!([1, 2]),
            422,
            "Request body has missing or wrongly typed fields",
        ),
    ];
    for (body, status, title) in cases {
        let a = post_json(&url, &body).await;
        assert_eq!(assert_problem(&a, status), title, "{}", a.text);
    }
    let a = read(
        client()
            .post(&url)
            .header("content-type", "image/jpeg")
            .body(vec![0xff, 0xd8])
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(
        assert_problem(&a, 415),
        "Content-Type must be multipart/form-data or application/json"
    );
    // Truncated multipart: the closing boundary never comes.
    let mut body = multipart(
        &[
            ("speed", b"1"),
            ("region", b"MIA-0"),
            ("image", &picture(32, 24, 1, image::ImageFormat::Png)),
        ],
        "B0",
    );
    body.truncate(body.len() - 40);
    let a = post_multipart(&url, body, "B0").await;
    assert_eq!(assert_problem(&a, 400), "Multipart body could not be read");
    let a = post_multipart(
        &url,
        multipart(&[("speed", b"1"), ("region", b"MIA-0")], "B1"),
        "B1",
    )
    .await;
    assert_eq!(assert_problem(&a, 422), "image is missing");
    let png = picture(8, 8, 3, image::ImageFormat::Png);
    let a = post_multipart(
        &url,
        multipart(
            &[("image", &png), ("speed", b"x"), ("region", b"MIA-0")],
            "B2",
        ),
        "B2",
    )
    .await;
    assert_eq!(assert_problem(&a, 422), "speed is not a number");
    let big = vec![7u8; 70_000];
    let a = post_multipart(
        &url,
        multipart(
            &[("image", &big), ("speed", b"1"), ("region", b"MIA-0")],
            "B3",
        ),
        "B3",
    )
    .await;
    assert_eq!(assert_problem(&a, 413), "image is too large");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn models_for_another_map_are_refused_and_say_why() {
    let dir = tempfile::tempdir().unwrap();
    // The regions crate's example map has vocabulary [MIA-0, MIA-1]; the fixtures have four ids.
    let server = start(config(example_map(dir.path()), fixture_models())).await;
    let a = get(&format!("http://{}/readyz", server.addr)).await;
    assert_eq!(a.status, 503);
    assert_eq!(a.json["map"]["loaded"], true);
    assert!(
        a.json["models"]["error"]
            .as_str()
            .unwrap()
            .contains("vocabulary"),
        "{}",
        a.text
    );
    server.shutdown().await.unwrap();
}

/// A frame with a city and no GPS is conditioned on the city-level id (the models were trained
/// on it by region dropout); GPS outside every city falls back to it when the city is given.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn city_only_frames_use_the_city_level_id() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(fixture_config(dir.path())).await;
    let url = format!("http://{}/v1/waypoints", server.addr);
    let jpeg = picture(64, 48, 5, image::ImageFormat::Jpeg);

    // The fixture vocabulary: MIA-0, MIA-1, PIT-0, PIT-1, MIA, PIT.
    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 4.0, "city": "MIA"}),
    )
    .await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["region"]["id"], "MIA");
    assert_eq!(a.json["region"]["index"], 4);
    assert_eq!(a.json["region"]["city"], "MIA");
    assert_eq!(a.json["region"]["source"], "city");
    assert!(a.json["region"]["distance_m"].is_null());
    assert_matches(&a.json, &direct(&jpeg, 4.0, 4));

    // GPS outside every city, with the city: the city-level id, and the source says why.
    let body = multipart(
        &[
            ("image", &jpeg),
            ("speed", b"4"),
            ("lat", b"0"),
            ("lon", b"0"),
            ("city", b"PIT"),
        ],
        "cItY",
    );
    let a = post_multipart(&url, body, "cItY").await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["region"]["id"], "PIT");
    assert_eq!(a.json["region"]["source"], "city_gps_outside");
    assert_matches(&a.json, &direct(&jpeg, 4.0, 5));
    // GPS inside a city: the lookup wins over the city.
    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 4.0, "lat": 25.8, "lon": -80.19, "city": "PIT"}),
    )
    .await;
    assert_eq!(
        (
            a.json["region"]["id"].as_str(),
            a.json["region"]["source"].as_str()
        ),
        (Some("MIA-1"), Some("lookup"))
    );
    // The city-level id may also be given as a region.
    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 4.0, "region": "PIT"}),
    )
    .await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(
        (
            a.json["region"]["city"].as_str(),
            a.json["region"]["source"].as_str()
        ),
        (Some("PIT"), Some("request"))
    );

    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 4.0, "city": "NYC"}),
    )
    .await;
    let title = assert_problem(&a, 422);
    assert!(
        title.contains("city is not a city of the region map"),
        "{title}"
    );
    assert!(
        a.json["detail"].as_str().unwrap().contains("MIA, PIT"),
        "{}",
        a.text
    );
    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 4.0, "city": "MIA", "region": "MIA-0"}),
    )
    .await;
    assert!(assert_problem(&a, 422).contains("not both"));
    // What /openapi.json says of every frame holds whatever the place: a city of the map (also
    // beside a point that needs no fallback), and within_m >= 0.
    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 4.0, "lat": 25.8, "lon": -80.19, "city": "NYC"}),
    )
    .await;
    assert!(assert_problem(&a, 422).contains("city is not a city of the region map"));
    let a = post_json(
        &url,
        &json!({"image": b64(&jpeg), "speed": 4.0, "region": "MIA-0", "within_m": -1}),
    )
    .await;
    assert!(assert_problem(&a, 422).contains("within_m must be a distance"));
    server.shutdown().await.unwrap();
}

/// A map without city-level ids (before anyd 0.2) keeps the documented old behaviour: the region
/// nearest the city's origin, and the source says so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_map_without_city_level_ids_falls_back_to_the_origins_region_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(fixtures_dir().join("regions-old.json")).unwrap();
    let mut map: anyd_regions::RegionMap = serde_json::from_str(&text).unwrap();
    map.seal();
    assert_eq!(map.cities_without_city_level_id(), ["MIA", "PIT"]);
    let path = dir.path().join("regions-old.json");
    map.save(&path).unwrap();
    let mut c = config(path, fixtures_dir().join("models/ensemble-old.toml"));
    c.max_wait_ms = 20;
    let server = start(c).await;
    let url = format!("http://{}/v1/waypoints", server.addr);
    let png = picture(40, 30, 3, image::ImageFormat::Png);
    let a = post_json(
        &url,
        &json!({"image": b64(&png), "speed": 2.0, "city": "PIT"}),
    )
    .await;
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json["region"]["source"], "city_origin");
    assert!(
        a.json["region"]["id"].as_str().unwrap().starts_with("PIT-"),
        "{}",
        a.text
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn passes_filter_uses_the_ensembles_calibrated_threshold_unless_configured() {
    // The fixture members behind an ensemble.toml with a [calibration] table.
    let dir = tempfile::tempdir().unwrap();
    let members: Vec<String> = ["seed0", "seed1", "seed2"]
        .iter()
        .map(|m| {
            format!(
                "{:?}",
                fixture_models()
                    .join(format!("{m}.onnx"))
                    .display()
                    .to_string()
            )
        })
        .collect();
    let toml = dir.path().join("ensemble.toml");
    std::fs::write(
        &toml,
        format!(
            "members = [{}]\n[calibration]\nmax_variance = 0.125\ntarget_ade = 0.3\n\
             score_p50 = 0.01\nscore_p90 = 0.05\n",
            members.join(", ")
        ),
    )
    .unwrap();
    let jpeg = picture(64, 48, 11, image::ImageFormat::Jpeg);
    let body = json!({"image": b64(&jpeg), "speed": 6.5, "command": "left", "city": "MIA"});
    for (configured, expected) in [(None, 0.125), (Some(0.25), 0.25)] {
        let mut c = fixture_config(dir.path());
        c.models = vec![toml.clone()];
        c.filter_max_variance = configured;
        let server = start(c).await;
        let a = post_json(&format!("http://{}/v1/waypoints", server.addr), &body).await;
        assert_eq!(a.status, 200, "{}", a.text);
        assert_eq!(a.json["filter_max_variance"], expected);
        let score = a.json["branches"]["left"]["score"].as_f64().unwrap();
        assert_eq!(
            a.json["branches"]["left"]["passes_filter"],
            score <= expected,
            "{}",
            a.text
        );
    }
}
