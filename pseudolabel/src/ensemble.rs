//! The three-seed ensemble: loading and cross-checking members, preprocessing, inference and the
//! per-branch statistics whose variance is each pseudo-label's confidence.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyd_regions::map::RegionMap;
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::model::{self, MemberSpec, ModelError, ModelSpec, WAYPOINTS};
use crate::runtime;

/// One frame, preprocessed, as fed to the ensemble.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInput {
    /// `3·H·W` floats, CHW, RGB in [0, 1] (see [`Ensemble::preprocess`]).
    pub pixels: Vec<f32>,
    /// Ego speed, m/s.
    pub speed: f32,
    /// Index into the ensemble's region vocabulary.
    pub region: i64,
}

/// Ensemble statistics of one command branch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BranchStats {
    /// Mean over members of each waypoint `[x, y]`, metres, ego frame.
    pub mean: [[f32; 2]; WAYPOINTS],
    /// Per waypoint: population variance (ddof 0) across members of x plus that of y, m².
    pub variance: [f32; WAYPOINTS],
    /// The paper's confidence score: mean of `variance` over the waypoints (lower = more confident).
    pub score: f32,
    /// Largest entry of `variance`.
    pub max_variance: f32,
}

/// Ensemble statistics of one frame: one entry per command, in the order left, forward, right.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrameStats {
    pub branches: [BranchStats; 3],
}

/// Session settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LoadOptions {
    /// ONNX Runtime intra-op threads per member; `None` leaves ONNX Runtime's default (all cores).
    pub intra_threads: Option<usize>,
}

/// The ensemble file format (`ensemble.toml`): member paths relative to the file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct EnsembleFile {
    members: Vec<PathBuf>,
}

struct Member {
    path: PathBuf,
    // `Session::run` takes `&mut self` in ort 2.0.0-rc.15; the mutex makes the ensemble `Sync` so a
    // server can share one behind an `Arc`.
    session: Mutex<Session>,
}

/// Models trained from different seeds, checked to agree on how they are fed and what they output.
///
/// ```
/// use std::path::PathBuf;
/// use anyd_pseudolabel::{Ensemble, FrameInput};
///
/// let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models");
/// # if anyd_pseudolabel::runtime::init().is_err() { return; }
/// let ensemble = Ensemble::from_toml(&dir.join("ensemble.toml")).unwrap();
/// let (h, w) = ensemble.spec().input_size;
/// let image = image::DynamicImage::new_rgb8(64, 48);
/// let pixels = ensemble.preprocess(&image);
/// assert_eq!(pixels.len(), 3 * h * w);
/// let stats = ensemble.predict(&[FrameInput { pixels, speed: 5.0, region: 0 }]).unwrap();
/// let forward = &stats[0].branches[1];
/// assert!(forward.score >= 0.0 && forward.max_variance >= forward.score);
/// ```
pub struct Ensemble {
    spec: ModelSpec,
    members: Vec<Member>,
    has_command_input: bool,
}

impl std::fmt::Debug for Ensemble {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ensemble")
            .field("spec", &self.spec)
            .finish_non_exhaustive()
    }
}

fn ort_err(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::Load {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

impl Ensemble {
    /// Loads the given model files as one ensemble (at least two members).
    pub fn load(paths: &[PathBuf]) -> Result<Ensemble, ModelError> {
        Self::load_with(paths, &LoadOptions::default())
    }

    /// [`Ensemble::load`] with session settings.
    pub fn load_with(paths: &[PathBuf], options: &LoadOptions) -> Result<Ensemble, ModelError> {
        let desc = || {
            paths
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        };
        if paths.len() < 2 {
            return Err(ModelError::Ensemble {
                source_desc: desc(),
                problem: format!(
                    "needs at least two members (three seeds in the paper) to measure variance, got {}",
                    paths.len()
                ),
            });
        }
        let env = runtime::environment()?;
        let mut members = Vec::with_capacity(paths.len());
        let mut specs: Vec<MemberSpec> = Vec::with_capacity(paths.len());
        for path in paths {
            let bytes = std::fs::read(path).map_err(|source| ModelError::Read {
                path: path.clone(),
                source,
            })?;
            let sha256 = format!("sha256:{}", hex::encode(Sha256::digest(&bytes)));
            if let Some(twin) = specs.iter().find(|s| s.info.sha256 == sha256) {
                return Err(ModelError::Ensemble {
                    source_desc: desc(),
                    problem: format!(
                        "{} and {} are the same model ({sha256}); members must come from different seeds",
                        twin.info.path.display(),
                        path.display()
                    ),
                });
            }
            let mut builder = Session::builder(env).map_err(|e| ort_err(path, e))?;
            if let Some(n) = options.intra_threads {
                builder = builder
                    .with_intra_threads(n)
                    .map_err(|e| ort_err(path, e))?;
            }
            let session = builder
                .commit_from_memory(&bytes)
                .map_err(|e| ort_err(path, e))?;
            let spec = model::read_spec(&session, path, sha256)?;
            if let Some(reference) = specs.first() {
                if let Some((what, detail)) = model::compare(reference, &spec) {
                    return Err(ModelError::Mismatch {
                        model: path.clone(),
                        reference: reference.info.path.clone(),
                        what,
                        detail,
                    });
                }
            }
            specs.push(spec);
            members.push(Member {
                path: path.clone(),
                session: Mutex::new(session),
            });
        }
        let first = &specs[0];
        if first.waypoints != WAYPOINTS {
            return Err(ModelError::Signature {
                path: first.info.path.clone(),
                problem: format!(
                    "outputs {} waypoints per branch, the convention is {WAYPOINTS}",
                    first.waypoints
                ),
            });
        }
        let spec = ModelSpec {
            vocabulary: first.vocabulary.clone(),
            input_size: first.input_size,
            channel_order: first.channel_order.clone(),
            normalization: first.normalization.clone(),
            branches: first.branches,
            waypoints: first.waypoints,
            waypoint_step_s: first.waypoint_step_s,
            waypoint_units: first.waypoint_units.clone(),
            members: specs.iter().map(|s| s.info.clone()).collect(),
        };
        let has_command_input = specs.iter().all(|s| s.has_command_input);
        Ok(Ensemble {
            spec,
            members,
            has_command_input,
        })
    }

    /// Loads a directory: its `ensemble.toml` when present, else every `*.onnx` file in name order.
    pub fn from_dir(dir: &Path) -> Result<Ensemble, ModelError> {
        Self::from_dir_with(dir, &LoadOptions::default())
    }

    /// [`Ensemble::from_dir`] with session settings.
    pub fn from_dir_with(dir: &Path, options: &LoadOptions) -> Result<Ensemble, ModelError> {
        Self::load_with(&member_paths_in_dir(dir)?, options)
    }

    /// Loads an ensemble file: `members = ["a.onnx", "b.onnx", "c.onnx"]`, paths relative to the file.
    pub fn from_toml(file: &Path) -> Result<Ensemble, ModelError> {
        Self::from_toml_with(file, &LoadOptions::default())
    }

    /// [`Ensemble::from_toml`] with session settings.
    pub fn from_toml_with(file: &Path, options: &LoadOptions) -> Result<Ensemble, ModelError> {
        Self::load_with(&member_paths_in_toml(file)?, options)
    }

    /// Loads from what a user named: one directory, one `.toml` file, or several model files.
    pub fn open(paths: &[PathBuf], options: &LoadOptions) -> Result<Ensemble, ModelError> {
        Self::load_with(&resolve_member_paths(paths)?, options)
    }

    /// What the members agree on, and each member's hash.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// Refuses a region map whose vocabulary is not the models' (the region input would be misread).
    pub fn check_vocabulary(&self, map: &RegionMap) -> Result<(), ModelError> {
        if map.vocabulary != self.spec.vocabulary {
            return Err(ModelError::Vocabulary {
                model: self.spec.members[0].path.clone(),
                map: map.content_hash.clone(),
                problem: format!(
                    "the model's {}",
                    model::describe_vocab_diff(&self.spec.vocabulary, &map.vocabulary)
                ),
            });
        }
        let others: Vec<&str> = self
            .spec
            .members
            .iter()
            .filter_map(|m| m.region_map_hash.as_deref())
            .filter(|h| *h != map.content_hash)
            .collect();
        if let Some(h) = others.first() {
            // Same vocabulary, so region indices mean the same; the centroids may have moved.
            tracing::warn!(
                "{} of {} models were trained against region map {h}, using {} (same vocabulary)",
                others.len(),
                self.spec.members.len(),
                map.content_hash
            );
        }
        Ok(())
    }

    /// Resizes an image of any size to the model input and lays it out as CHW RGB floats in [0, 1].
    pub fn preprocess(&self, image: &image::DynamicImage) -> Vec<f32> {
        preprocess(image, self.spec.input_size)
    }

    /// Runs every member on the frames and returns the ensemble statistics per frame.
    pub fn predict(&self, frames: &[FrameInput]) -> Result<Vec<FrameStats>, ModelError> {
        let per = self.spec.pixels_per_frame();
        let mut pixels = Vec::with_capacity(per * frames.len());
        for (i, f) in frames.iter().enumerate() {
            if f.pixels.len() != per {
                return Err(ModelError::Input(format!(
                    "frame {i} has {} pixel values, the model needs 3x{}x{} = {per}",
                    f.pixels.len(),
                    self.spec.input_size.0,
                    self.spec.input_size.1
                )));
            }
            pixels.extend_from_slice(&f.pixels);
        }
        let speed: Vec<f32> = frames.iter().map(|f| f.speed).collect();
        let region: Vec<i64> = frames.iter().map(|f| f.region).collect();
        self.predict_batch(&pixels, &speed, &region)
    }

    /// [`Ensemble::predict`] on a contiguous batch: `pixels` is `N·3·H·W`, `speed` and `region` are `N`.
    pub fn predict_batch(
        &self,
        pixels: &[f32],
        speed: &[f32],
        region: &[i64],
    ) -> Result<Vec<FrameStats>, ModelError> {
        let outputs = self.member_outputs(pixels, speed, region)?;
        Ok(statistics(&outputs, speed.len()))
    }

    /// Each member's raw waypoints for a batch, `[members][N·3·5·2]` (branches left, forward, right).
    pub fn member_outputs(
        &self,
        pixels: &[f32],
        speed: &[f32],
        region: &[i64],
    ) -> Result<Vec<Vec<f32>>, ModelError> {
        let n = speed.len();
        let (h, w) = self.spec.input_size;
        if region.len() != n || pixels.len() != n * 3 * h * w {
            return Err(ModelError::Input(format!(
                "batch of {n} speeds has {} regions and {} pixel values (expected {n} and {})",
                region.len(),
                pixels.len(),
                n * 3 * h * w
            )));
        }
        let g = self.spec.vocabulary.len() as i64;
        if let Some((i, r)) = region
            .iter()
            .enumerate()
            .find(|(_, r)| !(0..g).contains(*r))
        {
            return Err(ModelError::Input(format!(
                "frame {i}: region index {r} is outside the vocabulary (0..{g})"
            )));
        }
        if let Some((i, s)) = speed.iter().enumerate().find(|(_, s)| !s.is_finite()) {
            return Err(ModelError::Input(format!(
                "frame {i}: speed {s} is not a finite number"
            )));
        }
        if n == 0 {
            return Ok(vec![Vec::new(); self.members.len()]);
        }
        let per_branch = WAYPOINTS * 2;
        let mut out = Vec::with_capacity(self.members.len());
        for member in &self.members {
            let mut session = member.session.lock().unwrap_or_else(|p| p.into_inner());
            let mut flat = vec![0f32; n * 3 * per_branch];
            // Three-branch models ignore the command; one-branch models run once per command.
            let commands: &[usize] = if self.spec.branches == 3 {
                &[1]
            } else {
                &[0, 1, 2]
            };
            for &c in commands {
                let mut command = vec![0f32; n * 3];
                for row in command.chunks_mut(3) {
                    row[c] = 1.0;
                }
                let values = run_member(
                    &mut session,
                    &member.path,
                    pixels,
                    (n, h, w),
                    &command,
                    speed,
                    region,
                    self.has_command_input,
                )?;
                let expect = n * per_branch * self.spec.branches;
                if values.len() != expect {
                    return Err(ModelError::Run {
                        path: member.path.clone(),
                        message: format!(
                            "returned {} waypoint values, expected {expect}",
                            values.len()
                        ),
                    });
                }
                if self.spec.branches == 3 {
                    flat.copy_from_slice(&values);
                } else {
                    for i in 0..n {
                        let dst = (i * 3 + c) * per_branch;
                        flat[dst..dst + per_branch]
                            .copy_from_slice(&values[i * per_branch..(i + 1) * per_branch]);
                    }
                }
            }
            out.push(flat);
        }
        Ok(out)
    }
}

#[allow(clippy::too_many_arguments)]
fn run_member(
    session: &mut Session,
    path: &Path,
    pixels: &[f32],
    (n, h, w): (usize, usize, usize),
    command: &[f32],
    speed: &[f32],
    region: &[i64],
    with_command: bool,
) -> Result<Vec<f32>, ModelError> {
    let run_err = |e: ort::Error| ModelError::Run {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let image = TensorRef::from_array_view(([n, 3, h, w], pixels)).map_err(run_err)?;
    let speed = TensorRef::from_array_view(([n], speed)).map_err(run_err)?;
    let region = TensorRef::from_array_view(([n], region)).map_err(run_err)?;
    let outputs = if with_command {
        let command = TensorRef::from_array_view(([n, 3], command)).map_err(run_err)?;
        session.run(ort::inputs! {"image" => image, "command" => command, "speed" => speed, "region" => region})
    } else {
        session.run(ort::inputs! {"image" => image, "speed" => speed, "region" => region})
    }
    .map_err(run_err)?;
    let (_, values) = outputs["waypoints"]
        .try_extract_tensor::<f32>()
        .map_err(run_err)?;
    Ok(values.to_vec())
}

/// Ensemble statistics from member outputs `[members][N·3·5·2]`.
///
/// ```
/// use anyd_pseudolabel::ensemble::statistics;
/// // Two members, one frame: member 0 predicts all zeros, member 1 all ones.
/// let outs = vec![vec![0.0f32; 30], vec![1.0f32; 30]];
/// let stats = statistics(&outs, 1);
/// let b = &stats[0].branches[0];
/// assert_eq!(b.mean[0], [0.5, 0.5]);
/// assert_eq!(b.variance[0], 0.5); // 0.25 for x + 0.25 for y
/// assert_eq!(b.score, 0.5);
/// ```
pub fn statistics(outputs: &[Vec<f32>], n: usize) -> Vec<FrameStats> {
    let m = outputs.len() as f64;
    (0..n)
        .map(|i| {
            let branch = |b: usize| {
                let mut mean = [[0f32; 2]; WAYPOINTS];
                let mut variance = [0f32; WAYPOINTS];
                for t in 0..WAYPOINTS {
                    let mut var = 0f64;
                    for (axis, slot) in mean[t].iter_mut().enumerate() {
                        let at = ((i * 3 + b) * WAYPOINTS + t) * 2 + axis;
                        // f64 accumulation: variances of nearly equal members are small differences.
                        let mu = outputs.iter().map(|o| o[at] as f64).sum::<f64>() / m;
                        var += outputs
                            .iter()
                            .map(|o| (o[at] as f64 - mu).powi(2))
                            .sum::<f64>()
                            / m;
                        *slot = mu as f32;
                    }
                    variance[t] = var as f32;
                }
                let score =
                    (variance.iter().map(|&v| v as f64).sum::<f64>() / WAYPOINTS as f64) as f32;
                let max_variance = variance.iter().copied().fold(0f32, f32::max);
                BranchStats {
                    mean,
                    variance,
                    score,
                    max_variance,
                }
            };
            FrameStats {
                branches: [branch(0), branch(1), branch(2)],
            }
        })
        .collect()
}

/// Resizes to `(height, width)` (bilinear) and returns CHW RGB floats in [0, 1].
///
/// ```
/// let img = image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(40, 30, image::Rgb([255, 0, 51])));
/// let px = anyd_pseudolabel::ensemble::preprocess(&img, (2, 3));
/// assert_eq!(px.len(), 3 * 2 * 3);
/// assert_eq!(&px[..6], &[1.0; 6]); // the red plane
/// assert!((px[12] - 0.2).abs() < 1e-6); // the blue plane
/// ```
pub fn preprocess(image: &image::DynamicImage, (height, width): (usize, usize)) -> Vec<f32> {
    let rgb = match image {
        image::DynamicImage::ImageRgb8(rgb) => std::borrow::Cow::Borrowed(rgb),
        other => std::borrow::Cow::Owned(other.to_rgb8()),
    };
    if rgb.width() as usize == width && rgb.height() as usize == height {
        return rgb8_to_chw(rgb.as_raw(), (height, width));
    }
    match resize_rgb8(
        rgb.as_raw(),
        (rgb.width(), rgb.height()),
        (width as u32, height as u32),
    ) {
        Some(bytes) => rgb8_to_chw(&bytes, (height, width)),
        None => {
            // Unreachable for valid buffers; the image crate's resize is the slow, safe fallback.
            let resized = image::imageops::resize(
                &*rgb,
                width as u32,
                height as u32,
                image::imageops::FilterType::Triangle,
            );
            rgb8_to_chw(resized.as_raw(), (height, width))
        }
    }
}

/// Bilinear (antialiased for downscaling, like Pillow's `BILINEAR`) SIMD resize of RGB8 pixels.
fn resize_rgb8(src: &[u8], (sw, sh): (u32, u32), (dw, dh): (u32, u32)) -> Option<Vec<u8>> {
    use fast_image_resize::{
        images::Image, images::ImageRef, FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer,
    };
    let src = ImageRef::new(sw, sh, src, PixelType::U8x3).ok()?;
    let mut dst = Image::new(dw, dh, PixelType::U8x3);
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    // A resizer per call: it only caches buffers, and preprocessing runs on many threads.
    Resizer::new().resize(&src, &mut dst, &options).ok()?;
    Some(dst.into_vec())
}

/// Interleaved RGB8 bytes (`H·W·3`, already at the model size) to CHW floats in [0, 1].
pub fn rgb8_to_chw(bytes: &[u8], (height, width): (usize, usize)) -> Vec<f32> {
    let plane = height * width;
    let mut out = vec![0f32; 3 * plane];
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (i, px) in bytes.chunks_exact(3).take(plane).enumerate() {
        r[i] = px[0] as f32 / 255.0;
        g[i] = px[1] as f32 / 255.0;
        b[i] = px[2] as f32 / 255.0;
    }
    out
}

/// The member files of a directory: its `ensemble.toml`, else its `*.onnx` files sorted by name.
pub fn member_paths_in_dir(dir: &Path) -> Result<Vec<PathBuf>, ModelError> {
    let toml = dir.join("ensemble.toml");
    if toml.is_file() {
        return member_paths_in_toml(&toml);
    }
    let entries = std::fs::read_dir(dir).map_err(|source| ModelError::Read {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "onnx"))
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(ModelError::Ensemble {
            source_desc: dir.display().to_string(),
            problem: "has no ensemble.toml and no *.onnx files".into(),
        });
    }
    Ok(paths)
}

/// The member files listed by an ensemble file, resolved relative to it.
pub fn member_paths_in_toml(file: &Path) -> Result<Vec<PathBuf>, ModelError> {
    let text = std::fs::read_to_string(file).map_err(|source| ModelError::Read {
        path: file.to_path_buf(),
        source,
    })?;
    let parsed: EnsembleFile = toml::from_str(&text).map_err(|e| ModelError::Ensemble {
        source_desc: file.display().to_string(),
        problem: format!("is not a valid ensemble file (members = [\"a.onnx\", ...]): {e}"),
    })?;
    let base = file.parent().unwrap_or(Path::new("."));
    Ok(parsed.members.iter().map(|m| base.join(m)).collect())
}

/// What `--model` arguments name: one directory or `.toml` file, or the model files themselves.
pub fn resolve_member_paths(paths: &[PathBuf]) -> Result<Vec<PathBuf>, ModelError> {
    match paths {
        [one] if one.is_dir() => member_paths_in_dir(one),
        [one] if one.extension().is_some_and(|e| e == "toml") => member_paths_in_toml(one),
        _ => {
            if let Some(p) = paths
                .iter()
                .find(|p| p.is_dir() || p.extension().is_some_and(|e| e == "toml"))
            {
                return Err(ModelError::Ensemble {
                    source_desc: p.display().to_string(),
                    problem: "a directory or ensemble file must be the only --model; otherwise list the .onnx files".into(),
                });
            }
            Ok(paths.to_vec())
        }
    }
}
