//! `eval` against an independent numpy evaluation of the same run (the training code's method).

mod common;

use anyd_pseudolabel::{LabelRecord, Progress, RunConfig, Source, COMMANDS};
use common::*;

#[test]
fn eval_matches_numpy_on_the_commanded_branch() {
    let dir = tempfile::tempdir().unwrap();
    sealed_map_file(dir.path(), "regions.json");
    let manifest = write_dataset(&dir.path().join("data"));
    let mut c = RunConfig::with_defaults(dir.path().join("out"));
    c.models = vec![models()];
    c.sources = vec![Source::Manifest(manifest)];
    c.region_map = dir.path().join("regions.json");
    c.progress = Progress::Quiet;
    c.options.chunk_size = 7;
    anyd_pseudolabel::run(&c).unwrap();

    // Truth: each frame's label perturbed by a deterministic, frame-dependent offset.
    let mut labels: Vec<LabelRecord> = Vec::new();
    for f in ["labels.jsonl", "rejected.jsonl"] {
        anyd_pseudolabel::read_jsonl(&c.out.join(f), |r| {
            labels.push(r);
            Ok(())
        })
        .unwrap();
    }
    let mut truth = String::new();
    let commands = COMMANDS;
    let mut ids: Vec<(usize, String, String)> = labels
        .iter()
        .map(|r| (r.seq, r.id.clone(), r.city.clone()))
        .collect();
    ids.sort();
    ids.dedup();
    for (seq, id, city) in &ids {
        let mut wp = serde_json::Map::new();
        for (ci, cmd) in commands.iter().enumerate() {
            let r = labels
                .iter()
                .find(|r| &r.id == id && r.command == *cmd)
                .unwrap();
            let path: Vec<[f64; 2]> = r
                .waypoints
                .iter()
                .enumerate()
                .map(|(t, p)| {
                    [
                        p[0] as f64 + 0.05 * ((seq + ci) % 7) as f64,
                        p[1] as f64 - 0.1 * t as f64 * (seq % 3) as f64,
                    ]
                })
                .collect();
            wp.insert(cmd.to_string(), serde_json::json!(path));
        }
        let command = commands[seq % 3];
        truth.push_str(
            &serde_json::json!({"id": id, "city": city, "command": command, "waypoints": wp})
                .to_string(),
        );
        truth.push('\n');
    }
    let truth_path = dir.path().join("truth.jsonl");
    std::fs::write(&truth_path, truth).unwrap();

    let report = anyd_pseudolabel::evaluate(&c.out, &truth_path).unwrap();
    let ours = report.commanded.expect("commanded metrics");
    let py = python_json("eval_reference.py", [&c.out, &truth_path]);
    assert_eq!(ours.frames as u64, py["frames"].as_u64().unwrap());
    assert_eq!(ours.frames, DATASET_LABELLED);
    assert!(
        (ours.ade - py["ade"].as_f64().unwrap()).abs() < 1e-6,
        "{} vs {}",
        ours.ade,
        py["ade"]
    );
    assert!((ours.fde - py["fde"].as_f64().unwrap()).abs() < 1e-6);
    assert!(ours.ade > 0.01);
    for (row, want) in ours
        .risk_coverage
        .iter()
        .zip(py["risk_coverage"].as_array().unwrap())
    {
        assert_eq!(row.frames as u64, want["frames"].as_u64().unwrap());
        assert!((row.ade - want["ade"].as_f64().unwrap()).abs() < 1e-6);
        assert!((row.max_variance as f64 - want["max_variance"].as_f64().unwrap()).abs() < 1e-6);
    }
    // Every label of every command has truth here.
    assert_eq!(report.without_truth, 0);
    assert_eq!(report.all_labels.labels, 3 * DATASET_LABELLED);
}
