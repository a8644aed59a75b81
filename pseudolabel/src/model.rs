//! One ONNX model of the ensemble: its metadata (the anyd model convention) and its graph signature.
//!
//! Everything the pipeline needs to feed a model correctly is read from `metadata_props`
//! (`anyd.*` keys) and checked against the graph's declared inputs and output, so a model that
//! would silently produce garbage (wrong vocabulary, wrong input size) is refused at load time.

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::TensorElementType;
use serde::{Deserialize, Serialize};

use crate::convention::{COMMANDS, WAYPOINTS};
use crate::interface::{Interface, OutputLayout};
use crate::runtime::RuntimeError;

/// The metadata schema tag every model must carry in `anyd.schema`.
pub const MODEL_SCHEMA: &str = "anyd.model/1";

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
    /// Region ids in index order: the model's `region` input is an index into this list (empty
    /// when an `[interface]` makes the region input a city index).
    pub vocabulary: Vec<String>,
    /// Input image size `(height, width)`.
    pub input_size: (usize, usize),
    /// `RGB`, or `BGR` with an `[interface]` that says so.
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
    /// The `[interface]` of the ensemble file, when the models follow another convention.
    pub interface: Option<Interface>,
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
    /// The batch size the model was exported with, when fixed (`[1,3,H,W]`): batches are fed in
    /// pieces of this size.
    pub fixed_batch: Option<usize>,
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

/// Reads and checks a loaded session's metadata and signature. Without an `[interface]` the model
/// must follow anyd's convention and carry its metadata; with one, the metadata is optional and
/// the interface names the inputs and output and says how to feed and read them.
pub(crate) fn read_spec(
    session: &Session,
    path: &Path,
    sha256: String,
    interface: Option<&Interface>,
) -> Result<MemberSpec, ModelError> {
    let meta = session.metadata().map_err(|e| ModelError::Load {
        path: path.to_path_buf(),
        message: format!("reading metadata: {e}"),
    })?;
    let anyd_convention = Interface::default();
    let iface = interface.unwrap_or(&anyd_convention);
    let foreign = interface.is_some();
    let opt = |key: &str| meta.custom(key);
    let get = |key: &str| -> Result<String, ModelError> {
        opt(key).ok_or_else(|| meta_err(path, key, "is missing (not an anyd.model/1 model?)"))
    };

    match opt("anyd.schema") {
        Some(schema) if schema != MODEL_SCHEMA => {
            return Err(meta_err(
                path,
                "anyd.schema",
                format!("is {schema:?}, expected {MODEL_SCHEMA:?}"),
            ))
        }
        Some(_) => {}
        None if foreign => {}
        None => {
            return Err(meta_err(
                path,
                "anyd.schema",
                "is missing (not an anyd.model/1 model? a model from another codebase needs an [interface] table in ensemble.toml)",
            ))
        }
    }
    let vocabulary: Vec<String> = match opt("anyd.region_vocabulary") {
        Some(v) => serde_json::from_str(&v).map_err(|e| {
            meta_err(
                path,
                "anyd.region_vocabulary",
                format!("is not a JSON list of strings: {e}"),
            )
        })?,
        None if iface.city_index.is_some() => Vec::new(),
        None if foreign => return Err(meta_err(
            path,
            "anyd.region_vocabulary",
            "is missing: without it the region input must be a city index ([interface] city_index)",
        )),
        None => get("anyd.region_vocabulary").map(|_| Vec::new())?,
    };
    if vocabulary.is_empty() && iface.city_index.is_none() {
        return Err(meta_err(path, "anyd.region_vocabulary", "is empty"));
    }
    let image_shape = input_shape(session, &iface.image);
    let from_meta = match opt("anyd.input_size") {
        Some(text) => {
            let hw: Vec<usize> = serde_json::from_str(&text).map_err(|e| {
                meta_err(path, "anyd.input_size", format!("is not JSON [H, W]: {e}"))
            })?;
            match hw.as_slice() {
                [h, w] if *h > 0 && *w > 0 => Some((*h, *w)),
                _ => {
                    return Err(meta_err(
                        path,
                        "anyd.input_size",
                        format!("is {hw:?}, expected [H, W] with H, W > 0"),
                    ))
                }
            }
        }
        None => None,
    };
    let from_shape = match image_shape.as_deref() {
        Some([_, _, h, w]) if *h > 0 && *w > 0 => Some((*h as usize, *w as usize)),
        _ => None,
    };
    let input_size = match (iface.input_size, from_meta) {
        (Some([h, w]), _) => (h, w),
        (None, Some(hw)) => hw,
        (None, None) if foreign => from_shape.ok_or_else(|| {
            sig_err(
                path,
                format!(
                    "input `{}` has no fixed height and width ({image_shape:?}): give input_size = [H, W] in [interface]",
                    iface.image
                ),
            )
        })?,
        (None, None) => get("anyd.input_size").map(|_| (0, 0))?,
    };
    let channel_order = if foreign {
        format!("{:?}", iface.channel_order).to_uppercase()
    } else {
        let order = opt("anyd.channel_order").unwrap_or_else(|| "RGB".into());
        if order != "RGB" {
            return Err(meta_err(
                path,
                "anyd.channel_order",
                format!("is {order:?}; only RGB is supported without an [interface] table"),
            ));
        }
        order
    };
    let normalization = if foreign {
        Normalization {
            input_scale: format!("0..{}", iface.pixel_max),
            mean: iface.mean.map(Vec::from).unwrap_or_default(),
            std: iface.std.map(Vec::from).unwrap_or_default(),
            applied: if iface.mean.is_some() {
                "by_anyd"
            } else {
                "inside_model"
            }
            .into(),
        }
    } else {
        anyd_normalization(path, opt("anyd.normalization"))?
    };
    if !foreign {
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
    }
    let waypoint_units = opt("anyd.waypoint_units").unwrap_or_else(|| "m".into());
    if waypoint_units != "m" && !foreign {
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

    // Graph signature: the inputs the interface names, with the right element types.
    let mut has_command_input = false;
    let mut fixed_batch = None;
    for (role, name) in [
        ("image", &iface.image),
        ("speed", &iface.speed),
        ("region", &iface.region),
        ("command", &iface.command),
    ] {
        let Some(input) = session.inputs().iter().find(|i| i.name() == name.as_str()) else {
            if role == "command" {
                continue;
            }
            let names: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
            let hint = if foreign {
                ""
            } else {
                "; a model from another codebase needs an [interface] table in ensemble.toml"
            };
            return Err(sig_err(
                path,
                format!("has no {role} input `{name}` (inputs: {names:?}){hint}"),
            ));
        };
        let want = if role == "region" {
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
        match role {
            "image" => {
                if shape.len() != 4 {
                    return Err(sig_err(
                        path,
                        format!("input `{name}` has shape {shape:?}, expected [N,3,H,W]"),
                    ));
                }
                let declared = [3, input_size.0 as i64, input_size.1 as i64];
                for (i, (&got, want)) in shape[1..].iter().zip(declared).enumerate() {
                    if got >= 0 && got != want {
                        return Err(sig_err(
                            path,
                            format!(
                                "input `{name}` has shape {shape:?} but the input size is [{}, {}] (dim {} differs)",
                                input_size.0,
                                input_size.1,
                                i + 1
                            ),
                        ));
                    }
                }
                if shape[0] > 0 {
                    fixed_batch = Some(shape[0] as usize);
                }
            }
            "command" => {
                has_command_input = true;
                if shape.len() != 2 || (shape[1] >= 0 && shape[1] != 3) {
                    return Err(sig_err(
                        path,
                        format!("input `{name}` has shape {shape:?}, expected [N,3]"),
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
    let out_name = iface.output.as_str();
    let Some(output) = session.outputs().iter().find(|o| o.name() == out_name) else {
        let names: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        return Err(sig_err(
            path,
            format!("has no output `{out_name}` (outputs: {names:?})"),
        ));
    };
    if output.dtype().tensor_type() != Some(TensorElementType::Float32) {
        return Err(sig_err(path, format!("output `{out_name}` is not float32")));
    }
    let oshape: Vec<i64> = output
        .dtype()
        .tensor_shape()
        .map(|s| s.to_vec())
        .unwrap_or_default();
    let shaped = match oshape.as_slice() {
        [_, 3, k, 2] if *k > 0 => Some((3, *k as usize)),
        [_, k, 2] if *k > 0 => Some((1, *k as usize)),
        _ => None,
    };
    let (branches, waypoints) = match (iface.output_layout, shaped) {
        (OutputLayout::Auto, Some(bk))
        | (OutputLayout::All, Some(bk @ (3, _)))
        | (OutputLayout::Commanded, Some(bk @ (1, _))) => bk,
        (layout, _) => {
            let want = match layout {
                OutputLayout::Auto => format!("[N,3,{WAYPOINTS},2] or [N,{WAYPOINTS},2]"),
                OutputLayout::All => format!("[N,3,{WAYPOINTS},2] (output_layout = \"all\")"),
                OutputLayout::Commanded => {
                    format!("[N,{WAYPOINTS},2] (output_layout = \"commanded\")")
                }
            };
            return Err(sig_err(
                path,
                format!("output `{out_name}` has shape {oshape:?}, expected {want}"),
            ));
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
            format!(
                "outputs one branch ([N,K,2]) but has no command input `{}` to choose it",
                iface.command
            ),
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
        fixed_batch,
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

/// The declared shape of input `name`, if the model has it.
fn input_shape(session: &Session, name: &str) -> Option<Vec<i64>> {
    let input = session.inputs().iter().find(|i| i.name() == name)?;
    input.dtype().tensor_shape().map(|s| s.to_vec())
}

/// `anyd.normalization` of an anyd model: only "normalised inside the graph, fed [0, 1]".
fn anyd_normalization(path: &Path, text: Option<String>) -> Result<Normalization, ModelError> {
    let normalization: Normalization = match text {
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
                "has input_scale {:?} / applied {:?}; only \"0..1\" / \"inside_model\" are supported without an [interface] table",
                normalization.input_scale, normalization.applied
            ),
        ));
    }
    Ok(normalization)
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
