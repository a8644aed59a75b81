use super::*;
use anyd_pseudolabel::{GraphOptimization, JpegDecoding};

fn parse(args: &[&str]) -> ServeFlags {
    ServeFlags::try_parse_from(std::iter::once("anyd").chain(args.iter().copied())).unwrap()
}

#[test]
fn flags_beat_environment_beats_file_beats_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("serve.toml");
    let config = file.to_str().unwrap();
    std::fs::write(&file, "max_batch = 3\nmax_wait_ms = 7\nqueue = 99\n").unwrap();
    // The only test that sets ANYD_* variables, so no other test can see them.
    std::env::set_var("ANYD_MAX_WAIT_MS", "9");
    std::env::set_var("ANYD_MAX_BATCH", "4");
    let flags = parse(&["--config", config, "--max-batch", "5"]);
    std::env::remove_var("ANYD_MAX_WAIT_MS");
    std::env::remove_var("ANYD_MAX_BATCH");
    let c = flags.resolve().unwrap();
    assert_eq!(c.max_batch, 5, "flag");
    assert_eq!(c.max_wait_ms, 9, "environment");
    assert_eq!(c.queue, 99, "file");
    assert_eq!(c.max_image_bytes, 8 << 20, "default");

    // The ONNX Runtime settings from each source in turn (parsing happens in `parse`, so each
    // variable is set only around it).
    assert_eq!(c.ensemble, EnsembleOptions::default(), "default");
    assert_eq!(c.ensemble.intra_op_threads(), Some(1), "default");
    std::fs::write(
        &file,
        "ort_threads = 3\nsequential_members = true\ngraph_optimization = \"basic\"\n",
    )
    .unwrap();
    let c = parse(&["--config", config]).resolve().unwrap();
    assert_eq!(c.ensemble.ort_threads, Some(3), "file");
    assert!(c.ensemble.sequential_members, "file");
    assert_eq!(
        c.ensemble.graph_optimization,
        GraphOptimization::Basic,
        "file"
    );
    std::env::set_var("ANYD_ORT_THREADS", "2");
    std::env::set_var("ANYD_GRAPH_OPTIMIZATION", "extended");
    let from_env = parse(&["--config", config]);
    let from_flag = parse(&[
        "--config",
        config,
        "--ort-threads",
        "0",
        "--ort-spinning",
        "--sequential-members=false",
    ]);
    std::env::remove_var("ANYD_ORT_THREADS");
    std::env::remove_var("ANYD_GRAPH_OPTIMIZATION");
    let c = from_env.resolve().unwrap();
    assert_eq!(c.ensemble.ort_threads, Some(2), "environment");
    assert_eq!(
        c.ensemble.graph_optimization,
        GraphOptimization::Extended,
        "environment"
    );
    assert!(c.ensemble.sequential_members, "file, under the environment");
    let options = from_flag.resolve().unwrap().ensemble;
    assert_eq!(
        options.intra_op_threads(),
        None,
        "flag 0: ONNX Runtime's choice"
    );
    assert!(options.ort_spinning, "bare flag: true");
    assert!(
        !options.sequential_members,
        "flag =false over the file's true"
    );
    assert_eq!(
        options.graph_optimization,
        GraphOptimization::Extended,
        "environment"
    );

    // JPEG decoding: default, file, then a flag over the file; a bad value names itself.
    assert_eq!(c.decode.jpeg_decoding, JpegDecoding::Exact, "default");
    std::fs::write(&file, "jpeg_decoding = \"draft\"\n").unwrap();
    let c = parse(&["--config", config]).resolve().unwrap();
    assert_eq!(c.decode.jpeg_decoding, JpegDecoding::Draft, "file");
    let c = parse(&["--config", config, "--jpeg-decoding", "exact"])
        .resolve()
        .unwrap();
    assert_eq!(c.decode.jpeg_decoding, JpegDecoding::Exact, "flag");
    let err = ServeFlags::try_parse_from(["anyd", "--jpeg-decoding", "fast"])
        .unwrap_err()
        .to_string();
    assert!(err.contains("\"fast\"") && err.contains("draft"), "{err}");

    // A list from the file is replaced, not extended, by the flags'.
    std::fs::write(&file, "models = [\"a\", \"b,c\"]\n").unwrap();
    let c = parse(&["--config", config]).resolve().unwrap();
    assert_eq!(c.models, [PathBuf::from("a"), PathBuf::from("b,c")], "file");
    let c = parse(&["--config", config, "--models", "x,y"])
        .resolve()
        .unwrap();
    assert_eq!(c.models, [PathBuf::from("x"), PathBuf::from("y")], "flag");
}

#[test]
fn defaults_are_the_flags_defaults() {
    // Nothing given: the defaults the help shows are the struct's.
    assert_eq!(
        ServeConfig::from_toml_str("").unwrap(),
        ServeConfig::default()
    );
    let help = ServeFlags::augment_args(Command::new("anyd serve"))
        .render_long_help()
        .to_string();
    assert!(help.contains("[default: 33554432]"), "{help}");
    assert!(help.contains("[env: ANYD_MAX_BODY_BYTES=]"), "{help}");
}

#[test]
fn bad_files_and_values_are_errors_naming_them() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("serve.toml");
    std::fs::write(&file, "queue = 8\nmax_bacth = 3\n").unwrap();
    let e = ServeConfig::from_toml_file(&file).unwrap_err().to_string();
    assert!(
        e.starts_with(&format!(
            "config file {}: line 2: unknown field `max_bacth`, expected one of `listen`, `map`,",
            file.display()
        )),
        "{e}"
    );
    assert!(
        e.contains("`max_batch`") && e.contains("`ort_threads`"),
        "{e}"
    );
    for (toml, message) in [
        (
            "max_batch = 0",
            "line 1: `max_batch = 0`: must be a whole number from 1 to 4096",
        ),
        (
            "\n\nmax_batch = \"8\"",
            "line 3: `max_batch = \"8\"`: must be a number, not a string",
        ),
        (
            "models = \"m\"",
            "line 1: `models = \"m\"`: must be an array of strings, not a string",
        ),
        (
            "listen = [\"127.0.0.1:0\"]",
            "line 1: `listen = [\"127.0.0.1:0\"]`: must be a string, not an array",
        ),
        (
            "ort_spinning = 1",
            "line 1: `ort_spinning = 1`: must be true or false, not an integer",
        ),
        (
            "admin_token = \" \"",
            "line 1: `admin_token = \" \"`: must not be empty (leave it out to turn admin off)",
        ),
        (
            "graph_optimization = \"fast\"",
            "line 1: `graph_optimization = \"fast\"`: unknown graph optimisation level \"fast\"",
        ),
        (
            "log_format = \"xml\"",
            "line 1: `log_format = \"xml\"`: invalid value 'xml' for '--log-format <FORMAT>' [possible values: text, json]",
        ),
        (
            "listen = \"localhost\"",
            "line 1: `listen = \"localhost\"`: invalid socket address syntax",
        ),
        (
            "config = \"other.toml\"",
            "line 1: unknown field `config`",
        ),
    ] {
        let e = ServeConfig::from_toml_str(toml).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("config file <string>: {message}")),
            "{toml}: {e}"
        );
    }
    let e = ServeConfig::from_toml_str("max_batch = ")
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("config file <string>: TOML parse error at line 1"),
        "{e}"
    );
    let e = ServeConfig::from_toml_file(&dir.path().join("absent.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("absent.toml"), "{e}");
    // Relations between settings, which no one flag checks.
    let e = ServeConfig::from_toml_str("max_body_bytes = 1000\nmax_buffered_body_bytes = 999")
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with(
            "config field `max_buffered_body_bytes`: must be at least max_body_bytes = 1000"
        ),
        "{e}"
    );
    let e = ServeConfig::from_toml_str("models = []")
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "config file <string>: line 1: `models = []`: must name at least one value"
    );
}

/// Values the types allow but the server cannot use (each panicked at start-up or on the first
/// request before they were checked: a Duration overflow, an Instant overflow, a capacity
/// overflow) are refused with the field and its range, from a file as from a struct built in
/// code, in the words of the flags.
#[test]
fn out_of_range_numbers_are_refused_at_start_up() {
    for (toml, field, range) in [
        (
            "request_timeout_s = 1e300",
            "request_timeout_s",
            "from 0.001 to 86400",
        ),
        (
            "request_timeout_s = nan",
            "request_timeout_s",
            "from 0.001 to 86400",
        ),
        (
            "header_read_timeout_s = 1e-30",
            "header_read_timeout_s",
            "from 0.001 to 3600",
        ),
        (
            "filter_max_variance = inf",
            "filter_max_variance",
            "from 0 to 1000000",
        ),
        (
            "max_wait_ms = 9223372036854775807",
            "max_wait_ms",
            "from 0 to 60000",
        ),
        (
            "max_batch = 9223372036854775807",
            "max_batch",
            "from 1 to 4096",
        ),
        ("queue = 9223372036854775807", "queue", "from 1 to 1048576"),
        (
            "max_frames_per_request = 100000",
            "max_frames_per_request",
            "from 1 to 4096",
        ),
        (
            "max_image_bytes = 0",
            "max_image_bytes",
            "from 1 to 4294967296",
        ),
        ("ort_threads = 100000", "ort_threads", "from 0 to 1024"),
        ("ort_threads = -1", "ort_threads", "from 0 to 1024"),
    ] {
        let e = ServeConfig::from_toml_str(toml).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("config file <string>: line 1: `{toml}`: must be"))
                && toml.starts_with(field)
                && e.contains(range),
            "{toml}: {e}"
        );
    }
    // The same ranges hold a struct built in code.
    let nan = ServeConfig {
        request_timeout_s: f64::NAN,
        ..ServeConfig::default()
    };
    assert_eq!(
        nan.validate().unwrap_err().to_string(),
        "config field `request_timeout_s`: must be a finite number from 0.001 to 86400, got NaN"
    );
    let threads = ServeConfig {
        ensemble: EnsembleOptions {
            ort_threads: Some(5000),
            ..EnsembleOptions::default()
        },
        ..ServeConfig::default()
    };
    assert_eq!(
        threads.validate().unwrap_err().to_string(),
        "config field `ort_threads`: must be a whole number from 0 to 1024, got 5000"
    );
    // The edges themselves are usable.
    ServeConfig::from_toml_str(
        "request_timeout_s = 86400
max_wait_ms = 60000
queue = 1048576
ort_threads = 0",
    )
    .unwrap();
}

/// A path that is not UTF-8 (which no TOML file can hold) is still a path the server takes.
#[test]
fn a_path_that_is_not_utf8_is_still_valid() {
    use std::os::unix::ffi::OsStringExt;
    let odd = PathBuf::from(OsString::from_vec(b"/tmp/\xffmap.json".to_vec()));
    let config = ServeConfig {
        map: odd.clone(),
        ..ServeConfig::default()
    };
    config.validate().unwrap();
    let mut arg = OsString::from("--map=");
    arg.push(&odd);
    let c = ServeFlags::try_parse_from([OsString::from("anyd"), arg])
        .unwrap()
        .resolve()
        .unwrap();
    assert_eq!(c.map, odd);
}
