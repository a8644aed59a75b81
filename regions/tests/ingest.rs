//! Ingest on the real sample traces of `data/traces` (counts documented in data/README.md).

use anyd_io::default_data_dir;
use anyd_regions::{read_city, trace_files, CityTable};

fn table() -> CityTable {
    CityTable::load(&default_data_dir().join("cities.toml")).unwrap()
}

#[test]
fn real_sample_traces_have_their_documented_counts() {
    let traces = default_data_dir().join("traces");
    let t = table();
    let den = read_city(&traces, t.get("DEN").unwrap()).unwrap();
    assert_eq!(den.counts.read, 1053 + 799 + 1466);
    assert_eq!(
        den.inputs
            .iter()
            .map(|i| i.file.as_str())
            .collect::<Vec<_>>(),
        [
            "DEN/sample_trace_1.csv",
            "DEN/sample_trace_2.csv",
            "DEN/sample_trace_3.csv"
        ]
    );
    assert!(den.points().all(|p| p.time().is_none()), "DEN is untimed");
    let sit = read_city(&traces, t.get("SIT").unwrap()).unwrap();
    assert_eq!(sit.counts.read, 7745);
    assert!(
        sit.points().all(|p| p.time().is_some()),
        "every SIT <trkpt> has a <time>"
    );
    let nru = read_city(&traces, t.get("NRU").unwrap()).unwrap();
    assert_eq!(nru.counts.read, 7366);
    // Rows of one vehicle form one segment: 100 vehicles.
    assert_eq!(nru.segments.len(), 100);
    for c in [den.counts, sit.counts, nru.counts] {
        assert_eq!(c.read, c.used + c.outside + c.invalid);
    }
    for input in &nru.inputs {
        assert!(input.sha256.starts_with("sha256:") && input.sha256.len() == 71);
    }
}

#[test]
fn hidden_and_other_files_are_skipped_in_sorted_order() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["b.csv", "a.GPX", ".hidden.csv", "fetch.json", "notes.txt"] {
        std::fs::write(dir.path().join(name), "").unwrap();
    }
    std::fs::create_dir(dir.path().join("c.csv")).unwrap();
    let files = trace_files(dir.path()).unwrap();
    let names: Vec<_> = files
        .iter()
        .map(|f| f.file_name().unwrap().to_str().unwrap())
        .collect();
    assert_eq!(names, ["a.GPX", "b.csv"]);
}
