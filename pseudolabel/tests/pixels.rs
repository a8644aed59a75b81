//! `pixels` against Pillow itself: decoding and bilinear resizing must give PIL's bytes exactly
//! (the training code's preprocessing, `anyd_train.data._decode`), on every sample frame, on random
//! PNGs of odd sizes, on JPEGs PIL encodes with every chroma subsampling, progressive, grayscale
//! and CMYK, and on YCCK JPEGs TurboJPEG encodes; and the DCT-scaled `draft` decode against PIL's
//! `Image.draft`. PIL's results come back as PNGs (lossless) from tests/fixtures/pil_pixels.py.
//! Video frames against the training code's video reader (`anyd_train.video_frames`, through
//! tests/fixtures/video_pixels.py), byte for byte.

mod common;

use std::path::{Path, PathBuf};

use anyd_pseudolabel::{decode, decode_draft, model_input, resize_bilinear};
use common::python_json;
use image::RgbImage;

/// Target sizes (width×height): the models' 80×48, a shrink by a non-integer factor with odd
/// sizes, and an enlargement of most sources.
const SIZES: [(u32, u32); 3] = [(80, 48), (31, 17), (200, 120)];

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn jpegs_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|e| e == "jpg" || e == "jpeg") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// A seeded xorshift64 generator: the same test pictures on every run.
fn xorshift(mut state: u64) -> impl FnMut() -> u64 {
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    }
}

/// Random-noise RGB PNGs (the hardest case for rounding: no two neighbours alike).
fn random_pngs(dir: &Path) -> Vec<PathBuf> {
    let mut random = xorshift(0x2545_f491_4f6c_dd1d);
    let mut next = move || (random() >> 24) as u8;
    // (height, width), as in the issue: 97×161 and 480×640 shrink to 48×80, 20×30 enlarges.
    [
        (97, 161),
        (161, 97),
        (480, 640),
        (20, 30),
        (48, 80),
        (7, 3),
        (1, 1),
    ]
    .iter()
    .map(|&(h, w)| {
        let img = RgbImage::from_fn(w, h, |_, _| image::Rgb([next(), next(), next()]));
        let p = dir.join(format!("noise-{h}x{w}.png"));
        img.save(&p).unwrap();
        p
    })
    .collect()
}

/// YCCK JPEGs (Adobe transform 2: CMYK stored as YCbCr + K, as Photoshop writes them), which PIL
/// cannot write, so TurboJPEG encodes them here; PIL and `decode` both let libjpeg turn them back
/// into CMYK. Smooth gradients plus noise, in sizes that need partial MCUs and, at 640×480, real
/// DCT scaling under draft.
fn ycck_jpegs(dir: &Path) -> Vec<PathBuf> {
    let mut random = xorshift(0x9e37_79b9_7f4a_7c15);
    let mut noise = move || (random() >> 58) as i32 - 32;
    [
        (97, 161, turbojpeg::Subsamp::Sub2x2),
        (17, 33, turbojpeg::Subsamp::None),
        (480, 640, turbojpeg::Subsamp::Sub2x1),
    ]
    .into_iter()
    .map(|(h, w, subsamp)| {
        let mut cmyk = Vec::with_capacity(4 * w * h);
        for y in 0..h {
            for x in 0..w {
                let base = [x * 255 / w, y * 255 / h, (x + y) % 256, (x * y) % 200];
                cmyk.extend(base.map(|v| (v as i32 + noise()).clamp(0, 255) as u8));
            }
        }
        let mut compressor = turbojpeg::Compressor::new().unwrap();
        compressor
            .set_colorspace(turbojpeg::Colorspace::YCCK)
            .unwrap();
        compressor.set_subsamp(subsamp).unwrap();
        compressor.set_quality(90).unwrap();
        let image = turbojpeg::Image {
            pixels: cmyk.as_slice(),
            width: w,
            pitch: 4 * w,
            height: h,
            format: turbojpeg::PixelFormat::CMYK,
        };
        let jpeg = compressor.compress_to_vec(image).unwrap();
        let header = turbojpeg::read_header(&jpeg).unwrap();
        assert_eq!(header.colorspace, turbojpeg::Colorspace::YCCK, "{h}×{w}");
        let p = dir.join(format!("ycck-{h}x{w}.jpg"));
        std::fs::write(&p, jpeg).unwrap();
        p
    })
    .collect()
}

struct PilCase {
    src: PathBuf,
    decoded: RgbImage,
    resized: Vec<((u32, u32), RgbImage)>,
    /// PIL's `draft("RGB", size)` decode for each size.
    draft: Vec<((u32, u32), RgbImage)>,
}

/// Runs PIL on `sources` (plus the JPEGs the script encodes itself), each resized to [`SIZES`]
/// and to its own extra sizes.
fn pil(work: &Path, sources: &[(PathBuf, Vec<(u32, u32)>)]) -> Vec<PilCase> {
    let list: String = sources
        .iter()
        .map(|(p, own)| {
            let own: Vec<String> = own.iter().map(|(w, h)| format!("{w}x{h}")).collect();
            format!("{}\t{}\n", p.display(), own.join(" "))
        })
        .collect();
    std::fs::write(work.join("sources.txt"), list).unwrap();
    let args = std::iter::once(work.display().to_string())
        .chain(SIZES.iter().map(|(w, h)| format!("{w}x{h}")));
    let listing = python_json("pil_pixels.py", args);
    let load = |p: &serde_json::Value| image::open(p.as_str().unwrap()).unwrap().into_rgb8();
    let by_size = |m: &serde_json::Value| -> Vec<((u32, u32), RgbImage)> {
        m.as_object()
            .unwrap()
            .iter()
            .map(|(size, path)| {
                let (w, h) = size.split_once('x').unwrap();
                ((w.parse().unwrap(), h.parse().unwrap()), load(path))
            })
            .collect()
    };
    listing
        .as_array()
        .unwrap()
        .iter()
        .map(|case| PilCase {
            src: PathBuf::from(case["src"].as_str().unwrap()),
            decoded: load(&case["decoded"]),
            resized: by_size(&case["resized"]),
            draft: by_size(&case["draft"]),
        })
        .collect()
}

/// Sources with no sizes of their own.
fn plain(paths: Vec<PathBuf>) -> Vec<(PathBuf, Vec<(u32, u32)>)> {
    paths.into_iter().map(|p| (p, Vec::new())).collect()
}

/// Count of differing bytes and the largest difference, for a failure message worth reading.
fn diff(a: &RgbImage, b: &RgbImage) -> String {
    if a.dimensions() != b.dimensions() {
        return format!("sizes {:?} vs {:?}", a.dimensions(), b.dimensions());
    }
    let (n, max) = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .filter(|(x, y)| x != y)
        .fold((0, 0), |(n, m), (x, y)| (n + 1, m.max(x.abs_diff(*y))));
    format!("{n} of {} bytes differ, by up to {max}", a.as_raw().len())
}

fn check(cases: &[PilCase]) -> usize {
    let mut failures = Vec::new();
    let mut compared = 0;
    for case in cases {
        let bytes = std::fs::read(&case.src).unwrap();
        let ours = decode(&bytes).unwrap_or_else(|e| panic!("{}: {e}", case.src.display()));
        if ours != case.decoded {
            failures.push(format!(
                "{} decoded: {}",
                case.src.display(),
                diff(&ours, &case.decoded)
            ));
        }
        // Resize PIL's own decode, so a decoder difference cannot hide or fake a resize one.
        for ((w, h), want) in &case.resized {
            let got = resize_bilinear(&case.decoded, *w, *h);
            compared += 1;
            if &got != want {
                failures.push(format!(
                    "{} resized to {w}×{h}: {}",
                    case.src.display(),
                    diff(&got, want)
                ));
            }
        }
        for ((w, h), want) in &case.draft {
            let got = decode_draft(&bytes, usize::MAX, (*w as usize, *h as usize)).unwrap();
            if &got != want {
                failures.push(format!(
                    "{} draft-decoded for {w}×{h}: {}",
                    case.src.display(),
                    diff(&got, want)
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} cases differ from PIL:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
    compared
}

#[test]
fn decoding_and_resizing_equal_pil_byte_for_byte() {
    let work = tempfile::tempdir().unwrap();
    let mut sources = plain(jpegs_under(&repo().join("data/frames")));
    let sample_frames = sources.len();
    assert!(
        sample_frames >= 300,
        "data/frames has {sample_frames} JPEGs"
    );
    sources.extend(plain(random_pngs(work.path())));
    sources.extend(plain(ycck_jpegs(work.path())));
    let cases = pil(work.path(), &sources);
    // The script adds its own JPEGs: 7 sizes × 6 codings.
    assert_eq!(cases.len(), sources.len() + 42);
    let compared = check(&cases);
    assert_eq!(compared, cases.len() * SIZES.len());
    // The draft comparisons include real DCT scaling (PIL shrank these while decoding).
    let scaled: Vec<_> = cases
        .iter()
        .flat_map(|c| c.draft.iter().map(move |(_, d)| (c, d)))
        .filter(|(c, d)| d.dimensions() != c.decoded.dimensions())
        .map(|(c, d)| c.decoded.width() / d.width())
        .collect();
    for factor in [2, 4, 8] {
        assert!(
            scaled.contains(&factor),
            "no draft case scaled by 1/{factor}"
        );
    }
}

/// The order of the two passes matters (the intermediate is rounded to bytes) and Pillow picks it
/// by the sizes: random noise pictures, each resized to many random sizes, including the ties of
/// the rule (`h − H = 2·(w − W)`), upscaling on one axis and shrinking on the other.
#[test]
fn both_pass_orders_equal_pil_on_random_sizes() {
    let work = tempfile::tempdir().unwrap();
    let mut random = xorshift(0x9e37_79b9_7f4a_7c15);
    let mut next = move |n: u32| (random() % n as u64) as u32;
    let mut sources = Vec::new();
    for i in 0..12 {
        let (w, h) = (2 + next(250), 2 + next(250));
        let img = RgbImage::from_fn(w, h, |_, _| {
            image::Rgb([next(256) as u8, next(256) as u8, next(256) as u8])
        });
        let p = work.path().join(format!("noise-{i}.png"));
        img.save(&p).unwrap();
        let mut sizes: Vec<(u32, u32)> = (0..12).map(|_| (1 + next(300), 1 + next(300))).collect();
        // Ties: the height shrinks by exactly twice the width's shrink (rows first), and by one
        // pixel more (columns first).
        let dw = 1 + next(w.min(h / 2).max(2) - 1).min(w - 1);
        if h > 2 * dw + 1 {
            sizes.push((w - dw, h - 2 * dw));
            sizes.push((w - dw, h - 2 * dw - 1));
        }
        sizes.retain(|s| !SIZES.contains(s));
        sizes.sort();
        sizes.dedup();
        sources.push((p, sizes));
    }
    let wanted: usize = sources.iter().map(|(_, s)| s.len() + SIZES.len()).sum();
    let cases = pil(work.path(), &sources);
    let mine = &cases[..sources.len()];
    assert_eq!(check(mine), wanted);
}

#[test]
fn model_input_is_pil_pixels_over_255() {
    let work = tempfile::tempdir().unwrap();
    let frame = jpegs_under(&repo().join("data/frames")).remove(0);
    let case = pil(work.path(), &plain(vec![frame.clone()])).remove(0);
    let rgb = decode(&std::fs::read(&frame).unwrap()).unwrap();
    let input = model_input(&rgb, (48, 80));
    let want = case
        .resized
        .iter()
        .find(|(size, _)| *size == (80, 48))
        .unwrap();
    let plane = 48 * 80;
    assert_eq!(input.len(), 3 * plane);
    for (i, px) in want.1.pixels().enumerate() {
        for c in 0..3 {
            assert_eq!(
                input[c * plane + i],
                px.0[c] as f32 / 255.0,
                "pixel {i} channel {c}"
            );
        }
    }
}

/// The benchmark's unlabelled pool (6,176 JPEGs, made by `anyd_bench.generate`; not committed):
/// `cargo test -p anyd-pseudolabel --test pixels -- --ignored`.
#[test]
#[ignore = "needs the benchmark pool in .anyd/bench/pool"]
fn the_benchmark_pool_equals_pil() {
    let pool = repo().join(".anyd/bench/pool");
    let sources = jpegs_under(&pool);
    assert!(!sources.is_empty(), "no JPEGs under {}", pool.display());
    let work = tempfile::tempdir().unwrap();
    let cases = pil(work.path(), &plain(sources));
    check(&cases);
}

/// Runs ffmpeg with `args` (after `-v error -y`), which must succeed.
fn ffmpeg(args: &[&str]) {
    let status = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-nostdin"])
        .args(args)
        .status()
        .expect("ffmpeg (scripts/setup.sh installs it)");
    assert!(status.success(), "ffmpeg {args:?}");
}

/// Clips that take every path of the video pixels: odd sizes (chroma planes rounded up), a
/// full-range `yuvj420p` clip, a BT.709-tagged 720p one (many taps: the AVX2 kernels' groups),
/// a 4:2:2 one (ffmpeg converts it to 4:2:0), a rotated phone clip (ffmpeg turns it upright), and
/// a tiny one the model input enlarges. Returns (file name, frames, matrix, full-range format).
fn video_clips(dir: &Path) -> Vec<(&'static str, usize, &'static str, bool)> {
    let noisy = |size: &str| format!("testsrc2=size={size}:rate=10,noise=alls=30:allf=t+u");
    // (file, lavfi source, encoder options, frames, matrix, full-range format)
    type Clip<'a> = (&'a str, String, &'a [&'a str], usize, &'a str, bool);
    let clips: [Clip; 6] = [
        (
            "odd.mp4",
            noisy("161x97"),
            &["-pix_fmt", "yuv420p"],
            7,
            "bt601",
            false,
        ),
        (
            "full.mp4",
            noisy("98x62"),
            &["-pix_fmt", "yuvj420p", "-color_range", "pc"],
            5,
            "bt601",
            true,
        ),
        (
            "hd.mp4",
            noisy("1280x720"),
            &[
                "-pix_fmt",
                "yuv420p",
                "-colorspace",
                "bt709",
                "-color_primaries",
                "bt709",
                "-color_trc",
                "bt709",
            ],
            4,
            "bt709",
            false,
        ),
        (
            "c422.mkv",
            noisy("90x50"),
            &["-pix_fmt", "yuv422p", "-profile:v", "high422"],
            4,
            "bt601",
            false,
        ),
        (
            "rotated.mp4",
            noisy("96x64"),
            &["-pix_fmt", "yuv420p", "-metadata:s:v:0", "rotate=90"],
            3,
            "bt601",
            false,
        ),
        (
            "tiny.mp4",
            noisy("40x24"),
            &["-pix_fmt", "yuv420p", "-colorspace", "bt2020nc"],
            3,
            "bt2020nc",
            false,
        ),
    ];
    clips
        .into_iter()
        .map(|(name, source, args, frames, matrix, full)| {
            let path = dir.join(name);
            let frames_arg = frames.to_string();
            let mut all = vec![
                "-f",
                "lavfi",
                "-i",
                &source,
                "-frames:v",
                &frames_arg,
                "-c:v",
                "libx264",
            ];
            all.extend_from_slice(args);
            all.push(path.to_str().unwrap());
            ffmpeg(&all);
            (name, frames, matrix, full)
        })
        .collect()
}

/// Video frames: the pixels `anyd pseudolabel` feeds its models equal the training code's video
/// reader's (`anyd_train.video_frames.decode_clip`: the same ffmpeg YUV, each plane resized with
/// PIL's bilinear, the documented integer conversion) byte for byte, frame for frame, on every
/// clip of [`video_clips`], at the models' size and at a size that enlarges; the probe finds each
/// clip's matrix and range.
#[test]
fn video_frames_equal_the_python_reference() {
    use anyd_pseudolabel::{decode_video, work_order, FrameKind, Source, VideoOptions};
    let work = tempfile::tempdir().unwrap();
    let clips = video_clips(work.path());
    let manifest = work.path().join("clips.jsonl");
    let lines: Vec<String> = clips
        .iter()
        .map(|(name, ..)| format!(r#"{{"path": "{name}", "city": "PIT", "fps": 10}}"#))
        .collect();
    std::fs::write(&manifest, lines.join("\n")).unwrap();
    // Every frame: sampled at the clips' own rate.
    let options = VideoOptions {
        sample_rate: 10.0,
        ..VideoOptions::default()
    };
    let order = work_order(&[Source::Manifest(manifest)], &options, &Default::default()).unwrap();
    for (h, w) in [(48usize, 80usize), (37, 120)] {
        let mut args = vec![h.to_string(), w.to_string()];
        for (name, ..) in &clips {
            args.push(work.path().join(name).display().to_string());
            args.push(
                work.path()
                    .join(format!("{name}.{h}x{w}.u8"))
                    .display()
                    .to_string(),
            );
        }
        let listing = python_json("video_pixels.py", &args);
        for (i, (name, frames, matrix, full)) in clips.iter().enumerate() {
            let info = &listing[i];
            assert_eq!(info["frames"], *frames, "{name}: {info}");
            assert_eq!(info["matrix"], *matrix, "{name}: {info}");
            assert_eq!(info["full_range_format"], *full, "{name}: {info}");
            let want = std::fs::read(work.path().join(format!("{name}.{h}x{w}.u8"))).unwrap();
            let items: Vec<_> = order
                .iter()
                .filter_map(|item| match &item.kind {
                    FrameKind::VideoFrame { video, index } if video.source == *name => {
                        Some((video.clone(), *index))
                    }
                    _ => None,
                })
                .collect();
            assert_eq!(items.len(), *frames, "{name}: the work order's frames");
            let video = &items[0].0;
            assert_eq!(video.colour.matrix.name(), *matrix, "{name}: the probe");
            assert_eq!(video.colour.full_range_format, *full, "{name}: the probe");
            let indices: Vec<usize> = items.iter().map(|(_, i)| *i).collect();
            let got = decode_video(video, &indices, (h, w), Path::new("ffmpeg"));
            let plane = 3 * h * w;
            for (&index, frame) in indices.iter().zip(&got) {
                let frame = frame
                    .as_ref()
                    .unwrap_or_else(|e| panic!("{name}#{index}: {e}"));
                let bytes: Vec<u8> = frame.iter().map(|v| (v * 255.0).round() as u8).collect();
                // The floats are the bytes over 255, exactly as for image files.
                assert!(frame
                    .iter()
                    .zip(&bytes)
                    .all(|(&v, &b)| v == b as f32 / 255.0));
                let reference = &want[index * plane..(index + 1) * plane];
                let differ = bytes.iter().zip(reference).filter(|(a, b)| a != b).count();
                assert_eq!(
                    differ, 0,
                    "{name}#{index} at {h}×{w}: {differ} of {plane} values differ"
                );
            }
        }
    }
    // A frame past the end is an error naming the frame, not a shorter result.
    let (video, _) = match &order[0].kind {
        FrameKind::VideoFrame { video, index } => (video.clone(), *index),
        other => panic!("{other:?}"),
    };
    let past = decode_video(&video, &[5, 40], (16, 24), Path::new("ffmpeg"));
    assert!(past[0].is_ok());
    let err = past[1].as_ref().unwrap_err();
    assert!(err.contains("source frame 40"), "{err}");
}

/// One plane's resize is Pillow's mode `L`: the same bytes as each channel of the RGB resize
/// (which the tests above check against PIL), on random sizes and pictures.
#[test]
fn plane_resize_is_each_channel_of_the_rgb_resize() {
    use anyd_pseudolabel::resize_plane;
    let mut random = xorshift(0x51_7cc1_b727_220a);
    let mut next = move |n: u32| (random() % n as u64) as u32;
    for case in 0..60 {
        let (w, h) = if case % 5 == 0 {
            (1000 + next(1000), 500 + next(600))
        } else {
            (1 + next(300), 1 + next(300))
        };
        let (dw, dh) = (1 + next(200), 1 + next(200));
        let img = RgbImage::from_fn(w, h, |_, _| {
            image::Rgb([next(256) as u8, next(256) as u8, next(256) as u8])
        });
        let rgb = resize_bilinear(&img, dw, dh);
        for c in 0..3 {
            let plane: Vec<u8> = img.pixels().map(|p| p.0[c]).collect();
            let got = resize_plane(&plane, (w as usize, h as usize), (dw as usize, dh as usize));
            let want: Vec<u8> = rgb.pixels().map(|p| p.0[c]).collect();
            assert!(got == want, "{w}×{h} → {dw}×{dh}, channel {c}");
        }
    }
}

/// One ffmpeg process per video serves every batch: the frames each call gets are the sampled
/// source frames asked for, across calls, after a skip, and from a fresh start mid-video (a resumed
/// run). Frame `n` of the lossless full-range clip is flat grey `Y = 7·n mod 256` (U = V = 128,
/// which convert to R = G = B = Y exactly), so each frame names itself.
#[test]
fn video_streams_deliver_the_sampled_frames_across_batches() {
    use anyd_pseudolabel::{sample_indices, Video, VideoOptions, VideoStreams};
    use std::sync::Arc;
    let work = tempfile::tempdir().unwrap();
    let path = work.path().join("grey.mkv");
    ffmpeg(&[
        "-f",
        "lavfi",
        "-i",
        "color=c=black:size=32x16:rate=25,format=yuv420p,geq=lum='mod(N*7,256)':cb=128:cr=128",
        "-frames:v",
        "110",
        "-c:v",
        "ffv1",
        "-color_range",
        "pc",
        path.to_str().unwrap(),
    ]);
    let video = Arc::new(Video {
        id: "grey".into(),
        path,
        source: "grey.mkv".into(),
        fps: 25.0,
        frames: 110,
        colour: Default::default(),
        lat: None,
        lon: None,
        speed: None,
    });
    let options = VideoOptions::default();
    let sampled = sample_indices(110, 25.0, options.sample_rate);
    assert_eq!(sampled, [0, 12, 25, 37, 50, 62, 75, 87, 100]);
    let grey = |frame: &Result<Vec<f32>, String>| {
        let px = frame.as_ref().expect("decoded");
        assert!(px.iter().all(|&v| v == px[0]), "a flat frame");
        (px[0] * 255.0).round() as usize
    };
    let check = |streams: &VideoStreams, indices: &[usize]| {
        let got = streams.read(&video, indices, (16, 32));
        let greys: Vec<usize> = got.iter().map(grey).collect();
        let want: Vec<usize> = indices.iter().map(|n| n * 7 % 256).collect();
        assert_eq!(greys, want, "frames {indices:?}");
    };
    let streams = VideoStreams::new(&options);
    check(&streams, &[0, 12, 25]);
    check(&streams, &[37, 50]);
    check(&streams, &[75, 87]); // 62 skipped
    check(&streams, &[100]);
    // A fresh run resuming mid-video.
    check(&VideoStreams::new(&options), &[62, 75]);
    // Past the end: an error naming the frame, and the frames before are still served.
    let past = VideoStreams::new(&options).read(&video, &[100, 112], (16, 32));
    assert_eq!(grey(&past[0]), 100 * 7 % 256);
    let err = past[1].as_ref().unwrap_err();
    assert!(err.contains("source frame 112"), "{err}");
}
