//! What PIL-exact preprocessing costs against the previous path, side by side on one thread over
//! the same in-memory JPEGs: decoding with [`anyd_pseudolabel::decode`] (libjpeg-turbo)
//! vs the image crate, and resizing with [`anyd_pseudolabel::resize_bilinear`] (Pillow's
//! fixed-point algorithm, plain integer code, AVX2 build where the CPU has it) vs
//! fast_image_resize's SIMD bilinear. Prints µs per frame and the ratios (new / old; < 1 is
//! faster).
//!
//! ```text
//! cargo run --release -p anyd-pseudolabel --example pixels_cost -- [DIR=data/frames] [ROUNDS=5] [HxW=48x80]
//! ```

use std::path::PathBuf;
use std::time::Instant;

use fast_image_resize::{
    images::Image, images::ImageRef, FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer,
};

fn jpegs(dir: &std::path::Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let p = entry?.path();
        if p.is_dir() {
            jpegs(&p, out)?;
        } else if p.extension().is_some_and(|e| e == "jpg" || e == "jpeg") {
            out.push(p);
        }
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().unwrap_or_else(|| "data/frames".into()));
    let rounds: usize = args.next().map(|r| r.parse()).transpose()?.unwrap_or(5);
    let (h, w): (u32, u32) = match args.next() {
        Some(s) => {
            let (h, w) = s.split_once('x').ok_or("size is HxW, e.g. 48x80")?;
            (h.parse()?, w.parse()?)
        }
        None => (48, 80),
    };
    let mut paths = Vec::new();
    jpegs(&dir, &mut paths)?;
    paths.sort();
    let files: Vec<Vec<u8>> = paths.iter().map(std::fs::read).collect::<Result<_, _>>()?;
    if files.is_empty() {
        return Err(format!("no JPEGs under {}", dir.display()).into());
    }
    let decoded: Vec<image::RgbImage> = files
        .iter()
        .map(|b| anyd_pseudolabel::decode(b))
        .collect::<Result<_, _>>()?;
    let n = (files.len() * rounds) as f64;
    // Each contender runs over every file `rounds` times; the checksum keeps the work observable.
    let time = |f: &mut dyn FnMut() -> u64| {
        let start = Instant::now();
        let mut sum = 0u64;
        for _ in 0..rounds {
            sum = sum.wrapping_add(f());
        }
        (start.elapsed().as_secs_f64() * 1e6 / n, sum)
    };
    let (turbo, _) = time(&mut || {
        files
            .iter()
            .map(|b| anyd_pseudolabel::decode(b).unwrap().as_raw()[0] as u64)
            .sum()
    });
    let (image_crate, _) = time(&mut || {
        files
            .iter()
            .map(|b| image::load_from_memory(b).unwrap().into_rgb8().as_raw()[0] as u64)
            .sum()
    });
    let (pil, _) = time(&mut || {
        decoded
            .iter()
            .map(|img| anyd_pseudolabel::resize_bilinear(img, w, h).as_raw()[0] as u64)
            .sum()
    });
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    let (fir, _) = time(&mut || {
        decoded
            .iter()
            .map(|img| {
                let (iw, ih) = img.dimensions();
                let src = ImageRef::new(iw, ih, img.as_raw(), PixelType::U8x3).unwrap();
                let mut dst = Image::new(w, h, PixelType::U8x3);
                Resizer::new().resize(&src, &mut dst, &options).unwrap();
                dst.buffer()[0] as u64
            })
            .sum()
    });
    let (sw, sh) = decoded[0].dimensions();
    println!(
        "{} JPEGs ({sw}×{sh} first) → {w}×{h}, {rounds} rounds, one thread",
        files.len()
    );
    println!("decode  libjpeg-turbo {turbo:8.1} µs   image crate       {image_crate:8.1} µs   ratio {:.2}", turbo / image_crate);
    println!(
        "resize  Pillow-exact  {pil:8.1} µs   fast_image_resize {fir:8.1} µs   ratio {:.2}",
        pil / fir
    );
    println!(
        "total   new           {:8.1} µs   old               {:8.1} µs   ratio {:.2}",
        turbo + pil,
        image_crate + fir,
        (turbo + pil) / (image_crate + fir)
    );
    Ok(())
}
