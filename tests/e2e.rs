//! End-to-end tests: the real `anyd` binary on the embedded default data (`data/`).

use std::process::Command;

fn anyd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_anyd"))
}

#[test]
fn help_lists_every_command() {
    let out = anyd().arg("--help").output().expect("run anyd --help");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for cmd in ["regions", "pseudolabel", "serve", "demo"] {
        assert!(
            text.contains(cmd),
            "`anyd --help` does not mention {cmd}:\n{text}"
        );
    }
}

/// The README's main job, as `scripts/demo.sh` runs it (without serving forever): every stage
/// must produce its output, and the stages must agree with each other.
#[test]
fn demo_runs_the_whole_pipeline_on_the_embedded_data() {
    let dir = tempfile::tempdir().unwrap();
    let out = anyd()
        .args(["demo", "--no-serve", "--listen", "127.0.0.1:0", "--out"])
        .arg(dir.path())
        .output()
        .expect("run anyd demo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "anyd demo failed ({:?})\nstdout:\n{stdout}\nstderr:\n{stderr}",
        out.status
    );

    // 1. The region map is the embedded default, rebuilt byte for byte.
    let built = std::fs::read(dir.path().join("regions.json")).unwrap();
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../data");
    let committed = std::fs::read(data.join("regions.json")).unwrap();
    assert!(
        built == committed,
        "the demo's region map differs from data/regions.json: rebuild it with \
         `anyd regions build --out data/regions.json`"
    );
    assert!(
        stdout.contains("no region: (0, 0) is outside every city"),
        "{stdout}"
    );

    // The figures, each a PNG of a readable size.
    for figure in [
        "regions-MIA.png",
        "pseudolabels/histogram.png",
        "pseudolabels/kept_by_city.png",
        "pseudolabels/eval_risk_coverage.png",
    ] {
        let bytes = std::fs::read(dir.path().join(figure))
            .unwrap_or_else(|e| panic!("the demo drew no {figure}: {e}"));
        let img = image::load_from_memory(&bytes).unwrap();
        let (w, h) = (img.width(), img.height());
        assert!(w >= 400 && h >= 300, "{figure} is {w}×{h}");
    }

    // 2. Every sample frame and sampled video frame was labelled, none failed.
    let summary: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.path().join("pseudolabels/summary.json")).unwrap(),
    )
    .unwrap();
    let frames = summary["frames"].as_u64().unwrap();
    let manifest = std::fs::read_to_string(data.join("frames/manifest.jsonl")).unwrap();
    assert!(
        frames > manifest.lines().count() as u64,
        "videos were not sampled: {summary}"
    );
    assert_eq!(summary["failed"], 0, "{summary}");
    assert_eq!(summary["labels"].as_u64().unwrap(), 3 * frames, "{summary}");
    let kept = std::fs::read_to_string(dir.path().join("pseudolabels/labels.jsonl")).unwrap();
    assert_eq!(
        kept.lines().count() as u64,
        summary["kept"].as_u64().unwrap()
    );
    // The filter is the committed ensemble's calibrated threshold (data/models/ensemble.toml), and
    // the sample frames are like the calibration frames: no out-of-distribution warning.
    let calibrated = &summary["ensemble_calibration"]["max_variance"];
    assert!(
        calibrated.is_number(),
        "no [calibration] in data/models: {summary}"
    );
    assert_eq!(&summary["filter"]["max_variance"], calibrated, "{summary}");
    assert_eq!(&summary["threshold"], calibrated, "{summary}");
    assert!(summary.get("warnings").is_none(), "{summary}");

    // 3. The API answered both example queries; its region agrees with the CLI lookup above it.
    let lookup_line = stdout
        .lines()
        .find(|l| l.starts_with("city MIA"))
        .expect("a CLI lookup in Miami");
    let answers: Vec<serde_json::Value> = json_blocks(&stdout);
    assert_eq!(answers.len(), 2, "expected two JSON answers:\n{stdout}");
    let region = answers[0]["region"].as_str().unwrap();
    assert!(
        lookup_line.contains(&format!("region {region} ")),
        "{lookup_line} vs {region}"
    );
    for branch in ["left", "forward", "right"] {
        let wp = &answers[1]["branches"][branch]["waypoints"];
        assert_eq!(wp.as_array().map(Vec::len), Some(5), "{branch}: {wp}");
    }
    // At the sample frame's speed the forward branch drives forward, not backwards or sideways.
    let last = &answers[1]["branches"]["forward"]["waypoints"][4];
    assert!(
        last[1].as_f64().unwrap() > 5.0,
        "forward branch ends at {last}"
    );
}

/// The pretty-printed JSON documents in the demo's output, in order.
fn json_blocks(stdout: &str) -> Vec<serde_json::Value> {
    let mut blocks = Vec::new();
    let mut current: Option<String> = None;
    for line in stdout.lines() {
        match (&mut current, line) {
            (None, "{") => current = Some(String::from("{\n")),
            (Some(buf), "}") => {
                buf.push('}');
                blocks.push(serde_json::from_str(buf).expect("a JSON block"));
                current = None;
            }
            (Some(buf), _) => {
                buf.push_str(line);
                buf.push('\n');
            }
            (None, _) => {}
        }
    }
    blocks
}

/// `anyd regions build` on trace CSVs as exports name their columns: `Latitude,Longitude,
/// timestamp,trip_id` (ISO 8601 times with an offset) by alias, and odd names through `--columns`.
/// Both give the regions of the same points written as `lat,lon,time,track`; only the `--columns`
/// map records a mapping.
#[test]
fn regions_build_reads_exported_csv_column_names() {
    // lat, lon, minute, track.
    type Row = (f64, f64, usize, &'static str);
    let dir = tempfile::tempdir().unwrap();
    let rows: Vec<Row> = (0..30)
        .map(|i| {
            let lat = 25.70 + 0.004 * i as f64;
            let lon = -80.25 + 0.003 * ((i * 7) % 10) as f64;
            (lat, lon, i, ["a", "b", "c"][i % 3])
        })
        .collect();
    let unix = |i: usize| 1_525_889_636 + 60 * i;
    let write = |name: &str, header: &str, row: &dyn Fn(&Row) -> String| {
        let city = dir.path().join(name).join("MIA");
        std::fs::create_dir_all(&city).unwrap();
        let mut text = format!("{header}\n");
        for r in &rows {
            text.push_str(&row(r));
            text.push('\n');
        }
        std::fs::write(city.join("a.csv"), text).unwrap();
        dir.path().join(name)
    };
    let plain = write("plain", "lat,lon,time,track", &|&(la, lo, i, t)| {
        format!("{la},{lo},{},{t}", unix(i))
    });
    // The same instants, two hours east of UTC.
    let exported = write(
        "exported",
        "\u{feff}Latitude,Longitude,timestamp,trip_id",
        &|&(la, lo, i, t)| format!("{la},{lo},2018-05-09T20:{:02}:56+02:00,{t}", 13 + i),
    );
    let odd = write("odd", "Latitude_x,Lng_x,when,ride", &|&(la, lo, i, t)| {
        format!("{la},{lo},{},{t}", unix(i))
    });
    let build = |traces: &std::path::Path, extra: &[&str]| {
        let out = dir.path().join(format!(
            "{}.json",
            traces.file_name().unwrap().to_string_lossy()
        ));
        let run = anyd()
            .args(["regions", "build", "--features", "traffic", "--traces"])
            .arg(traces)
            .args(extra)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("run anyd regions build");
        let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
        let map = run.status.success().then(|| {
            serde_json::from_slice::<serde_json::Value>(&std::fs::read(&out).unwrap()).unwrap()
        });
        (map, stderr)
    };
    let (plain_map, e) = build(&plain, &[]);
    let plain_map = plain_map.unwrap_or_else(|| panic!("{e}"));
    let (exported_map, e) = build(&exported, &[]);
    let exported_map = exported_map.unwrap_or_else(|| panic!("{e}"));
    let columns = "lat=Latitude_x,lon=Lng_x,time=when,track=ride";
    let (odd_map, e) = build(&odd, &["--columns", columns]);
    let odd_map = odd_map.unwrap_or_else(|| panic!("{e}"));
    for map in [&exported_map, &odd_map] {
        assert_eq!(map["cities"], plain_map["cities"]);
        assert_eq!(map["vocabulary"], plain_map["vocabulary"]);
        assert_eq!(map["inputs"][0]["points"], 30);
    }
    assert_eq!(plain_map["config"].get("columns"), None);
    assert_eq!(exported_map["config"].get("columns"), None);
    assert_eq!(
        odd_map["config"]["columns"],
        serde_json::json!({"lat": "Latitude_x", "lon": "Lng_x", "time": "when", "track": "ride"})
    );

    // Without --columns the odd names are an error naming the file, its columns and the flag.
    let (map, stderr) = build(&odd, &[]);
    assert!(map.is_none());
    assert!(
        stderr.contains("MIA/a.csv: no latitude or longitude column (columns: \"Latitude_x\", \"Lng_x\", \"when\", \"ride\"); name them with --columns lat=<column>,lon=<column>"),
        "{stderr}"
    );
    // A --columns column that is not in the header, and a malformed flag.
    let (map, stderr) = build(&odd, &["--columns", "lat=Breite,lon=Lng_x"]);
    assert!(map.is_none());
    assert!(
        stderr.contains("MIA/a.csv: --columns lat=Breite: no column \"Breite\" in the header (columns: \"Latitude_x\", \"Lng_x\", \"when\", \"ride\")"),
        "{stderr}"
    );
    for (flag, problem) in [
        ("lat", "\"lat\" is not FIELD=COLUMN"),
        ("latt=x", "unknown field \"latt\""),
        ("lat=", "lat= names no column"),
        ("lat=a,lat=b", "the lat field is given twice"),
    ] {
        let (map, stderr) = build(&odd, &["--columns", flag]);
        assert!(map.is_none(), "{flag}");
        assert!(
            stderr.contains("--columns") && stderr.contains(problem),
            "{flag}: {stderr}"
        );
    }
}

#[test]
fn regions_sweep_maps_picks_the_map_whose_regions_drive_apart() {
    let dir = tempfile::tempdir().unwrap();
    let build = |name: &str, flags: &[&str]| {
        let out = dir.path().join(name);
        let run = anyd()
            .args(["regions", "build", "--city", "MIA", "--out"])
            .arg(&out)
            .args(flags)
            .output()
            .expect("run anyd regions build");
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        out
    };
    let one = build("one.json", &["--k", "1"]);
    let likely = build("likely.json", &["--builder", "speed-likelihood"]);
    let maps = format!("{},{}", one.display(), likely.display());
    let run = anyd()
        .args(["regions", "sweep", "--city", "MIA", "--maps", &maps])
        .output()
        .expect("run anyd regions sweep --maps");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // One region tells nothing about the speeds; the speed classes do.
    let row = |map: &std::path::Path| -> Vec<String> {
        let name = map.display().to_string();
        stdout
            .lines()
            .find(|l| l.split_whitespace().nth(1) == Some(name.as_str()))
            .unwrap_or_else(|| panic!("no row of {name}: {stdout}"))
            .split_whitespace()
            .map(str::to_string)
            .collect()
    };
    assert_eq!(row(&one)[4], "0.0000", "{stdout}");
    assert!(row(&likely)[4].parse::<f64>().unwrap() > 0.05, "{stdout}");
    assert!(
        stdout.contains(&format!(
            "most speed information: {} over all cities",
            likely.display()
        )),
        "{stdout}"
    );
    // --json: the rows, each map's mean (the table's one city here) and the pick made from those means
    let json = anyd()
        .args([
            "regions", "sweep", "--city", "MIA", "--json", "--maps", &maps,
        ])
        .output()
        .unwrap();
    assert!(json.status.success());
    let json: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    let mean = |map: &std::path::Path| json["mean_bits"][map.display().to_string()].as_f64();
    assert_eq!(mean(&one), Some(0.0), "{json}");
    assert_eq!(
        mean(&likely).map(|b| format!("{b:.4}")),
        Some(row(&likely)[4].clone())
    );
    assert_eq!(json["most"], likely.display().to_string());
    assert_eq!(json["rows"].as_array().map(Vec::len), Some(2));
    // --maps does not take the K sweep's options, and a missing map is named.
    let both = anyd()
        .args(["regions", "sweep", "--maps", &maps, "--k", "3"])
        .output()
        .unwrap();
    assert_eq!(both.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&both.stderr).contains("cannot be used with"));
    let missing = dir.path().join("missing.json");
    let run = anyd()
        .args(["regions", "sweep", "--city", "MIA", "--maps"])
        .arg(&missing)
        .output()
        .unwrap();
    assert!(!run.status.success());
    assert!(
        String::from_utf8_lossy(&run.stderr).contains(&missing.display().to_string()),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
}
