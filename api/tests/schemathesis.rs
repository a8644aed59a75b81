//! Schemathesis (PyPI, pinned in `training/requirements-runtime.txt`, installed by
//! `scripts/setup.sh`) against the real server's `/openapi.json` (with one spelling changed for
//! it: [`as_schemathesis_reads_it`]): it generates valid and invalid
//! requests for every documented operation from the document alone, and checks that no answer
//! is a 5xx and that every answer's status code, content type and body conform to the document.
//! Since every error status is documented as `application/problem+json` with the `Problem`
//! schema, the conformance checks also hold every error to the problem format.
//!
//! The run is bounded (`--max-examples` per operation, a fixed seed, two workers) so that it
//! takes well under a minute on two cores.

mod support;

use std::path::PathBuf;
use std::process::Stdio;
use std::time::{Duration, Instant};

use support::*;

/// The `schemathesis` command of the repository's virtualenv: next to `$ANYD_PYTHON` when set
/// (as `scripts/setup.sh --env` exports it), else `.venv/bin/schemathesis`.
fn schemathesis_bin() -> PathBuf {
    let python = match std::env::var_os("ANYD_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"),
    };
    python
        .parent()
        .map(|bin| bin.join("schemathesis"))
        .unwrap_or_else(|| PathBuf::from("schemathesis"))
}

/// Every check schemathesis has (`--checks all`), among them: no 5xx (`not_a_server_error`);
/// status code, content type, headers and body among those documented (the `*_conformance`
/// checks); a request that breaks the schema is refused with a 4xx (`negative_data_rejection`);
/// a request the schema allows is accepted (`positive_data_acceptance`); a method a path does not
/// have gets 405 with an `Allow` header (`unsupported_method`, `allow_header_conformance`); the
/// admin route refuses requests without the token (`ignored_auth`); and the check of [`HOOKS`].
const CHECKS: &str = "all";

/// Schemathesis configuration.
///
/// A batch over its documented `maxItems` is refused with 413 (Content Too Large), which is the
/// right answer, so it counts as a rejection.
///
/// The served document lists the loaded map's cities and region ids (the enums `City` and
/// `RegionId`), so a schema-valid frame names only places the map has. What no schema can say is
/// "a decodable JPEG" or "a point inside a city", so a schema-valid frame may rightly get 422 for
/// those: the waypoint routes also accept 422 for valid data, and [`HOOKS`] holds each such 422 to
/// exactly those two reasons. Any other 422 of a schema-valid frame (an unknown city or region, a
/// field check the document does not express) fails.
const CONFIG: &str = r#"[checks.negative_data_rejection]
expected-statuses = [400, 401, 403, 404, 405, 406, 409, 413, 415, 422, 428, 429]

[[operations]]
include-path-regex = "^/v1/waypoints"
checks.positive_data_acceptance.expected-statuses = ["2xx", "3xx", "401", "403", "404", "409", "422", "429", "5xx"]
"#;

/// A schemathesis check (`SCHEMATHESIS_HOOKS`): a schema-valid request answered 422 was refused
/// for what no schema can say (the problem types of the image's content and of a point outside
/// every city), not for a rule the document leaves out.
const HOOKS: &str = r#"
import schemathesis

CONTENT = {"invalid-image", "outside-cities"}


@schemathesis.check
def refused_only_for_what_no_schema_can_say(ctx, response, case):
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive or response.status_code != 422:
        return None
    try:
        problem = response.json()
    except Exception:
        problem = {}
    kind = str(problem.get("type", "")).rsplit("/", 1)[-1]
    if kind not in CONTENT:
        raise AssertionError(
            "Schema-valid request refused for a rule the document does not state: "
            f"{problem.get('title')!r} ({kind}): {problem.get('detail')!r}"
        )
    return None
"#;

/// `anyd_http_requests_total` per (route, status) from the Prometheus text.
fn request_counts(metrics: &str) -> Vec<(String, u16, u64)> {
    metrics
        .lines()
        .filter_map(|l| l.strip_prefix("anyd_http_requests_total{"))
        .filter_map(|l| {
            let (labels, value) = l.split_once("} ")?;
            let label = |name: &str| {
                labels
                    .split(',')
                    .find_map(|kv| kv.strip_prefix(&format!("{name}=\"")))
                    .map(|v| v.trim_end_matches('"').to_string())
            };
            Some((
                label("route")?,
                label("status")?.parse().ok()?,
                value.trim().parse().ok()?,
            ))
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn schemathesis_finds_no_server_error_and_no_answer_off_the_schema() {
    let bin = schemathesis_bin();
    assert!(
        bin.is_file(),
        "schemathesis is not installed at {}: run scripts/setup.sh (training/requirements-runtime.txt \
         pins it), or set ANYD_PYTHON to a virtualenv's python that has it",
        bin.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let token = "schemathesis-token";
    let mut cfg = config(fixture_map(dir.path()), fixture_models());
    // With a token the admin route is mounted and documented, so it is tested too (schemathesis
    // sends the token as the bearer scheme's credential, and also tries requests without it).
    cfg.admin_token = Some(token.into());
    // Small limits, so that generated bodies can reach the 413 answers.
    cfg.max_lookup_batch = 20;
    cfg.max_frames_per_request = 4;
    let server = start(cfg).await;
    let base = format!("http://{}", server.addr);

    let started = Instant::now();
    let spec = dir.path().join("openapi.json");
    let served = get(&format!("{base}/openapi.json")).await.json;
    std::fs::write(
        &spec,
        serde_json::to_vec(&as_schemathesis_reads_it(served)).unwrap(),
    )
    .unwrap();
    let report = dir.path().join("report");
    let st_config = dir.path().join("schemathesis.toml");
    std::fs::write(&st_config, CONFIG).unwrap();
    let hooks = dir.path().join("anyd_checks.py");
    std::fs::write(&hooks, HOOKS).unwrap();
    let mut command = tokio::process::Command::new(&bin);
    command
        .arg("--config-file")
        .arg(&st_config)
        .arg("run")
        .arg(&spec)
        .args(["--url", &base])
        .args(["--checks", CHECKS])
        .args(["--max-examples", "60"])
        .args(["--seed", "20231105"])
        // One worker: with several, CPython 3.11's `ast` module (which Hypothesis uses to describe
        // strategies) can fail with "AST constructor recursion depth mismatch" when two threads
        // parse at once, a tool error that is no finding about the API.
        .args(["--workers", "1"])
        .args(["--phases", "examples,coverage,fuzzing"])
        .args(["--request-timeout", "20"])
        .args(["--header", &format!("Authorization: Bearer {token}")])
        .args(["--generation-database", "none"])
        .arg("--no-color")
        .arg("--report-dir")
        .arg(&report)
        .env("SCHEMATHESIS_HOOKS", &hooks)
        .current_dir(dir.path())
        .stdin(Stdio::null())
        .kill_on_drop(true);
    let run = tokio::time::timeout(Duration::from_secs(300), command.output())
        .await
        .expect("schemathesis finished within 300 s")
        .unwrap_or_else(|e| panic!("running {}: {e}", bin.display()));
    let elapsed = started.elapsed();
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    eprintln!("schemathesis ran {:.1} s", elapsed.as_secs_f64());
    assert!(
        run.status.success(),
        "schemathesis found problems (exit {}):\n{stdout}\n{stderr}",
        run.status
    );
    // Guard against a run that tested nothing (e.g. a schema it could not load) yet exited 0.
    let summary = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("Operations:"))
        .unwrap_or("");
    // Given the document as a file, schemathesis tests every operation, `/openapi.json` too.
    let operations = doc_operations(&base).await;
    assert!(
        summary.contains(&format!("{operations} selected / {operations} total")),
        "schemathesis did not select all {operations} documented operations: {summary:?}\n{stdout}"
    );
    assert!(
        stdout.contains(&format!("Tested: {operations}")),
        "schemathesis did not test all {operations} documented operations:\n{stdout}"
    );

    // What the server saw: hundreds of requests at least, successes on the main routes (so their 200
    // bodies were checked against the schema), and not one 5xx.
    let counts = request_counts(&get(&format!("{base}/metrics")).await.text);
    let total: u64 = counts.iter().map(|c| c.2).sum();
    assert!(total >= 500, "only {total} requests reached the server");
    let server_errors: Vec<_> = counts.iter().filter(|c| c.1 >= 500 && c.2 > 0).collect();
    assert!(server_errors.is_empty(), "5xx answers: {server_errors:?}");
    // (Not `/v1/waypoints/upload`: a form's file has no example a document can hold, and a
    // generated file is no picture. Its 200 answers are `/v1/waypoints`' own, by the same handler
    // and schema; `openapi.rs` and `generated_client.rs` upload real pictures.)
    for route in [
        "/v1/region",
        "/v1/regions/lookup",
        "/v1/waypoints",
        "/v1/waypoints/batch",
    ] {
        assert!(
            counts
                .iter()
                .any(|(r, s, n)| r == route && *s == 200 && *n > 0),
            "{route} never answered 200 under schemathesis: {counts:?}"
        );
    }

    // The server is still alive and ready after thousands of odd requests.
    assert_eq!(get(&format!("{base}/healthz")).await.status, 200);
    assert_eq!(get(&format!("{base}/readyz")).await.status, 200);
    server.shutdown().await.unwrap();
}

/// The served document, for schemathesis: the same but for the upload's file part, which is a
/// `contentMediaType` string without `"format": "binary"`. That format is what a generated client
/// needs to send a file (`api/tests/generated_client.rs`), but schemathesis 4.32 cannot validate a
/// form holding the binary value it generates for it: its validator errors, the error counts as
/// valid, and its coverage phase then sends forms the place rule (`dependentSchemas`) forbids as
/// valid ones. As a string the file means the same to every validator.
fn as_schemathesis_reads_it(mut document: serde_json::Value) -> serde_json::Value {
    fn strip(value: &mut serde_json::Value) {
        match value {
            serde_json::Value::Object(map) => {
                if map.contains_key("contentMediaType")
                    && map.get("format").is_some_and(|f| f == "binary")
                {
                    map.remove("format");
                }
                map.values_mut().for_each(strip);
            }
            serde_json::Value::Array(items) => items.iter_mut().for_each(strip),
            _ => {}
        }
    }
    strip(&mut document);
    document
}

/// How many operations (path + method) the served document lists.
async fn doc_operations(base: &str) -> usize {
    let doc = get(&format!("{base}/openapi.json")).await.json;
    doc["paths"]
        .as_object()
        .expect("the document has paths")
        .values()
        .map(|ops| ops.as_object().map_or(0, |o| o.len()))
        .sum()
}
