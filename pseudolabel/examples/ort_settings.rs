//! ONNX Runtime settings side by side: the ensemble on pre-built tensors (no I/O) under several
//! [`EnsembleOptions`] and batch sizes, interleaved in rounds so that load from other processes hits
//! every setting alike. Prints one JSON line per (setting, batch size) with the median frames/s and
//! the ratio to ONNX Runtime's own defaults at the same batch size.
//!
//! ```text
//! cargo run --release -p anyd-pseudolabel --example ort_settings -- \
//!     --model data/models --frames 640 --rounds 5 --batch-sizes 32,64,128
//! ```

use std::path::PathBuf;
use std::time::Instant;

use anyd_pseudolabel::{Ensemble, EnsembleOptions, GraphOptimization};

#[path = "support/synthetic.rs"]
mod synthetic;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut models = Vec::new();
    let (mut frames, mut rounds, mut batches) = (640usize, 5usize, vec![32usize, 64, 128]);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--model" => models.push(PathBuf::from(value()?)),
            "--frames" => frames = value()?.parse()?,
            "--rounds" => rounds = value()?.parse()?,
            "--batch-sizes" => {
                batches = value()?
                    .split(',')
                    .map(|b| b.trim().parse())
                    .collect::<Result<_, _>>()?
            }
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    if models.is_empty() {
        models.push(anyd_io::default_data_dir().join("models"));
    }
    let cpus = std::thread::available_parallelism().map_or(2, |n| n.get());
    let ort = EnsembleOptions::ort_defaults();
    let settings: Vec<(&str, EnsembleOptions)> = vec![
        ("ort defaults", ort),
        (
            "in turn, spinning off",
            EnsembleOptions {
                ort_spinning: false,
                ..ort
            },
        ),
        (
            "in turn, 1 thread",
            EnsembleOptions {
                ort_threads: Some(1),
                ..ort
            },
        ),
        ("parallel, 1 thread (default)", EnsembleOptions::default()),
        (
            "parallel, cpus threads, spinning off",
            EnsembleOptions {
                ort_threads: Some(cpus),
                ..EnsembleOptions::default()
            },
        ),
        (
            "parallel, 1 thread, extended",
            EnsembleOptions {
                graph_optimization: GraphOptimization::Extended,
                ..EnsembleOptions::default()
            },
        ),
        (
            "parallel, 1 thread, basic",
            EnsembleOptions {
                graph_optimization: GraphOptimization::Basic,
                ..EnsembleOptions::default()
            },
        ),
    ];
    let ensembles = settings
        .iter()
        .map(|(_, o)| Ensemble::open(&models, o))
        .collect::<Result<Vec<_>, _>>()?;
    let spec = ensembles[0].spec();
    let max_batch = *batches.iter().max().unwrap_or(&32);
    let (pixels, speed, region) = synthetic::inputs(spec, max_batch);
    let per = spec.pixels_per_frame();
    for e in &ensembles {
        e.predict_batch(&pixels, &speed, &region)?; // warm-up
    }
    // rates[setting][batch] = frames/s of each round
    let mut rates = vec![vec![Vec::new(); batches.len()]; settings.len()];
    let mut reference: Option<Vec<f32>> = None;
    for _ in 0..rounds {
        for (bi, &batch) in batches.iter().enumerate() {
            for (si, e) in ensembles.iter().enumerate() {
                let start = Instant::now();
                let mut done = 0;
                while done < frames {
                    let n = batch.min(frames - done);
                    let stats = e.predict_batch(&pixels[..n * per], &speed[..n], &region[..n])?;
                    // Every setting must compute the same thing (graph rewrites may reorder sums).
                    let scores: Vec<f32> = stats.iter().map(|s| s.branches[1].mean[4][1]).collect();
                    match &reference {
                        None if n == batch => reference = Some(scores),
                        Some(r) => {
                            let diff = r
                                .iter()
                                .zip(&scores)
                                .map(|(a, b)| (a - b).abs())
                                .fold(0f32, f32::max);
                            if diff > 1e-4 {
                                return Err(format!(
                                    "{}: waypoints differ by {diff}",
                                    settings[si].0
                                )
                                .into());
                            }
                        }
                        None => {}
                    }
                    done += n;
                }
                rates[si][bi].push(done as f64 / start.elapsed().as_secs_f64());
            }
        }
    }
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    for (bi, &batch) in batches.iter().enumerate() {
        let base = median(&rates[0][bi]);
        for (si, (name, options)) in settings.iter().enumerate() {
            let m = median(&rates[si][bi]);
            println!(
                "{}",
                serde_json::json!({"setting": name, "batch_size": batch, "frames_per_s": (m * 10.0).round() / 10.0,
                    "vs_ort_defaults": (m / base * 100.0).round() / 100.0, "options": options.describe(),
                    "rounds": rates[si][bi].iter().map(|r| r.round()).collect::<Vec<_>>()})
            );
        }
    }
    Ok(())
}
