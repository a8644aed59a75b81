//! Malformed requests by the thousand (random bytes, wrong types, huge numbers, truncated
//! multipart, wrong content types, odd paths): every answer is a 4xx problem document or a
//! success, never a 5xx, never a dropped connection.

mod support;

use std::path::PathBuf;

use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use serde_json::{json, Value};
use support::*;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../pseudolabel/tests/fixtures")
}

/// A request to send: method, path and query, content type, body.
#[derive(Debug, Clone)]
struct Req {
    method: &'static str,
    path: String,
    content_type: Option<String>,
    body: Vec<u8>,
}

fn json_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(|i| json!(i)),
        any::<f64>()
            .prop_filter("JSON numbers are finite", |f| f.is_finite())
            .prop_map(|f| json!(f)),
        "[ -~]{0,12}".prop_map(Value::String),
        Just(json!(1e300)),
        Just(json!(-90.0000001)),
        Just(json!("MIA-0")),
    ];
    leaf.prop_recursive(3, 24, 6, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            prop::collection::vec(
                (
                    prop_oneof![
                        Just("lat".to_string()),
                        Just("lon".to_string()),
                        Just("image".to_string()),
                        Just("speed".to_string()),
                        Just("region".to_string()),
                        Just("frames".to_string()),
                        Just("type".to_string()),
                        Just("features".to_string()),
                        "[a-z]{1,6}"
                    ],
                    inner
                ),
                0..6
            )
            .prop_map(|kv| Value::Object(kv.into_iter().collect())),
        ]
    })
}

fn path() -> impl Strategy<Value = String> {
    let number = prop_oneof![
        Just("NaN".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("1e999".to_string()),
        Just("".to_string()),
        Just("0x10".to_string()),
        Just("%00".to_string()),
        any::<f64>().prop_map(|f| f.to_string()),
        any::<i32>().prop_map(|i| i.to_string()),
        "[ -~]{0,8}".prop_map(|s| s.replace(['#', ' '], "%20")),
    ];
    prop_oneof![
        (number.clone(), number.clone(), number.clone())
            .prop_map(|(a, b, c)| format!("/v1/region?lat={a}&lon={b}&within_m={c}")),
        (number.clone(), number).prop_map(|(a, b)| format!("/v1/region?lat={a}&lon={b}")),
        "[a-zA-Z0-9._%-]{0,20}".prop_map(|s| format!("/v1/regions/{s}")),
        "[a-zA-Z0-9._%/-]{0,20}".prop_map(|s| format!("/assets/{s}")),
        "[a-zA-Z0-9._%/-]{0,30}".prop_map(|s| format!("/{s}")),
        Just("/v1/regions/lookup".to_string()),
        Just("/v1/regions/lookup?within_m=abc".to_string()),
        Just("/v1/waypoints".to_string()),
        Just("/v1/waypoints/batch".to_string()),
        Just("/v1/admin/reload".to_string()),
    ]
}

fn body() -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        prop::collection::vec(any::<u8>(), 0..256),
        json_value().prop_map(|v| v.to_string().into_bytes()),
        // Truncated valid-looking bodies.
        (json_value(), 0usize..40).prop_map(|(v, cut)| {
            let s = v.to_string().into_bytes();
            let n = s.len().saturating_sub(cut);
            s[..n].to_vec()
        }),
        Just(b"[{\"lat\": 1e999, \"lon\": 0}]".to_vec()),
        Just(b"{\"image\": \"AAAA\", \"speed\": 1e400, \"region\": \"MIA-0\"}".to_vec()),
        Just(b"{\"frames\": [{\"image\": \"iVBORw0KGgo=\", \"speed\": 1, \"region\": \"MIA-0\"}]}".to_vec()),
        Just(b"--B\r\nContent-Disposition: form-data; name=\"image\"\r\n\r\n\x89PNG\r\n\x1a".to_vec()),
        Just(b"--B\r\nContent-Disposition: form-data; name=\"speed\"\r\n\r\n1\r\n--B--\r\n".to_vec()),
        Just(b"--B\r\nContent-Disposition: form-data\r\n\r\nx\r\n--B--\r\n".to_vec()),
        Just(b"--B\r\nContent-Disposition: form-data; name=\"image\"\r\n\r\n\xff\xd8\xff\xe0garbage\r\n--B\r\nContent-Disposition: form-data; name=\"speed\"\r\n\r\n3\r\n--B\r\nContent-Disposition: form-data; name=\"region\"\r\n\r\nMIA-0\r\n--B--\r\n".to_vec()),
    ]
}

fn request() -> impl Strategy<Value = Req> {
    // Mostly the method the path expects, so that requests get past routing to the handlers.
    let method = prop_oneof![6 => Just("AUTO"), 1 => Just("GET"), 1 => Just("POST"), 1 => Just("PUT"), 1 => Just("DELETE")];
    let content_type = prop_oneof![
        Just(None),
        Just(Some("application/json".to_string())),
        Just(Some("multipart/form-data; boundary=B".to_string())),
        Just(Some("multipart/form-data".to_string())),
        Just(Some("text/plain".to_string())),
        Just(Some("application/x-www-form-urlencoded".to_string())),
        "[ -~]{0,20}".prop_map(Some),
    ];
    (method, path(), content_type, body()).prop_map(|(method, path, content_type, body)| {
        let posts = ["/v1/regions/lookup", "/v1/waypoints", "/v1/admin/reload"]
            .iter()
            .any(|p| path.starts_with(p));
        let method = match method {
            "AUTO" if posts => "POST",
            "AUTO" => "GET",
            m => m,
        };
        Req {
            method,
            path,
            content_type,
            body,
        }
    })
}

#[test]
fn thousands_of_malformed_requests_get_4xx_problems_never_5xx() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(fixture_map(dir.path()), fixtures().join("models"));
    cfg.admin_token = Some("fuzz-token".into());
    cfg.max_body_bytes = 64 * 1024;
    let server = rt.block_on(start(cfg));
    let base = format!("http://{}", server.addr);
    let client = client();
    let mut runner = TestRunner::new(Config {
        cases: 3000,
        failure_persistence: None,
        ..Config::default()
    });
    let statuses = std::cell::RefCell::new(std::collections::BTreeMap::<u16, usize>::new());
    let result = runner.run(&request(), |req| {
        let answer = rt.block_on(async {
            let method = reqwest::Method::from_bytes(req.method.as_bytes()).unwrap();
            let mut r = client
                .request(method, format!("{base}{}", req.path))
                .body(req.body.clone());
            if let Some(ct) = &req.content_type {
                if let Ok(v) = reqwest::header::HeaderValue::from_str(ct) {
                    r = r.header("content-type", v);
                }
            }
            match r.send().await {
                Ok(resp) => Ok(read(resp).await),
                Err(e) => Err(e.to_string()),
            }
        });
        let a = answer.map_err(|e| TestCaseError::fail(format!("{req:?}: no answer: {e}")))?;
        *statuses.borrow_mut().entry(a.status).or_default() += 1;
        prop_assert!(a.status < 500, "{:?} got {}: {}", req, a.status, a.text);
        if a.status >= 400 {
            prop_assert_eq!(
                &a.content_type,
                "application/problem+json",
                "{:?}: {}",
                req,
                a.text
            );
            prop_assert_eq!(a.json["status"].as_u64(), Some(u64::from(a.status)));
            prop_assert!(a.json["title"].as_str().is_some_and(|t| !t.is_empty()));
        }
        Ok(())
    });
    let statuses = statuses.into_inner();
    eprintln!("statuses: {statuses:?}");
    if let Err(e) = result {
        panic!("{e}");
    }
    // The run must have exercised both failures and successes, or it tested little.
    assert!(statuses.keys().any(|s| *s >= 400));
    assert!(statuses.len() >= 5, "{statuses:?}");
    rt.block_on(server.shutdown()).unwrap();
}
