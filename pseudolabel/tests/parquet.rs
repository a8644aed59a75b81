//! labels.parquet / rejected.parquet from real runs (real frames, ffmpeg, ONNX Runtime): the rows
//! equal the JSONL records, read back through the parquet crate's row API and through pyarrow;
//! merge writes the same bytes as an unsharded run.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyd_pseudolabel::Filter;
use common::*;
use parquet::basic::{LogicalType, Repetition, Type as PhysicalType};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::Field;
use serde_json::Value;

fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    sealed_map_file(dir.path(), "regions.json");
    let manifest = write_dataset(&dir.path().join("data"));
    (dir, manifest)
}

fn jsonl(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The JSONL value a Parquet column holds: the field of the same name, or one coordinate of the
/// waypoints (`x3` = waypoints[3][0]) or of the variance (`var2`); null when the record omits it.
fn json_for_column<'a>(record: &'a Value, column: &str) -> &'a Value {
    let index = |prefix: &str| column.strip_prefix(prefix)?.parse::<usize>().ok();
    if let Some(i) = index("var") {
        return &record["variance"][i];
    }
    if let Some(i) = index("x") {
        return &record["waypoints"][i][0];
    }
    if let Some(i) = index("y") {
        return &record["waypoints"][i][1];
    }
    record.get(column).unwrap_or(&Value::Null)
}

/// Whether a Parquet value is the JSONL value (floats: the f32 the JSONL text parses to, exactly).
fn same(field: &Field, json: &Value) -> bool {
    match (field, json) {
        (Field::Null, Value::Null) => true,
        (Field::Bool(b), Value::Bool(j)) => b == j,
        (Field::Int(v), j) => j.as_i64() == Some(*v as i64),
        (Field::Long(v), j) => j.as_i64() == Some(*v),
        (Field::Float(v), j) => j.as_f64().map(|j| j as f32) == Some(*v),
        (Field::Double(v), j) => j.as_f64() == Some(*v),
        (Field::Str(s), Value::String(j)) => s == j,
        (Field::ListInternal(list), Value::Array(items)) => {
            list.elements().len() == items.len()
                && list.elements().iter().zip(items).all(|(f, j)| same(f, j))
        }
        _ => false,
    }
}

/// Asserts the Parquet file's rows are the JSONL file's records, one to one and in order.
fn assert_rows_equal_jsonl(parquet: &Path, jsonl_path: &Path) -> usize {
    let records = jsonl(jsonl_path);
    let reader = SerializedFileReader::new(std::fs::File::open(parquet).unwrap()).unwrap();
    assert_eq!(
        reader.metadata().file_metadata().num_rows() as usize,
        records.len(),
        "{}",
        parquet.display()
    );
    let mut n = 0;
    for (i, (row, record)) in reader.get_row_iter(None).unwrap().zip(&records).enumerate() {
        let row = row.unwrap();
        let mut columns = 0;
        for (name, field) in row.get_column_iter() {
            let want = json_for_column(record, name);
            assert!(
                same(field, want),
                "{} row {i} ({}): column {name} is {field:?}, JSONL has {want}",
                parquet.display(),
                record["id"]
            );
            columns += 1;
        }
        assert_eq!(columns, 30);
        n += 1;
    }
    assert_eq!(n, records.len());
    n
}

fn footer(parquet: &Path) -> HashMap<String, String> {
    let reader = SerializedFileReader::new(std::fs::File::open(parquet).unwrap()).unwrap();
    reader
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .unwrap()
        .iter()
        .map(|kv| (kv.key.clone(), kv.value.clone().unwrap_or_default()))
        .collect()
}

#[test]
fn run_writes_parquet_rows_equal_to_the_jsonl_with_typed_columns_and_footer() {
    let (dir, manifest) = setup();
    let c = small_run(dir.path(), &manifest, "out");
    let report = anyd_pseudolabel::run(&c).unwrap();
    let s = &report.summary;

    let kept = assert_rows_equal_jsonl(&c.out.join("labels.parquet"), &c.out.join("labels.jsonl"));
    let rejected = assert_rows_equal_jsonl(
        &c.out.join("rejected.parquet"),
        &c.out.join("rejected.jsonl"),
    );
    assert_eq!((kept, rejected), (s.kept, s.rejected));
    assert!(kept > 0 && rejected > 0);
    // No temporary file of any name is left: the directories hold the outputs and nothing else.
    let names = |dir: &Path| {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    };
    assert_eq!(
        names(&c.out),
        [
            // The run's lock (kept: removing it on exit would let a third run lock a stale file).
            ".lock",
            "chunks",
            "failed.jsonl",
            "histogram.png",
            "journal.jsonl",
            "kept_by_city.png",
            "labels.jsonl",
            "labels.parquet",
            "rejected.jsonl",
            "rejected.parquet",
            "run.json",
            "summary.json"
        ]
    );
    let chunk_file = |n: &String| {
        let stem = n.trim_end_matches(".jsonl").trim_end_matches(".failed");
        stem.len() == 6 && stem.bytes().all(|b| b.is_ascii_digit())
    };
    let chunk_files = names(&c.out.join("chunks"));
    assert!(chunk_files.iter().all(chunk_file), "{chunk_files:?}");

    // Types a dataframe reader maps to int64 / int32 / string / float32 / bool / float64 / list.
    let reader =
        SerializedFileReader::new(std::fs::File::open(c.out.join("labels.parquet")).unwrap())
            .unwrap();
    let schema = reader.metadata().file_metadata().schema_descr();
    let column = |name: &str| {
        (0..schema.num_columns())
            .map(|i| schema.column(i))
            .find(|col| col.path().parts()[0] == name)
            .unwrap_or_else(|| panic!("no column {name}"))
    };
    assert_eq!(column("seq").physical_type(), PhysicalType::INT64);
    assert_eq!(column("region_index").physical_type(), PhysicalType::INT32);
    assert_eq!(column("x4").physical_type(), PhysicalType::FLOAT);
    assert_eq!(column("var0").physical_type(), PhysicalType::FLOAT);
    assert_eq!(
        column("speed_imputed").physical_type(),
        PhysicalType::BOOLEAN
    );
    assert_eq!(column("timestamp").physical_type(), PhysicalType::DOUBLE);
    for name in ["id", "city", "command", "recorded_command", "models"] {
        assert_eq!(
            column(name).logical_type_ref(),
            Some(&LogicalType::String),
            "{name}"
        );
    }
    assert_eq!(
        column("timestamp")
            .self_type()
            .get_basic_info()
            .repetition(),
        Repetition::OPTIONAL
    );
    assert_eq!(
        column("speed").self_type().get_basic_info().repetition(),
        Repetition::REQUIRED
    );
    assert_eq!(column("models").max_rep_level(), 1);
    // No writer clock or random id: created_by names the library version only.
    assert_eq!(
        reader.metadata().file_metadata().created_by(),
        Some(concat!("parquet-rs version ", "60.2.0"))
    );

    // The footer says what produced the rows.
    let kv = footer(&c.out.join("labels.parquet"));
    assert_eq!(kv["anyd.schema"], "anyd.pseudolabel-labels/1");
    assert_eq!(kv["anyd.subset"], "kept");
    assert_eq!(kv["anyd.region_map_hash"], s.region_map_hash);
    let models: Vec<String> = serde_json::from_str(&kv["anyd.models"]).unwrap();
    assert_eq!(models, s.models);
    assert_eq!(kv["anyd.jpeg_decoding"], "exact");
    assert_eq!(kv["anyd.jpeg_decoding"], s.jpeg_decoding.to_string());
    assert_eq!(
        kv["anyd.preprocessing"],
        anyd_pseudolabel::PREPROCESSING_VERSION.to_string()
    );
    assert_eq!(s.preprocessing, anyd_pseudolabel::PREPROCESSING_VERSION);
    let threshold: Option<f32> = serde_json::from_str(&kv["anyd.threshold"]).unwrap();
    assert_eq!(threshold, s.threshold);
    // The same text as summary.json's threshold (an f32's shortest form).
    assert_eq!(
        kv["anyd.threshold"],
        serde_json::to_string(&s.threshold).unwrap()
    );
    let filter: Filter = serde_json::from_str(&kv["anyd.filter"]).unwrap();
    assert_eq!(filter, s.filter);
    assert_eq!(
        footer(&c.out.join("rejected.parquet"))["anyd.subset"],
        "rejected"
    );

    // Finalising again from the same chunks (a resumed run's last step) gives the same bytes.
    let first = std::fs::read(c.out.join("labels.parquet")).unwrap();
    anyd_pseudolabel::run(&c).unwrap();
    assert_eq!(std::fs::read(c.out.join("labels.parquet")).unwrap(), first);
}

#[test]
fn merge_writes_the_parquet_an_unsharded_run_writes() {
    let (dir, manifest) = setup();
    let filter = Filter::Keep {
        fraction: 0.4,
        per_city: false,
    };
    let mut whole = small_run(dir.path(), &manifest, "whole");
    whole.filter = filter.clone();
    anyd_pseudolabel::run(&whole).unwrap();
    let mut shards = Vec::new();
    for i in 0..2 {
        let mut c = small_run(dir.path(), &manifest, &format!("shard{i}"));
        c.filter = filter.clone();
        c.shard = anyd_pseudolabel::Shard::new(i, 2).unwrap();
        anyd_pseudolabel::run(&c).unwrap();
        // Each shard's own output is consistent too.
        assert_rows_equal_jsonl(&c.out.join("labels.parquet"), &c.out.join("labels.jsonl"));
        shards.push(c.out);
    }
    let merged = dir.path().join("merged");
    let summary = anyd_pseudolabel::merge(&shards, &merged, &filter).unwrap();
    for f in ["labels.parquet", "rejected.parquet"] {
        assert_eq!(
            std::fs::read(whole.out.join(f)).unwrap(),
            std::fs::read(merged.join(f)).unwrap(),
            "{f}"
        );
    }
    assert_rows_equal_jsonl(&merged.join("labels.parquet"), &merged.join("labels.jsonl"));
    let threshold: Option<f32> =
        serde_json::from_str(&footer(&merged.join("labels.parquet"))["anyd.threshold"]).unwrap();
    assert_eq!(threshold, summary.threshold);
    assert!(threshold.is_some());
}

#[test]
fn pyarrow_reads_the_same_rows_and_types() {
    let (dir, manifest) = setup();
    let c = small_run(dir.path(), &manifest, "out");
    let report = anyd_pseudolabel::run(&c).unwrap();
    let seen = python_json("parquet_check.py", [&c.out]);
    assert_eq!(seen["labels"]["rows"], report.summary.kept);
    assert_eq!(seen["rejected"]["rows"], report.summary.rejected);
    assert_eq!(seen["labels"]["row_groups"], 1);
    assert_eq!(seen["labels"]["metadata"]["anyd.subset"], "kept");
    assert_eq!(
        seen["labels"]["metadata"]["anyd.region_map_hash"],
        report.summary.region_map_hash
    );
}

/// Peak resident memory of this process so far (Linux), MiB.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// A million labels (≈ 450 MB of JSONL) stream through in 16 row groups with bounded memory. Run it
/// alone, so the peak is this test's: `cargo test -p anyd-pseudolabel --test parquet -- --ignored`.
#[test]
#[ignore = "writes ≈ 0.5 GB of temporary files; run explicitly"]
fn a_million_labels_stream_through_row_groups_in_bounded_memory() {
    use anyd_io::AtomicFile;
    use anyd_pseudolabel::{jsonl_to_parquet, LabelRecord, COMMANDS, PARQUET_ROW_GROUP_ROWS};
    use std::io::Write;
    const ROWS: usize = 1_000_000;
    let dir = tempfile::tempdir().unwrap();
    let jsonl_path = dir.path().join("labels.jsonl");
    let mut out = AtomicFile::create(&jsonl_path).unwrap();
    let models: Vec<String> = (0..3).map(|m| format!("sha256:{:064x}", m + 1)).collect();
    for seq in 0..ROWS {
        let f = (seq % 9973) as f32 * 1e-3;
        let record = LabelRecord {
            seq: seq / 3,
            id: format!("MIA-{:07}", seq / 3),
            source: format!("MIA/MIA-{:07}.jpg", seq / 3),
            city: "MIA".into(),
            region: "MIA-2".into(),
            region_index: 2,
            region_source: "gps".into(),
            command: COMMANDS[seq % 3].into(),
            recorded_command: None,
            speed: 8.0 + f,
            speed_imputed: false,
            timestamp: Some(1.7e9 + seq as f64 * 0.5),
            waypoints: std::array::from_fn(|i| [f * i as f32, 3.0 * (i + 1) as f32 + f]),
            variance: std::array::from_fn(|i| f * 1e-2 * (i + 1) as f32),
            score: f * 3e-2,
            max_variance: f * 5e-2,
            models: models.clone(),
        };
        serde_json::to_writer(&mut out, &record).unwrap();
        out.write_all(b"\n").unwrap();
    }
    out.commit().unwrap();
    let before = peak_rss_mib().unwrap_or(0.0);
    let started = std::time::Instant::now();
    let parquet_path = dir.path().join("labels.parquet");
    let rows = jsonl_to_parquet(&jsonl_path, &parquet_path, &Default::default()).unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let peak = peak_rss_mib().unwrap_or(0.0);
    assert_eq!(rows, ROWS);
    let reader = SerializedFileReader::new(std::fs::File::open(&parquet_path).unwrap()).unwrap();
    assert_eq!(reader.metadata().file_metadata().num_rows() as usize, ROWS);
    assert_eq!(
        reader.num_row_groups(),
        ROWS.div_ceil(PARQUET_ROW_GROUP_ROWS)
    );
    // The last row is the last record.
    let last = reader.get_row_group(reader.num_row_groups() - 1).unwrap();
    let last_row = last.get_row_iter(None).unwrap().last().unwrap().unwrap();
    assert_eq!(
        parquet::record::RowAccessor::get_string(&last_row, 1).unwrap(),
        &format!("MIA-{:07}", (ROWS - 1) / 3)
    );
    let (jsonl_mb, parquet_mb) = (
        std::fs::metadata(&jsonl_path).unwrap().len() as f64 / 1e6,
        std::fs::metadata(&parquet_path).unwrap().len() as f64 / 1e6,
    );
    println!(
        "{ROWS} labels: {jsonl_mb:.0} MB JSONL -> {parquet_mb:.1} MB Parquet in {seconds:.1} s \
         ({:.0} rows/s); peak RSS {before:.0} MiB before, {peak:.0} MiB after",
        ROWS as f64 / seconds
    );
    // One row group of strings and floats is ~tens of MiB; the whole file would be ~1 GiB.
    assert!(
        peak - before < 256.0,
        "peak RSS grew by {:.0} MiB",
        peak - before
    );
}
