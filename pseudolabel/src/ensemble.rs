//! The three-seed ensemble: loading and cross-checking members, preprocessing, inference and the
//! per-branch statistics whose variance is each pseudo-label's confidence.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyd_regions::map::RegionMap;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::filter::Calibration;
use crate::interface::Interface;
use crate::model::{self, MemberSpec, ModelError, ModelSpec, WAYPOINTS};
use crate::runtime;

/// One frame, preprocessed, as fed to the ensemble.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInput {
    /// `3·H·W` floats, CHW, RGB in [0, 1] (see [`Ensemble::preprocess`]); an `[interface]`'s
    /// channel order and scaling are applied when the members run.
    pub pixels: Vec<f32>,
    /// Ego speed, m/s.
    pub speed: f32,
    /// The model's region input: [`Ensemble::region_inputs`] of the frame's region.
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

/// How ONNX Runtime runs the members: threads, spinning, member concurrency, graph optimisation.
///
/// The defaults are the fastest measured settings for the pseudo-labelling job on a small CPU
/// machine (see `pseudolabel/README.md`, "Performance"): the members run side by side, each on one
/// intra-op thread, and ONNX Runtime's worker threads block instead of spinning, so they leave the
/// cores to the decode threads. `anyd pseudolabel run` and `anyd serve` build their ensembles from
/// this struct.
///
/// ```
/// use anyd_pseudolabel::ensemble::{EnsembleOptions, GraphOptimization};
/// let defaults = EnsembleOptions::default();
/// assert!(defaults.parallel_members && !defaults.intra_op_spinning);
/// assert_eq!(defaults.intra_threads, Some(1));
/// // The settings ONNX Runtime itself would pick (one member at a time on every core, spinning):
/// let ort = EnsembleOptions::ort_defaults();
/// assert_eq!((ort.intra_threads, ort.parallel_members), (None, false));
/// assert_eq!(ort.optimization, GraphOptimization::All);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnsembleOptions {
    /// ONNX Runtime intra-op threads per member; `None` leaves ONNX Runtime's default (one per core).
    pub intra_threads: Option<usize>,
    /// Whether idle intra-op workers spin (busy-wait) before sleeping. Spinning shaves wake-up
    /// latency when ONNX Runtime has the cores to itself; next to decode threads it burns their CPU.
    pub intra_op_spinning: bool,
    /// Run the members at the same time, one thread each, instead of one after another. Small
    /// convolutions scale badly across intra-op threads; separate members scale well.
    pub parallel_members: bool,
    /// Graph optimisation level of each session.
    pub optimization: GraphOptimization,
}

impl Default for EnsembleOptions {
    fn default() -> Self {
        EnsembleOptions {
            intra_threads: Some(1),
            intra_op_spinning: false,
            parallel_members: true,
            optimization: GraphOptimization::All,
        }
    }
}

impl EnsembleOptions {
    /// ONNX Runtime's own defaults: members in turn, each on all cores with spinning workers (what a
    /// straightforward onnxruntime user gets).
    pub fn ort_defaults() -> Self {
        EnsembleOptions {
            intra_threads: None,
            intra_op_spinning: true,
            parallel_members: false,
            optimization: GraphOptimization::All,
        }
    }

    /// One line for logs and benchmark output, e.g.
    /// `members in parallel, intra-op threads 1, spinning off, graph optimisation all`.
    pub fn describe(&self) -> String {
        format!(
            "members {}, intra-op threads {}, spinning {}, graph optimisation {}",
            if self.parallel_members {
                "in parallel"
            } else {
                "in turn"
            },
            self.intra_threads
                .map_or("default (one per core)".to_string(), |n| n.to_string()),
            if self.intra_op_spinning { "on" } else { "off" },
            self.optimization.name()
        )
    }
}

/// ONNX Runtime graph optimisation levels (`GraphOptimizationLevel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GraphOptimization {
    /// No graph rewrites.
    Disable,
    /// Constant folding, redundant-node removal, simple fusions.
    Basic,
    /// Plus complex fusions (GEMM/attention/GELU…).
    Extended,
    /// Plus memory-layout optimisations (NCHWc).
    Layout,
    /// Everything (ONNX Runtime's default).
    All,
}

impl GraphOptimization {
    /// The lowercase name used in configuration files and flags.
    pub fn name(self) -> &'static str {
        match self {
            GraphOptimization::Disable => "disable",
            GraphOptimization::Basic => "basic",
            GraphOptimization::Extended => "extended",
            GraphOptimization::Layout => "layout",
            GraphOptimization::All => "all",
        }
    }

    fn ort(self) -> GraphOptimizationLevel {
        match self {
            GraphOptimization::Disable => GraphOptimizationLevel::Disable,
            GraphOptimization::Basic => GraphOptimizationLevel::Level1,
            GraphOptimization::Extended => GraphOptimizationLevel::Level2,
            GraphOptimization::Layout => GraphOptimizationLevel::Level3,
            GraphOptimization::All => GraphOptimizationLevel::All,
        }
    }
}

impl std::str::FromStr for GraphOptimization {
    type Err = String;

    /// ```
    /// use anyd_pseudolabel::ensemble::GraphOptimization;
    /// assert_eq!("extended".parse::<GraphOptimization>(), Ok(GraphOptimization::Extended));
    /// assert!("fast".parse::<GraphOptimization>().unwrap_err().contains("disable, basic"));
    /// ```
    fn from_str(s: &str) -> Result<Self, String> {
        use GraphOptimization::*;
        [Disable, Basic, Extended, Layout, All]
            .into_iter()
            .find(|g| g.name() == s)
            .ok_or_else(|| {
                format!("unknown graph optimisation level {s:?} (disable, basic, extended, layout, all)")
            })
    }
}

/// The ensemble file format (`ensemble.toml`): member paths relative to the file, and optionally
/// the calibrated default filter.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct EnsembleFile {
    members: Vec<PathBuf>,
    #[serde(default)]
    calibration: Option<Calibration>,
    /// How to feed and read models of another convention.
    #[serde(default)]
    interface: Option<Interface>,
}

struct Member {
    path: PathBuf,
    /// Fed in pieces of this many frames (a model exported with a fixed batch dimension).
    fixed_batch: Option<usize>,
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
    options: EnsembleOptions,
    /// The `[interface]`, or anyd's convention.
    interface: Interface,
    /// Region inputs must be below this: the vocabulary's length, or the city index's bound.
    region_bound: i64,
}

impl std::fmt::Debug for Ensemble {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ensemble")
            .field("spec", &self.spec)
            .finish_non_exhaustive()
    }
}

fn session_builder(
    env: &ort::environment::Environment,
    options: &EnsembleOptions,
) -> ort::Result<ort::session::builder::SessionBuilder> {
    let mut builder = Session::builder(env)?
        .with_optimization_level(options.optimization.ort())?
        .with_intra_op_spinning(options.intra_op_spinning)?;
    if let Some(n) = options.intra_threads {
        builder = builder.with_intra_threads(n)?;
    }
    Ok(builder)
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
        Self::load_with(paths, &EnsembleOptions::default())
    }

    /// [`Ensemble::load`] with session settings.
    pub fn load_with(paths: &[PathBuf], options: &EnsembleOptions) -> Result<Ensemble, ModelError> {
        Self::build(paths, options, None)
    }

    /// Loads the members; `interface` maps models of another convention onto anyd's.
    fn build(
        paths: &[PathBuf],
        options: &EnsembleOptions,
        interface: Option<Interface>,
    ) -> Result<Ensemble, ModelError> {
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
            let session = session_builder(env, options)
                .map_err(|e| ort_err(path, e))?
                .commit_from_memory(&bytes)
                .map_err(|e| ort_err(path, e))?;
            let spec = model::read_spec(&session, path, sha256, interface.as_ref())?;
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
            members.push(Member {
                path: path.clone(),
                fixed_batch: spec.fixed_batch,
                session: Mutex::new(session),
            });
            specs.push(spec);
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
            interface: interface.clone(),
        };
        let has_command_input = specs.iter().all(|s| s.has_command_input);
        let interface = interface.unwrap_or_default();
        let region_bound = interface
            .city_index_bound()
            .unwrap_or(spec.vocabulary.len() as i64);
        Ok(Ensemble {
            spec,
            members,
            has_command_input,
            options: *options,
            interface,
            region_bound,
        })
    }

    /// Loads a directory: its `ensemble.toml` when present, else every `*.onnx` file in name order.
    pub fn from_dir(dir: &Path) -> Result<Ensemble, ModelError> {
        Self::from_dir_with(dir, &EnsembleOptions::default())
    }

    /// [`Ensemble::from_dir`] with session settings.
    pub fn from_dir_with(dir: &Path, options: &EnsembleOptions) -> Result<Ensemble, ModelError> {
        Self::open(&[dir.to_path_buf()], options)
    }

    /// Loads an ensemble file: `members = ["a.onnx", "b.onnx", "c.onnx"]`, paths relative to the
    /// file, and optionally its `[interface]` (models of another convention).
    pub fn from_toml(file: &Path) -> Result<Ensemble, ModelError> {
        Self::from_toml_with(file, &EnsembleOptions::default())
    }

    /// [`Ensemble::from_toml`] with session settings.
    pub fn from_toml_with(file: &Path, options: &EnsembleOptions) -> Result<Ensemble, ModelError> {
        let parsed = read_ensemble_file(file)?;
        let base = file.parent().unwrap_or(Path::new("."));
        let paths: Vec<PathBuf> = parsed.members.iter().map(|m| base.join(m)).collect();
        Self::build(&paths, options, parsed.interface)
    }

    /// Loads from what a user named: one directory, one `.toml` file, or several model files.
    pub fn open(paths: &[PathBuf], options: &EnsembleOptions) -> Result<Ensemble, ModelError> {
        match ensemble_file_of(paths) {
            Some(file) => Self::from_toml_with(&file, options),
            None => Self::load_with(&resolve_member_paths(paths)?, options),
        }
    }

    /// What the members agree on, and each member's hash.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// The models' region input for each region of `map`'s vocabulary, by vocabulary index.
    ///
    /// For anyd's models the index itself, once the map's vocabulary is checked to be the models'
    /// (else the region input would be misread); for an `[interface]` with a city index, the
    /// index of the region's city, checked to cover every city of the map.
    pub fn region_inputs(&self, map: &RegionMap) -> Result<Vec<i64>, ModelError> {
        if let Some(inputs) = self.interface.city_inputs(map) {
            return inputs.map_err(|problem| ModelError::Vocabulary {
                model: self.spec.members[0].path.clone(),
                map: map.content_hash.clone(),
                problem,
            });
        }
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
        Ok((0..map.vocabulary.len() as i64).collect())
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
        let g = self.region_bound;
        if let Some((i, r)) = region
            .iter()
            .enumerate()
            .find(|(_, r)| !(0..g).contains(*r))
        {
            return Err(ModelError::Input(format!(
                "frame {i}: region input {r} is outside the models' range (0..{g})"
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
        // The interface's channel order and scaling, once for every member.
        let fed = self.interface.feed_pixels(pixels, h * w);
        let batch = Batch {
            pixels: &fed,
            speed,
            region,
            n,
        };
        if self.options.parallel_members {
            // One scoped thread per member (the calling thread takes the last): a thread start costs
            // microseconds, a batch tens of milliseconds, so a persistent pool would buy nothing.
            std::thread::scope(|scope| {
                let (last, rest) = self.members.split_last().expect("at least two members");
                let handles: Vec<_> = rest
                    .iter()
                    .map(|m| scope.spawn(move || self.member_output(m, &batch)))
                    .collect();
                let last = self.member_output(last, &batch);
                let mut out: Vec<Result<Vec<f32>, ModelError>> = handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                    .collect();
                out.push(last);
                out.into_iter().collect()
            })
        } else {
            self.members
                .iter()
                .map(|m| self.member_output(m, &batch))
                .collect()
        }
    }

    /// The options the members' sessions were built with.
    pub fn options(&self) -> &EnsembleOptions {
        &self.options
    }

    /// One member's waypoints for a checked batch, `N·3·5·2`, in metres on anyd's axes.
    fn member_output(&self, member: &Member, batch: &Batch<'_>) -> Result<Vec<f32>, ModelError> {
        let n = batch.n;
        let per_branch = WAYPOINTS * 2;
        let iface = &self.interface;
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
                row[iface.command_position(c)] = 1.0;
            }
            let values = self.run_pieces(&mut session, member, batch, &command)?;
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
            for i in 0..n {
                // anyd's branch b (left, forward, right) is the model's branch in command order.
                let branches: Vec<(usize, usize)> = if self.spec.branches == 3 {
                    (0..3)
                        .map(|b| (b, i * 3 + iface.command_position(b)))
                        .collect()
                } else {
                    vec![(c, i)]
                };
                for (b, src) in branches {
                    let dst = (i * 3 + b) * per_branch;
                    flat[dst..dst + per_branch]
                        .copy_from_slice(&values[src * per_branch..(src + 1) * per_branch]);
                }
            }
        }
        if !iface.is_anyd_output() {
            for p in flat.chunks_exact_mut(2) {
                let m = iface.to_metres([p[0], p[1]]);
                p.copy_from_slice(&m);
            }
        }
        Ok(flat)
    }

    /// Runs a member on the batch, in pieces of its fixed batch size if it has one (the last piece
    /// padded with copies of its last frame, whose outputs are dropped).
    fn run_pieces(
        &self,
        session: &mut Session,
        member: &Member,
        batch: &Batch<'_>,
        command: &[f32],
    ) -> Result<Vec<f32>, ModelError> {
        let (h, w) = self.spec.input_size;
        let per = 3 * h * w;
        let Some(size) = member.fixed_batch.filter(|&b| b != batch.n) else {
            return run_member(
                session,
                &member.path,
                &self.interface,
                batch,
                command,
                (h, w),
                self.has_command_input,
            );
        };
        let mut out = Vec::new();
        for start in (0..batch.n).step_by(size) {
            let end = (start + size).min(batch.n);
            let pad = |values: &[f32], width: usize| {
                let mut v = values[start * width..end * width].to_vec();
                let last = v[v.len() - width..].to_vec();
                for _ in end - start..size {
                    v.extend_from_slice(&last);
                }
                v
            };
            let (pixels, speed, region, command) = (
                pad(batch.pixels, per),
                pad(batch.speed, 1),
                batch.region[start..end]
                    .iter()
                    .copied()
                    .chain(std::iter::repeat_n(
                        batch.region[end - 1],
                        size - (end - start),
                    ))
                    .collect::<Vec<i64>>(),
                pad(command, 3),
            );
            let piece = Batch {
                pixels: &pixels,
                speed: &speed,
                region: &region,
                n: size,
            };
            let values = run_member(
                session,
                &member.path,
                &self.interface,
                &piece,
                &command,
                (h, w),
                self.has_command_input,
            )?;
            let per_frame = values.len() / size;
            out.extend_from_slice(&values[..(end - start) * per_frame]);
        }
        Ok(out)
    }
}

/// A validated batch, borrowed by every member.
#[derive(Clone, Copy)]
struct Batch<'a> {
    pixels: &'a [f32],
    speed: &'a [f32],
    region: &'a [i64],
    n: usize,
}

fn run_member(
    session: &mut Session,
    path: &Path,
    iface: &Interface,
    batch: &Batch<'_>,
    command: &[f32],
    (h, w): (usize, usize),
    with_command: bool,
) -> Result<Vec<f32>, ModelError> {
    let run_err = |e: ort::Error| ModelError::Run {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let n = batch.n;
    let image = TensorRef::from_array_view(([n, 3, h, w], batch.pixels)).map_err(run_err)?;
    let speed = TensorRef::from_array_view(([n], batch.speed)).map_err(run_err)?;
    let region = TensorRef::from_array_view(([n], batch.region)).map_err(run_err)?;
    let mut inputs = ort::inputs! {
        iface.image.as_str() => image,
        iface.speed.as_str() => speed,
        iface.region.as_str() => region,
    };
    if with_command {
        let command = TensorRef::from_array_view(([n, 3], command)).map_err(run_err)?;
        inputs.push((iface.command.as_str().into(), command.into()));
    }
    let outputs = session.run(inputs).map_err(run_err)?;
    let (_, values) = outputs[iface.output.as_str()]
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

/// Resizes to `(height, width)` exactly as the training code's PIL does (bilinear,
/// [`crate::pixels::resize_bilinear`]) and returns CHW RGB floats in [0, 1].
///
/// ```
/// let img = image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(40, 30, image::Rgb([255, 0, 51])));
/// let px = anyd_pseudolabel::ensemble::preprocess(&img, (2, 3));
/// assert_eq!(px.len(), 3 * 2 * 3);
/// assert_eq!(&px[..6], &[1.0; 6]); // the red plane
/// assert!((px[12] - 0.2).abs() < 1e-6); // the blue plane
/// ```
pub fn preprocess(image: &image::DynamicImage, size: (usize, usize)) -> Vec<f32> {
    match image {
        image::DynamicImage::ImageRgb8(rgb) => crate::pixels::model_input(rgb, size),
        other => crate::pixels::model_input(&other.to_rgb8(), size),
    }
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

fn read_ensemble_file(file: &Path) -> Result<EnsembleFile, ModelError> {
    let text = std::fs::read_to_string(file).map_err(|source| ModelError::Read {
        path: file.to_path_buf(),
        source,
    })?;
    let parsed: EnsembleFile = toml::from_str(&text).map_err(|e| ModelError::Ensemble {
        source_desc: file.display().to_string(),
        problem: format!("is not a valid ensemble file (members = [\"a.onnx\", ...]): {e}"),
    })?;
    if let Some(c) = &parsed.calibration {
        c.validate().map_err(|problem| ModelError::Ensemble {
            source_desc: file.display().to_string(),
            problem: format!("[calibration]: {problem}"),
        })?;
    }
    if let Some(i) = &parsed.interface {
        i.validate().map_err(|problem| ModelError::Ensemble {
            source_desc: file.display().to_string(),
            problem: format!("[interface]: {problem}"),
        })?;
    }
    Ok(parsed)
}

/// The member files listed by an ensemble file, resolved relative to it.
pub fn member_paths_in_toml(file: &Path) -> Result<Vec<PathBuf>, ModelError> {
    let parsed = read_ensemble_file(file)?;
    let base = file.parent().unwrap_or(Path::new("."));
    Ok(parsed.members.iter().map(|m| base.join(m)).collect())
}

/// The calibrated default filter of what `--model` names: the `[calibration]` of its
/// `ensemble.toml` (one directory holding one, or the file itself); `None` for model files listed
/// one by one, a directory without `ensemble.toml`, or a file without the table.
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// let toml = dir.path().join("ensemble.toml");
/// std::fs::write(&toml, "members = [\"a.onnx\", \"b.onnx\"]\n").unwrap();
/// assert_eq!(anyd_pseudolabel::ensemble::calibration_of(&[toml.clone()]).unwrap(), None);
/// std::fs::write(&toml, "members = [\"a.onnx\", \"b.onnx\"]\n[calibration]\nmax_variance = 0.02\n\
///     target_ade = 0.3\nscore_p50 = 0.01\nscore_p90 = 0.05\n").unwrap();
/// let c = anyd_pseudolabel::ensemble::calibration_of(&[dir.path().to_path_buf()]).unwrap().unwrap();
/// assert_eq!(c.max_variance, 0.02);
/// std::fs::write(&toml, "members = [\"a.onnx\"]\n[calibration]\nmax_variance = -1\n\
///     target_ade = 0.3\nscore_p50 = 0.01\nscore_p90 = 0.05\n").unwrap();
/// let err = anyd_pseudolabel::ensemble::calibration_of(&[toml]).unwrap_err().to_string();
/// assert!(err.contains("[calibration]: max_variance -1"), "{err}");
/// ```
pub fn calibration_of(paths: &[PathBuf]) -> Result<Option<Calibration>, ModelError> {
    match ensemble_file_of(paths) {
        Some(file) => Ok(read_ensemble_file(&file)?.calibration),
        None => Ok(None),
    }
}

/// The ensemble file `--model` names: one directory holding `ensemble.toml`, or one `.toml` file.
fn ensemble_file_of(paths: &[PathBuf]) -> Option<PathBuf> {
    match paths {
        [one] if one.is_dir() && one.join("ensemble.toml").is_file() => {
            Some(one.join("ensemble.toml"))
        }
        [one] if one.extension().is_some_and(|e| e == "toml") => Some(one.clone()),
        _ => None,
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models/ensemble.toml")
    }

    #[test]
    fn every_setting_computes_the_same_waypoints() {
        if runtime::init().is_err() {
            eprintln!("skipped: ONNX Runtime is not installed (scripts/setup.sh)");
            return;
        }
        let reference =
            Ensemble::from_toml_with(&fixture(), &EnsembleOptions::ort_defaults()).unwrap();
        let per = reference.spec().pixels_per_frame();
        let g = reference.spec().vocabulary.len() as i64;
        let n = 7;
        let pixels: Vec<f32> = (0..n * per).map(|i| (i % 251) as f32 / 250.0).collect();
        let speed: Vec<f32> = (0..n).map(|i| i as f32 * 1.5).collect();
        let region: Vec<i64> = (0..n as i64).map(|i| i % g).collect();
        let want = reference.member_outputs(&pixels, &speed, &region).unwrap();
        for options in [
            EnsembleOptions::default(),
            EnsembleOptions {
                intra_threads: Some(2),
                ..EnsembleOptions::default()
            },
            EnsembleOptions {
                optimization: GraphOptimization::Disable,
                ..EnsembleOptions::default()
            },
        ] {
            let e = Ensemble::from_toml_with(&fixture(), &options).unwrap();
            assert_eq!(e.options(), &options);
            let got = e.member_outputs(&pixels, &speed, &region).unwrap();
            assert_eq!(got.len(), want.len(), "{options:?}");
            // Members keep their order, and their numbers up to float reassociation.
            for (g, w) in got.iter().zip(&want) {
                let diff = g
                    .iter()
                    .zip(w)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(diff <= 1e-5, "{}: differs by {diff}", options.describe());
            }
        }
    }

    #[test]
    fn a_bad_batch_is_refused_with_parallel_members() {
        if runtime::init().is_err() {
            return;
        }
        let e = Ensemble::from_toml(&fixture()).unwrap();
        assert!(e.options().parallel_members);
        let per = e.spec().pixels_per_frame();
        let err = e
            .member_outputs(&vec![0.5; 2 * per], &[1.0, f32::NAN], &[0, 0])
            .unwrap_err();
        assert!(err.to_string().contains("frame 1"), "{err}");
    }

    #[test]
    fn options_read_from_toml_with_defaults_for_missing_fields() {
        let o: EnsembleOptions =
            toml::from_str("parallel_members = false\noptimization = \"basic\"").unwrap();
        assert_eq!(
            o,
            EnsembleOptions {
                parallel_members: false,
                optimization: GraphOptimization::Basic,
                ..EnsembleOptions::default()
            }
        );
        let err = toml::from_str::<EnsembleOptions>("spin = true").unwrap_err();
        assert!(err.to_string().contains("spin"), "{err}");
    }
}
