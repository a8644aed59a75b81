//! One ONNX model of the ensemble: its metadata (the anyd model convention) and its graph signature.
//!
//! Everything the pipeline needs to feed a model correctly is read from `metadata_props`
//! (`anyd.*` keys) and checked against the graph's declared inputs and output, so a model that
//! would silently produce garbage (wrong vocabulary, wrong input size) is refused at load time.

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::TensorElementType;
use serde::{Deserialize, Serialize};

use crate::runtime::RuntimeError;

/// The metadata schema tag every model must carry in `anyd.schema`.
pub const MODEL_SCHEMA: &str = "anyd.model/1";

/// The command order of the convention: one-hot index and branch index.
pub const COMMANDS: [&str; 3] = ["left", "forward", "right"];

/// Number of waypoints per branch in the convention (every 0.5 s, 2.5 s ahead).
pub const WAYPOINTS: usize = 5;

/// Errors loading, checking or running models.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("reading model {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("loading model {path} with ONNX Runtime: {message}")]
    Load { path: PathBuf, message: String },
    #[error("model {path}: metadata `{key}` {problem}")]
    Metadata {
        path: PathBuf,
        key: String,
        problem: String,
    },
    #[error("model {path}: {problem}")]
    Signature { path: PathBuf, problem: String },
    #[error("model {model} disagrees with {reference} on {what}: {detail}")]
    Mismatch {
        model: PathBuf,
        reference: PathBuf,
        what: String,
        detail: String,
    },
    #[error("model {model}: region vocabulary does not match the region map ({map}): {problem}")]
    Vocabulary {
        model: PathBuf,
        map: String,
        problem: String,
    },
    #[error("ensemble {source_desc}: {problem}")]
    Ensemble {
        source_desc: String,
        problem: String,
    },
    #[error("bad model input: {0}")]
    Input(String),
    #[error("running model {path}: {message}")]
    Run { path: PathBuf, message: String },
}

/// How pixel values are normalised (`anyd.normalization`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Range of the values fed to the model: always `0..1` in this convention.
    pub input_scale: String,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// `inside_model`: the graph normalises, callers feed RGB in [0,1].
    pub applied: String,
}

/// What is known about one model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MemberInfo {
    pub path: PathBuf,
    /// `sha256:<hex>` of the file's bytes.
    pub sha256: String,
    pub seed: Option<String>,
    pub architecture: Option<String>,
    pub region_map_hash: Option<String>,
    pub val_ade: Option<f64>,
    pub val_fde: Option<f64>,
}

/// The shared contract of an ensemble's members: how to feed them and how to read their output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSpec {
    /// Region ids in index order: the model's `region` input is an index into this list.
    pub vocabulary: Vec<String>,
    /// Input image size `(height, width)`.
    pub input_size: (usize, usize),
    /// Always `RGB`.
    pub channel_order: String,
    pub normalization: Normalization,
    /// Output branches: 3 (`[N,3,5,2]`, all commands at once) or 1 (`[N,5,2]`, chosen by `command`).
    pub branches: usize,
    /// Waypoints per branch (5).
    pub waypoints: usize,
    /// Seconds between waypoints (0.5).
    pub waypoint_step_s: f32,
    /// Units of the waypoints (`m`).
    pub waypoint_units: String,
    /// One entry per member, in ensemble order.
    pub members: Vec<MemberInfo>,
}

impl ModelSpec {
    /// The members' `sha256:` hashes, in ensemble order.
    pub fn model_hashes(&self) -> Vec<String> {
        self.members.iter().map(|m| m.sha256.clone()).collect()
    }
    /// Floats per preprocessed frame: `3 · H · W`.
    pub fn pixels_per_frame(&self) -> usize {
        3 * self.input_size.0 * self.input_size.1
    }
}

/// The part of a member's spec that every other member must share.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct MemberSpec {
    pub vocabulary: Vec<String>,
    pub input_size: (usize, usize),
    pub channel_order: String,
    pub normalization: Normalization,
    pub branches: usize,
    pub waypoints: usize,
    pub waypoint_step_s: f32,
    pub waypoint_units: String,
    pub has_command_input: bool,
    pub info: MemberInfo,
}

fn meta_err(path: &Path, key: &str, problem: impl Into<String>) -> ModelError {
    ModelError::Metadata {
        path: path.to_path_buf(),
        key: key.to_string(),
        problem: problem.into(),
    }
}

fn sig_err(path: &Path, problem: impl Into<String>) -> ModelError {
    ModelError::Signature {
        path: path.to_path_buf(),
        problem: problem.into(),
    }
}

/// Reads and checks a loaded session's metadata and signature.
pub(crate) fn read_spec(
    session: &Session,
    path: &Path,
    sha256: String,
) -> Result<MemberSpec, ModelError> {
    let meta = session.metadata().map_err(|e| ModelError::Load {
        path: path.to_path_buf(),
        message: format!("reading metadata: {e}"),
    })?;
    let get = |key: &str| -> Result<String, ModelError> {
        meta.custom(key)
            .ok_or_else(|| meta_err(path, key, "is missing (not an anyd.model/1 model?)"))
    };
    let opt = |key: &str| meta.custom(key);

    let schema = get("anyd.schema")?;
    if schema != MODEL_SCHEMA {
        return Err(meta_err(
            path,
            "anyd.schema",
            format!("is {schema:?}, expected {MODEL_SCHEMA:?}"),
        ));
    }
    let vocabulary: Vec<String> =
        serde_json::from_str(&get("anyd.region_vocabulary")?).map_err(|e| {
            meta_err(
                path,
                "anyd.region_vocabulary",
                format!("is not a JSON list of strings: {e}"),
            )
        })?;
    if vocabulary.is_empty() {
        return Err(meta_err(path, "anyd.region_vocabulary", "is empty"));
    }
    let hw: Vec<usize> = serde_json::from_str(&get("anyd.input_size")?)
        .map_err(|e| meta_err(path, "anyd.input_size", format!("is not JSON [H, W]: {e}")))?;
    let input_size = match hw.as_slice() {
        [h, w] if *h > 0 && *w > 0 => (*h, *w),
        _ => {
            return Err(meta_err(
                path,
                "anyd.input_size",
                format!("is {hw:?}, expected [H, W] with H, W > 0"),
            ))
        }
    };
    let channel_order = opt("anyd.channel_order").unwrap_or_else(|| "RGB".into());
    if channel_order != "RGB" {
        return Err(meta_err(
            path,
            "anyd.channel_order",
            format!("is {channel_order:?}; only RGB is supported"),
        ));
    }
    let normalization: Normalization = match opt("anyd.normalization") {
        Some(s) => serde_json::from_str(&s).map_err(|e| {
            meta_err(
                path,
                "anyd.normalization",
                format!("is not the expected JSON object: {e}"),
            )
        })?,
        None => Normalization {
            input_scale: "0..1".into(),
            mean: vec![],
            std: vec![],
            applied: "inside_model".into(),
        },
    };
    if normalization.input_scale != "0..1" || normalization.applied != "inside_model" {
        return Err(meta_err(
            path,
            "anyd.normalization",
            format!(
                "has input_scale {:?} / applied {:?}; only \"0..1\" / \"inside_model\" are supported",
                normalization.input_scale, normalization.applied
            ),
        ));
    }
    if let Some(c) = opt("anyd.commands") {
        let cmds: Vec<String> = serde_json::from_str(&c)
            .map_err(|e| meta_err(path, "anyd.commands", format!("is not a JSON list: {e}")))?;
        if cmds != COMMANDS {
            return Err(meta_err(
                path,
                "anyd.commands",
                format!("is {cmds:?}, expected {COMMANDS:?}"),
            ));
        }
    }
    let waypoint_units = opt("anyd.waypoint_units").unwrap_or_else(|| "m".into());
    if waypoint_units != "m" {
        return Err(meta_err(
            path,
            "anyd.waypoint_units",
            format!("is {waypoint_units:?}; only metres (m) are supported"),
        ));
    }
    let waypoint_step_s: f32 = match opt("anyd.waypoint_step_s") {
        Some(s) => s.parse().map_err(|_| {
            meta_err(
                path,
                "anyd.waypoint_step_s",
                format!("{s:?} is not a number"),
            )
        })?,
        None => 0.5,
    };
    let meta_waypoints: Option<usize> =
        match opt("anyd.waypoints") {
            Some(s) => Some(s.parse().map_err(|_| {
                meta_err(path, "anyd.waypoints", format!("{s:?} is not an integer"))
            })?),
            None => None,
        };

    // Graph signature: the inputs the convention names, with the right element types.
    let mut has_command_input = false;
    for name in ["image", "speed", "region", "command"] {
        let Some(input) = session.inputs().iter().find(|i| i.name() == name) else {
            if name == "command" {
                continue;
            }
            let names: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
            return Err(sig_err(
                path,
                format!("has no input `{name}` (inputs: {names:?})"),
            ));
        };
        let want = if name == "region" {
            TensorElementType::Int64
        } else {
            TensorElementType::Float32
        };
        let ty = input.dtype().tensor_type();
        if ty != Some(want) {
            return Err(sig_err(
                path,
                format!("input `{name}` is {ty:?}, expected {want:?}"),
            ));
        }
        let shape: Vec<i64> = input
            .dtype()
            .tensor_shape()
            .map(|s| s.to_vec())
            .unwrap_or_default();
        match name {
            "image" => {
                if shape.len() != 4 {
                    return Err(sig_err(
                        path,
                        format!("input `image` has shape {shape:?}, expected [N,3,H,W]"),
                    ));
                }
                let declared = [3, input_size.0 as i64, input_size.1 as i64];
                for (i, (&got, want)) in shape[1..].iter().zip(declared).enumerate() {
                    if got >= 0 && got != want {
                        return Err(sig_err(
                            path,
                            format!(
                                "input `image` has shape {shape:?} but anyd.input_size says [{}, {}] (dim {} differs)",
                                input_size.0,
                                input_size.1,
                                i + 1
                            ),
                        ));
                    }
                }
            }
            "command" => {
                has_command_input = true;
                if shape.len() != 2 || (shape[1] >= 0 && shape[1] != 3) {
                    return Err(sig_err(
                        path,
                        format!("input `command` has shape {shape:?}, expected [N,3]"),
                    ));
                }
            }
            _ => {
                if shape.len() != 1 {
                    return Err(sig_err(
                        path,
                        format!("input `{name}` has shape {shape:?}, expected [N]"),
                    ));
                }
            }
        }
    }
    let Some(output) = session.outputs().iter().find(|o| o.name() == "waypoints") else {
        let names: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        return Err(sig_err(
            path,
            format!("has no output `waypoints` (outputs: {names:?})"),
        ));
    };
    if output.dtype().tensor_type() != Some(TensorElementType::Float32) {
        return Err(sig_err(path, "output `waypoints` is not float32"));
    }
    let oshape: Vec<i64> = output
        .dtype()
        .tensor_shape()
        .map(|s| s.to_vec())
        .unwrap_or_default();
    let (branches, waypoints) = match oshape.as_slice() {
        [_, 3, k, 2] if *k > 0 => (3, *k as usize),
        [_, k, 2] if *k > 0 => (1, *k as usize),
        _ => {
            return Err(sig_err(
                path,
                format!("output `waypoints` has shape {oshape:?}, expected [N,3,{WAYPOINTS},2] or [N,{WAYPOINTS},2]"),
            ))
        }
    };
    if let Some(m) = meta_waypoints {
        if m != waypoints {
            return Err(meta_err(
                path,
                "anyd.waypoints",
                format!("says {m} but the output has {waypoints} per branch"),
            ));
        }
    }
    if branches == 1 && !has_command_input {
        return Err(sig_err(
            path,
            "outputs one branch ([N,K,2]) but has no `command` input to choose it",
        ));
    }
    let parse_f = |k: &str| opt(k).and_then(|s| s.parse::<f64>().ok());
    Ok(MemberSpec {
        vocabulary,
        input_size,
        channel_order,
        normalization,
        branches,
        waypoints,
        waypoint_step_s,
        waypoint_units,
        has_command_input,
        info: MemberInfo {
            path: path.to_path_buf(),
            sha256,
            seed: opt("anyd.seed"),
            architecture: opt("anyd.architecture"),
            region_map_hash: opt("anyd.region_map_hash"),
            val_ade: parse_f("anyd.val_ade"),
            val_fde: parse_f("anyd.val_fde"),
        },
    })
}

/// Names the first difference of member `b` from the reference member `a`: `(what, detail)`.
pub(crate) fn compare(a: &MemberSpec, b: &MemberSpec) -> Option<(String, String)> {
    let diff = |what: &str, theirs: String, ours: String| {
        Some((what.to_string(), format!("{theirs} instead of {ours}")))
    };
    if a.vocabulary != b.vocabulary {
        return Some((
            "region vocabulary".into(),
            describe_vocab_diff(&b.vocabulary, &a.vocabulary),
        ));
    }
    if a.input_size != b.input_size {
        let hw = |s: &MemberSpec| format!("[{}, {}]", s.input_size.0, s.input_size.1);
        return diff("input size [H, W]", hw(b), hw(a));
    }
    if (a.branches, a.waypoints) != (b.branches, b.waypoints) {
        let shape = |s: &MemberSpec| {
            if s.branches == 3 {
                format!("[N,3,{},2]", s.waypoints)
            } else {
                format!("[N,{},2]", s.waypoints)
            }
        };
        return diff("output shape", shape(b), shape(a));
    }
    if a.waypoint_step_s != b.waypoint_step_s {
        return diff(
            "waypoint step",
            format!("{} s", b.waypoint_step_s),
            format!("{} s", a.waypoint_step_s),
        );
    }
    if a.normalization != b.normalization {
        return diff(
            "normalisation",
            format!("{:?}", b.normalization),
            format!("{:?}", a.normalization),
        );
    }
    None
}

/// A short human description of how vocabulary `theirs` differs from `ours`.
pub(crate) fn describe_vocab_diff(theirs: &[String], ours: &[String]) -> String {
    if let Some(i) = (0..theirs.len().min(ours.len())).find(|&i| theirs[i] != ours[i]) {
        return format!("index {i} is {:?} instead of {:?}", theirs[i], ours[i]);
    }
    if theirs.len() != ours.len() {
        return format!("{} region ids instead of {}", theirs.len(), ours.len());
    }
    "identical".into()
}
