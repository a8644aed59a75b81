//! The benchmark's upper bound: the ensemble run by ONNX Runtime on pre-built tensors (no reading,
//! decoding, resizing or writing) at a given batch size. Prints one JSON line.
//!
//! The ONNX Runtime flags are those of `anyd pseudolabel run`, with the same defaults
//! ([`EnsembleOptions::default`]), so the bound runs the models exactly as the pipeline does.
//! `--lanes N` runs N batches at once, each lane taking the next (1, the default, is the bound the
//! benchmark's target was set on; `--lanes pipeline` is what `anyd pseudolabel run` does:
//! [`EnsembleOptions::batches_in_flight`]).
//!
//! ```text
//! cargo run --release -p anyd-pseudolabel --example ort_bound -- \
//!     --model data/models --frames 2000 --batch-size 32 [--lanes N|pipeline] \
//!     [--ort-threads N] [--sequential-members] [--ort-spinning] [--graph-optimization all]
//! ```

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::time::Instant;

use anyd_pseudolabel::{Ensemble, EnsembleOptions, GraphOptimization};

#[path = "support/synthetic.rs"]
mod synthetic;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut models = Vec::new();
    let (mut frames, mut batch, mut threads) = (2000usize, 32usize, None);
    let (mut sequential, mut spinning, mut optimization) = (false, false, GraphOptimization::All);
    let mut lanes: Option<usize> = Some(1); // None: the pipeline's
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--model" => models.push(PathBuf::from(value()?)),
            "--frames" => frames = value()?.parse()?,
            "--batch-size" => batch = value()?.parse()?,
            "--ort-threads" => threads = Some(value()?.parse()?),
            "--sequential-members" => sequential = true,
            "--ort-spinning" => spinning = true,
            "--graph-optimization" => optimization = value()?.parse()?,
            "--lanes" => {
                lanes = match value()?.as_str() {
                    "pipeline" => None,
                    n => Some(n.parse::<usize>().ok().filter(|&n| n >= 1).ok_or_else(|| {
                        format!("--lanes: {n} is neither a number >= 1 nor `pipeline`")
                    })?),
                }
            }
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    if models.is_empty() {
        models.push(anyd_io::default_data_dir().join("models"));
    }
    // As `anyd pseudolabel run` takes its flags (no --ort-threads: `intra_op_threads`' default).
    let options = EnsembleOptions {
        sequential_members: sequential,
        ort_spinning: spinning,
        graph_optimization: optimization,
        ort_threads: threads,
    };
    // Loading (the runtime and the sessions) and the first batch are timed apart from the rest:
    // `seconds` is the steady state (after a warm-up batch), `seconds_from_start` what a job that
    // labels `frames` frames spends in ONNX Runtime from its start: the load, the warm-up batch as
    // its first batch, and the loop up to the same frame count.
    let loading = Instant::now();
    let ensemble = Ensemble::open(&models, &options)?;
    let load_seconds = loading.elapsed().as_secs_f64();
    let (pixels, speed, region) = synthetic::inputs(ensemble.spec(), batch);
    let per = ensemble.spec().pixels_per_frame();
    let warming = Instant::now();
    ensemble.predict_batch(&pixels, &speed, &region)?; // warm-up
    let warm_up_seconds = warming.elapsed().as_secs_f64();
    let lanes = lanes.unwrap_or_else(|| options.batches_in_flight());
    let start = Instant::now();
    // Each lane takes the next batch's frames (`taken`) until `frames` are taken; `from_start`
    // is set by the batch that brings the labelled frames to `frames - batch`.
    let (taken, labelled) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let from_start_after = frames.saturating_sub(batch);
    let from_start = OnceLock::new();
    if from_start_after == 0 {
        from_start.get_or_init(|| load_seconds + warm_up_seconds);
    }
    let lane = || -> Result<f64, anyd_pseudolabel::ModelError> {
        let mut checksum = 0f64;
        loop {
            let first = taken.fetch_add(batch, Ordering::Relaxed);
            if first >= frames {
                return Ok(checksum);
            }
            let n = batch.min(frames - first);
            let stats = ensemble.predict_batch(&pixels[..n * per], &speed[..n], &region[..n])?;
            checksum += stats
                .iter()
                .map(|s| s.branches[1].score as f64)
                .sum::<f64>();
            if labelled.fetch_add(n, Ordering::Relaxed) + n >= from_start_after {
                from_start
                    .get_or_init(|| load_seconds + warm_up_seconds + start.elapsed().as_secs_f64());
            }
        }
    };
    let checksums: Vec<_> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..lanes).map(|_| scope.spawn(lane)).collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a lane does not panic"))
            .collect()
    });
    let secs = start.elapsed().as_secs_f64();
    let checksum = checksums.into_iter().sum::<Result<f64, _>>()?;
    let done = labelled.load(Ordering::Relaxed);
    let from_start = *from_start
        .get()
        .expect("set once the lanes reach frames - batch");
    println!(
        "{}",
        serde_json::json!({"frames": done, "seconds": secs, "frames_per_s": done as f64 / secs,
            "load_seconds": load_seconds, "warm_up_seconds": warm_up_seconds,
            "seconds_from_start": from_start, "frames_per_s_from_start": done as f64 / from_start,
            "batch_size": batch, "lanes": lanes, "ort": options.describe(), "checksum": checksum})
    );
    Ok(())
}
