//! Writes the pixels `anyd pseudolabel run` feeds the models, as lossless PNGs at the model input
//! size, with a manifest listing them: the Python evaluation run on these reads exactly the Rust
//! pipeline's inputs, so `bench/eval_parity.sh` can tell a preprocessing difference (decoder,
//! resize) from a model or metric one.
//!
//! ```sh
//! cargo run --release -p anyd-pseudolabel --example preprocess_dump -- MANIFEST OUT_DIR HxW
//! ```
//!
//! Images only (manifest lines with a `path` to a JPEG/PNG); every other field is copied as is.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use anyd_pseudolabel::{load_image, JpegDecoding};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [manifest, out, size] = args.as_slice() else {
        return Err("usage: preprocess_dump MANIFEST OUT_DIR HxW".into());
    };
    let (h, w) = size
        .split_once('x')
        .and_then(|(h, w)| Some((h.parse::<usize>().ok()?, w.parse::<usize>().ok()?)))
        .ok_or_else(|| format!("size {size:?}: expected HxW, e.g. 48x80"))?;
    let manifest = Path::new(manifest);
    let base = manifest.parent().unwrap_or(Path::new("."));
    let out = PathBuf::from(out);
    std::fs::create_dir_all(&out)?;
    let mut listing = std::io::BufWriter::new(std::fs::File::create(out.join("manifest.jsonl"))?);
    let file = std::fs::File::open(manifest).map_err(|e| format!("{}: {e}", manifest.display()))?;
    for (n, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let mut rec: serde_json::Value = serde_json::from_str(&line)
            .map_err(|e| format!("{}:{}: {e}", manifest.display(), n + 1))?;
        let path = rec["path"]
            .as_str()
            .ok_or_else(|| format!("{}:{}: no \"path\"", manifest.display(), n + 1))?
            .to_string();
        // The pipeline's own decode + resize; CHW floats are px / 255, so rounding recovers px.
        let chw = load_image(&base.join(&path), (h, w), JpegDecoding::Exact)?;
        let plane = h * w;
        let mut rgb = vec![0u8; plane * 3];
        for (i, px) in rgb.chunks_exact_mut(3).enumerate() {
            for (c, v) in px.iter_mut().enumerate() {
                *v = (chw[c * plane + i] * 255.0).round() as u8;
            }
        }
        let rel = Path::new(&path).with_extension("png");
        let dst = out.join(&rel);
        std::fs::create_dir_all(dst.parent().unwrap_or(&out))?;
        image::save_buffer(
            &dst,
            &rgb,
            w as u32,
            h as u32,
            image::ExtendedColorType::Rgb8,
        )?;
        rec["path"] = rel.to_string_lossy().into_owned().into();
        serde_json::to_writer(&mut listing, &rec)?;
        listing.write_all(b"\n")?;
    }
    listing.flush()?;
    Ok(())
}
