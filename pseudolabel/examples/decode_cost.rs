//! What preprocessing costs per frame, on one thread: JPEG/PNG decode, then resize + CHW layout to
//! the model input, for both of the pipeline's JPEG decodings ([`JpegDecoding::decode`]: the
//! default `exact`, and `--jpeg-decoding draft`), grouped by source size. Files
//! are read into memory first, so disk time is not counted. Prints one JSON line per source size
//! and one for all frames. (`SCALES=1,2,4,0.75 bash bench/pseudolabel.sh 5000` makes the frames.)
//!
//! ```text
//! cargo run --release -p anyd-pseudolabel --example decode_cost -- \
//!     --manifest .anyd/bench-pseudolabel/frames-5000-x1_2_4_0.75/manifest.jsonl [--size 48x80] [--rounds 3]
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyd_pseudolabel::{model_input, JpegDecoding};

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
    // (width, height) -> (frames, seconds: exact decode, exact resize, draft decode, draft resize)
    let mut by_size: BTreeMap<(u32, u32), (usize, [f64; 4])> = BTreeMap::new();
    let mut checksum = 0f64;
    for _ in 0..rounds {
        for bytes in &files {
            let t0 = Instant::now();
            let exact = JpegDecoding::Exact.decode(bytes, usize::MAX, size)?;
            let t1 = Instant::now();
            let a = model_input(&exact, size);
            let t2 = Instant::now();
            let draft = JpegDecoding::Draft.decode(bytes, usize::MAX, size)?;
            let t3 = Instant::now();
            let b = model_input(&draft, size);
            let t4 = Instant::now();
            checksum += (a[a.len() / 2] + b[b.len() / 2]) as f64;
            let e = by_size.entry(exact.dimensions()).or_default();
            e.0 += 1;
            for (k, (from, to)) in [(t0, t1), (t1, t2), (t2, t3), (t3, t4)].iter().enumerate() {
                e.1[k] += (*to - *from).as_secs_f64();
            }
        }
    }
    let us = |s: f64, n: usize| (s / n as f64 * 1e7).round() / 10.0;
    let line = |label: String, (n, t): (usize, [f64; 4])| {
        println!(
            "{}",
            serde_json::json!({"source": label, "frames": n,
                "exact": {"decode_us": us(t[0], n), "resize_us": us(t[1], n), "total_us": us(t[0] + t[1], n)},
                "draft": {"decode_us": us(t[2], n), "resize_us": us(t[3], n), "total_us": us(t[2] + t[3], n)}})
        )
    };
    let mut all = (0, [0.0; 4]);
    for (&(w, h), &v) in &by_size {
        line(format!("{w}x{h}"), v);
        all.0 += v.0;
        for k in 0..4 {
            all.1[k] += v.1[k];
        }
    }
    line("all".into(), all);
    eprintln!("checksum {checksum}");
    Ok(())
}
