//! The ensemble on real ONNX models (tiny fixtures from tests/fixtures/make_models.py) run by a real
//! ONNX Runtime, checked against values computed independently in numpy and by Python onnxruntime.

mod common;

use std::path::PathBuf;

use anyd_pseudolabel::{BranchStats, Ensemble, FrameInput, ModelError};
use common::*;

fn check_stats(what: &str, got: &BranchStats, want: &serde_json::Value) {
    let mean: Vec<f32> = got.mean.iter().flatten().copied().collect();
    let want_mean: Vec<f64> = flatten_points(&want["mean"]);
    assert_close(
        &format!("{what} mean"),
        &mean,
        &serde_json::json!(want_mean),
        1e-4,
    );
    assert_close(
        &format!("{what} variance"),
        &got.variance,
        &want["variance"],
        1e-4,
    );
    assert_close(
        &format!("{what} score"),
        &[got.score],
        &serde_json::json!([want["score"]]),
        1e-4,
    );
    assert_close(
        &format!("{what} max"),
        &[got.max_variance],
        &serde_json::json!([want["max_variance"]]),
        1e-4,
    );
}

fn inputs(e: &serde_json::Value) -> Vec<FrameInput> {
    let px = e["pixels"].as_array().unwrap();
    (0..px.len())
        .map(|i| FrameInput {
            pixels: px[i]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect(),
            speed: e["speed"][i].as_f64().unwrap() as f32,
            region: e["region"][i].as_i64().unwrap(),
        })
        .collect()
}

#[test]
fn ensemble_statistics_match_numpy() {
    let e = expected();
    let ensemble = Ensemble::load(&seeds()).unwrap();
    assert_eq!(ensemble.spec().branches, 3);
    assert_eq!(ensemble.spec().input_size, (16, 24));
    assert_eq!(
        ensemble.spec().vocabulary,
        ["MIA-0", "MIA-1", "PIT-0", "PIT-1", "MIA", "PIT"]
    );
    let stats = ensemble.predict(&inputs(&e)).unwrap();
    assert_eq!(stats.len(), 6);
    for (i, frame) in stats.iter().enumerate() {
        for b in 0..3 {
            check_stats(
                &format!("frame {i} branch {b}"),
                &frame.branches[b],
                &e["stats"][i][b],
            );
        }
        // Different seeds really disagree: the score is a real, non-zero variance.
        assert!(frame.branches[1].score > 1e-3);
    }
}

#[test]
fn one_branch_models_run_all_three_commands() {
    let e = expected();
    let paths: Vec<PathBuf> = (0..3)
        .map(|s| model(&format!("onebranch-seed{s}")))
        .collect();
    let ensemble = Ensemble::load(&paths).unwrap();
    assert_eq!(ensemble.spec().branches, 1);
    let stats = ensemble.predict(&inputs(&e)).unwrap();
    for (i, frame) in stats.iter().enumerate() {
        for b in 0..3 {
            check_stats(
                &format!("frame {i} branch {b}"),
                &frame.branches[b],
                &e["onebranch_stats"][i][b],
            );
        }
        assert_ne!(
            frame.branches[0].mean, frame.branches[2].mean,
            "the command input must matter"
        );
    }
}

#[test]
fn uniform_images_of_any_size_give_known_labels() {
    let e = expected();
    let ensemble = Ensemble::load(&seeds()).unwrap();
    for case in e["uniform"].as_array().unwrap() {
        let rgb: Vec<u8> = case["rgb"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u8)
            .collect();
        for (w, h) in [(24, 16), (640, 360), (7, 5)] {
            let img = image::RgbImage::from_pixel(w, h, image::Rgb([rgb[0], rgb[1], rgb[2]]));
            let pixels = anyd_pseudolabel::model_input(&img, ensemble.spec().input_size);
            let input = FrameInput {
                pixels,
                speed: case["speed"].as_f64().unwrap() as f32,
                region: case["region"].as_i64().unwrap(),
            };
            let stats = ensemble.predict(&[input]).unwrap();
            for b in 0..3 {
                check_stats(
                    &format!("{rgb:?} at {w}x{h} branch {b}"),
                    &stats[0].branches[b],
                    &case["stats"][b],
                );
            }
        }
    }
}

#[test]
fn output_matches_python_onnxruntime() {
    let e = expected();
    let ensemble = Ensemble::load(&seeds()).unwrap();
    // Real decoded images, not just the fixture tensors: a gradient and a noise pattern at odd sizes.
    let mut frames = inputs(&e);
    let grad = image::RgbImage::from_fn(97, 61, |x, y| {
        image::Rgb([(x * 2) as u8, (y * 4) as u8, ((x + y) % 256) as u8])
    });
    frames.push(FrameInput {
        pixels: anyd_pseudolabel::model_input(&grad, ensemble.spec().input_size),
        speed: 4.0,
        region: 3,
    });
    let (h, w) = ensemble.spec().input_size;
    let dir = tempfile::tempdir().unwrap();
    let pixels: Vec<u8> = frames
        .iter()
        .flat_map(|f| f.pixels.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    std::fs::write(dir.path().join("pixels.f32"), pixels).unwrap();
    std::fs::write(
        dir.path().join("speed.f32"),
        frames
            .iter()
            .flat_map(|f| f.speed.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    std::fs::write(
        dir.path().join("region.i64"),
        frames
            .iter()
            .flat_map(|f| f.region.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    std::fs::write(
        dir.path().join("shape.json"),
        format!("[{}, 3, {h}, {w}]", frames.len()),
    )
    .unwrap();

    for paths in [
        seeds(),
        (0..3)
            .map(|s| model(&format!("onebranch-seed{s}")))
            .collect::<Vec<_>>(),
    ] {
        let ensemble = Ensemble::load(&paths).unwrap();
        let args =
            std::iter::once(dir.path().as_os_str()).chain(paths.iter().map(|p| p.as_os_str()));
        let reference = python_json("ort_reference.py", args);
        let flat: Vec<f32> = frames
            .iter()
            .flat_map(|f| f.pixels.iter().copied())
            .collect();
        let speed: Vec<f32> = frames.iter().map(|f| f.speed).collect();
        let region: Vec<i64> = frames.iter().map(|f| f.region).collect();
        let ours = ensemble.member_outputs(&flat, &speed, &region).unwrap();
        let mut max_diff = 0f64;
        for (m, member) in ours.iter().enumerate() {
            let theirs = reference["members"][m].as_array().unwrap();
            assert_eq!(member.len(), theirs.len());
            for (a, b) in member.iter().zip(theirs) {
                max_diff = max_diff.max((*a as f64 - b.as_f64().unwrap()).abs());
            }
        }
        assert!(
            max_diff <= 1e-4,
            "max abs diff vs Python onnxruntime: {max_diff} m"
        );
    }
}

fn load_err(names: &[&str]) -> String {
    let paths: Vec<PathBuf> = names.iter().map(|n| model(n)).collect();
    match Ensemble::load(&paths) {
        Ok(_) => panic!("{names:?} should be refused"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn mismatched_members_are_refused_with_the_model_and_the_difference() {
    let msg = load_err(&["seed0", "seed1", "vocab-other"]);
    assert!(
        msg.contains("vocab-other.onnx")
            && msg.contains("region vocabulary")
            && msg.contains("SFO-0"),
        "{msg}"
    );
    let msg = load_err(&["seed0", "vocab-longer", "seed2"]);
    assert!(
        msg.contains("vocab-longer.onnx") && msg.contains("7 region ids instead of 6"),
        "{msg}"
    );
    let msg = load_err(&["seed0", "seed1", "size-other"]);
    assert!(
        msg.contains("size-other.onnx")
            && msg.contains("input size")
            && msg.contains("[20, 24] instead of [16, 24]"),
        "{msg}"
    );
    let msg = load_err(&["seed0", "shape-other", "seed2"]);
    assert!(
        msg.contains("shape-other.onnx") && msg.contains("[N,3,4,2] instead of [N,3,5,2]"),
        "{msg}"
    );
    let msg = load_err(&["seed0", "onebranch-seed1", "seed2"]);
    assert!(
        msg.contains("onebranch-seed1.onnx") && msg.contains("output shape"),
        "{msg}"
    );
    let msg = load_err(&["seed0", "no-metadata"]);
    assert!(
        msg.contains("no-metadata.onnx")
            && msg.contains("anyd.region_vocabulary")
            && msg.contains("missing"),
        "{msg}"
    );
    let msg = load_err(&["seed0", "not-a-model"]);
    assert!(
        msg.contains("not-a-model.onnx") && msg.contains("loading model"),
        "{msg}"
    );
    let msg = load_err(&["seed0", "missing-file"]);
    assert!(
        msg.contains("missing-file.onnx") && msg.contains("reading model"),
        "{msg}"
    );
    let msg = load_err(&["seed0", "seed0", "seed1"]);
    assert!(msg.contains("same model"), "{msg}");
    let msg = load_err(&["seed0"]);
    assert!(msg.contains("at least two members"), "{msg}");
    // A whole ensemble with the wrong waypoint count is refused too, not just a disagreeing member.
    let err = Ensemble::load(&[model("shape-other"), model("shape-other")]);
    assert!(err.is_err());
}

#[test]
fn vocabulary_is_checked_against_the_region_map() {
    let ensemble = Ensemble::load(&seeds()).unwrap();
    ensemble.region_inputs(&region_map("regions.json")).unwrap();
    let err = ensemble
        .region_inputs(&region_map("regions-other.json"))
        .unwrap_err();
    assert!(matches!(err, ModelError::Vocabulary { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("seed0.onnx") && msg.contains("index 2 is \"PIT-0\" instead of \"MIA-2\""),
        "{msg}"
    );
}

#[test]
fn directories_and_ensemble_files_name_the_same_members() {
    let from_toml = Ensemble::from_toml(&models().join("ensemble.toml")).unwrap();
    let from_dir = Ensemble::from_dir(&models()).unwrap();
    let from_files = Ensemble::load(&seeds()).unwrap();
    assert_eq!(
        from_toml.spec().model_hashes(),
        from_files.spec().model_hashes()
    );
    assert_eq!(
        from_dir.spec().model_hashes(),
        from_files.spec().model_hashes()
    );
    let hashes = from_files.spec().model_hashes();
    assert!(hashes
        .iter()
        .all(|h| h.starts_with("sha256:") && h.len() == 71));
    assert_ne!(hashes[0], hashes[1]);
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let ensemble = Ensemble::load(&seeds()).unwrap();
    let n = ensemble.spec().pixels_per_frame();
    let err = ensemble
        .predict(&[FrameInput {
            pixels: vec![0.0; n - 1],
            speed: 1.0,
            region: 0,
        }])
        .unwrap_err();
    assert!(err.to_string().contains("pixel values"), "{err}");
    let err = ensemble
        .predict(&[FrameInput {
            pixels: vec![0.0; n],
            speed: 1.0,
            region: 6,
        }])
        .unwrap_err();
    assert!(err.to_string().contains("region input 6"), "{err}");
    let err = ensemble
        .predict(&[FrameInput {
            pixels: vec![0.0; n],
            speed: f32::NAN,
            region: 0,
        }])
        .unwrap_err();
    assert!(err.to_string().contains("speed"), "{err}");
    assert!(ensemble.predict(&[]).unwrap().is_empty());
}

#[test]
fn ensemble_is_shareable_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Ensemble>();
    let ensemble = std::sync::Arc::new(Ensemble::load(&seeds()).unwrap());
    let n = ensemble.spec().pixels_per_frame();
    let handles: Vec<_> = (0..4)
        .map(|i| {
            let e = ensemble.clone();
            std::thread::spawn(move || {
                e.predict(&[FrameInput {
                    pixels: vec![0.5; n],
                    speed: i as f32,
                    region: 1,
                }])
                .unwrap()
            })
        })
        .collect();
    let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    // Same image, different speeds: different labels, each computed without interference.
    assert_ne!(
        results[0][0].branches[1].mean,
        results[3][0].branches[1].mean
    );
}

#[test]
fn fixture_region_maps_are_valid_sealed_maps() {
    for name in ["regions.json", "regions-other.json"] {
        let map = anyd_regions::RegionMap::load(&fixtures().join(name)).unwrap();
        assert_eq!(map.cities.len(), 2, "{name}");
    }
}

/// A model from another codebase (the authors' h2xlab/anyd interface: BGR 225×400, a city index,
/// one normalised branch, seed 2 with a fixed batch of 1) runs through the `[interface]` table,
/// with no change to the model files, and gives what Python onnxruntime gives on the same frames
/// with the documented preprocessing. Cities outside the table get its `other_city`.
#[test]
fn a_foreign_interface_is_mapped_onto_anyds() {
    use anyd_pseudolabel::load_image;
    use anyd_pseudolabel::JpegDecoding;
    let dir = tempfile::tempdir().unwrap();
    let fixture = |args: &[&std::ffi::OsStr]| {
        let out = std::process::Command::new(python())
            .arg(fixtures().join("foreign_models.py"))
            .args(args)
            .output()
            .expect("python (scripts/setup.sh makes .venv)");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        out.stdout
    };
    fixture(&["make".as_ref(), dir.path().as_os_str()]);
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data");
    // Two cities of the table and MTV, which it lacks; frames of the sample set.
    let frames: Vec<serde_json::Value> =
        std::fs::read_to_string(data.join("frames/manifest.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|e| ["PIT", "MIA", "MTV"].contains(&e["city"].as_str().unwrap()))
            .step_by(20)
            .take(7)
            .collect();
    assert!(
        frames.iter().any(|e| e["city"] == "MTV"),
        "a city outside the table"
    );
    let manifest = dir.path().join("frames.jsonl");
    let lines: Vec<String> = frames
        .iter()
        .map(|e| {
            let mut e = e.clone();
            e["path"] = data
                .join("frames")
                .join(e["path"].as_str().unwrap())
                .to_string_lossy()
                .into();
            e.to_string()
        })
        .collect();
    std::fs::write(&manifest, lines.join("\n") + "\n").unwrap();
    let want: serde_json::Value = serde_json::from_slice(&fixture(&[
        "reference".as_ref(),
        dir.path().as_os_str(),
        manifest.as_os_str(),
    ]))
    .unwrap();

    let ensemble = Ensemble::from_toml(&dir.path().join("ensemble.toml")).unwrap();
    assert_eq!(ensemble.spec().input_size, (225, 400));
    assert_eq!(ensemble.spec().channel_order, "BGR");
    let map = anyd_regions::RegionMap::load(&data.join("regions.json")).unwrap();
    let region_inputs = ensemble.region_inputs(&map).unwrap();
    let index = anyd_regions::RegionIndex::new(&map);
    let inputs: Vec<FrameInput> = frames
        .iter()
        .map(|e| {
            let city = e["city"].as_str().unwrap();
            let region = index.city_region(city).unwrap().region;
            FrameInput {
                pixels: load_image(
                    &data.join("frames").join(e["path"].as_str().unwrap()),
                    (225, 400),
                    JpegDecoding::Exact,
                )
                .unwrap(),
                speed: e["speed"].as_f64().unwrap() as f32,
                region: region_inputs[region],
            }
        })
        .collect();
    let got = ensemble.predict(&inputs).unwrap();
    for (i, (g, w)) in got.iter().zip(want.as_array().unwrap()).enumerate() {
        assert_eq!(
            inputs[i].region,
            w["city_input"].as_i64().unwrap(),
            "frame {i}: city input"
        );
        for b in 0..3 {
            let what = format!("frame {i} ({}) branch {b}", frames[i]["city"]);
            let mean: Vec<f32> = g.branches[b].mean.iter().flatten().copied().collect();
            let want_mean = serde_json::json!(flatten_points(&w["branches"][b]["mean"]));
            assert_close(&format!("{what} mean"), &mean, &want_mean, 1e-3);
            assert_close(
                &format!("{what} variance"),
                &g.branches[b].variance,
                &w["branches"][b]["variance"],
                1e-3,
            );
        }
    }
    // The branches differ: the command input was fed in the model's order.
    assert_ne!(got[0].branches[0].mean, got[0].branches[2].mean);

    // The batch job feeds them the same way: GPS frames get their neighbourhood's city index, and
    // the labels name the map's region ids.
    let mut config = anyd_pseudolabel::RunConfig::with_defaults(dir.path().join("run"));
    config.models = vec![dir.path().join("ensemble.toml")];
    config.sources = vec![anyd_pseudolabel::Source::Manifest(manifest.clone())];
    config.region_map = data.join("regions.json");
    config.filter = anyd_pseudolabel::Filter::Keep {
        fraction: 1.0,
        per_city: false,
    };
    config.options.batch_size = 4;
    config.progress = anyd_pseudolabel::Progress::Quiet;
    let report = anyd_pseudolabel::run(&config).unwrap();
    assert_eq!(
        (report.summary.frames, report.summary.failed),
        (frames.len(), 0)
    );
    let labels = std::fs::read_to_string(dir.path().join("run/labels.jsonl")).unwrap();
    let labels: Vec<serde_json::Value> = labels
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(labels.len(), 3 * frames.len());
    for label in &labels {
        let i = frames.iter().position(|e| e["id"] == label["id"]).unwrap();
        let b = anyd_pseudolabel::COMMANDS
            .iter()
            .position(|c| label["command"] == *c)
            .unwrap();
        assert!(
            map.vocabulary.iter().any(|v| label["region"] == *v),
            "{label}"
        );
        let wp: Vec<f32> = flatten_points(&label["waypoints"])
            .iter()
            .map(|&v| v as f32)
            .collect();
        let want_mean = serde_json::json!(flatten_points(&want[i]["branches"][b]["mean"]));
        assert_close(
            &format!("label {} {}", label["id"], label["command"]),
            &wp,
            &want_mean,
            1e-3,
        );
    }

    // The same table without `other_city` refuses the map: MTV and the others would be misread.
    let toml_path = dir.path().join("ensemble.toml");
    let text = std::fs::read_to_string(&toml_path).unwrap();
    std::fs::write(&toml_path, text.replace("other_city = 10\n", "")).unwrap();
    let strict = Ensemble::from_toml(&toml_path).unwrap();
    let err = strict.region_inputs(&map).unwrap_err().to_string();
    assert!(err.contains("MTV") && err.contains("other_city"), "{err}");
    // Without the table at all, the model is refused at load time with a pointer to it.
    std::fs::write(
        &toml_path,
        "members = [\"seed0.onnx\", \"seed1.onnx\", \"seed2.onnx\"]\n",
    )
    .unwrap();
    let err = Ensemble::from_toml(&toml_path).unwrap_err().to_string();
    assert!(
        err.contains("seed0.onnx") && err.contains("[interface]"),
        "{err}"
    );
    // A bad field is named.
    std::fs::write(
        &toml_path,
        text.replace("channel_order = \"BGR\"", "channel_order = \"GBR\""),
    )
    .unwrap();
    let err = Ensemble::from_toml(&toml_path).unwrap_err().to_string();
    assert!(
        err.contains("channel_order") || err.contains("GBR"),
        "{err}"
    );
}
