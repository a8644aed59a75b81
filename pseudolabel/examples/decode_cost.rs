//! What preprocessing costs per frame, on one thread: JPEG/PNG decode, then resize + CHW layout to
//! the model input (the pipeline's exact path, [`anyd_pseudolabel::ensemble::preprocess`]), grouped
//! by source size. Files are read into memory first, so disk time is not counted. Prints one JSON
//! line per source size and one for all frames.
//!
//! ```text
//! cargo run --release -p anyd-pseudolabel --example decode_cost -- \
//!     --manifest .anyd/bench-pseudolabel/frames-1000/manifest.jsonl [--size 48x80] [--rounds 3]
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut manifest = None;
    let (mut size, mut rounds) = ((48usize, 80usize), 3usize);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--manifest" => manifest = Some(PathBuf::from(value()?)),
            "--size" => {
                let v = value()?;
                let (h, w) = v.split_once('x').ok_or("--size is HxW, e.g. 48x80")?;
                size = (h.parse()?, w.parse()?);
            }
            "--rounds" => rounds = value()?.parse()?,
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let manifest = manifest.ok_or("--manifest M.jsonl is required")?;
    let base = manifest.parent().unwrap_or(std::path::Path::new("."));
    let mut files = Vec::new();
    for line in std::fs::read_to_string(&manifest)?
        .lines()
        .filter(|l| !l.trim().is_empty())
    {
        let entry: serde_json::Value = serde_json::from_str(line)?;
        let path = entry["path"]
            .as_str()
            .ok_or("a manifest line has no path")?;
        files.push(std::fs::read(base.join(path))?);
    }
    // (width, height) -> (frames, decode seconds, resize seconds)
    let mut by_size: BTreeMap<(u32, u32), (usize, f64, f64)> = BTreeMap::new();
    let mut checksum = 0f64;
    for _ in 0..rounds {
        for bytes in &files {
            let t0 = Instant::now();
            let image = image::load_from_memory(bytes)?;
            let t1 = Instant::now();
            let pixels = anyd_pseudolabel::ensemble::preprocess(&image, size);
            let t2 = Instant::now();
            checksum += pixels[pixels.len() / 2] as f64;
            let e = by_size.entry((image.width(), image.height())).or_default();
            e.0 += 1;
            e.1 += (t1 - t0).as_secs_f64();
            e.2 += (t2 - t1).as_secs_f64();
        }
    }
    let line = |label: String, (n, d, r): (usize, f64, f64)| {
        println!(
            "{}",
            serde_json::json!({"source": label, "frames": n,
                "decode_us": (d / n as f64 * 1e7).round() / 10.0,
                "resize_us": (r / n as f64 * 1e7).round() / 10.0,
                "total_us": ((d + r) / n as f64 * 1e7).round() / 10.0})
        )
    };
    let mut all = (0, 0.0, 0.0);
    for (&(w, h), &v) in &by_size {
        line(format!("{w}x{h}"), v);
        all = (all.0 + v.0, all.1 + v.1, all.2 + v.2);
    }
    line("all".into(), all);
    eprintln!("checksum {checksum}");
    Ok(())
}
