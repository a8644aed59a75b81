//! Loading: a session per member file, each model's spec read and checked against the first's.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::Session;
use sha2::{Digest, Sha256};

use super::members::{ensemble_file_of, member_files, EnsembleFile};
use super::{Ensemble, EnsembleOptions, Member};
use crate::convention::WAYPOINTS;
use crate::interface::Interface;
use crate::model::{self, MemberSpec, ModelError, ModelSpec};
use crate::runtime;

impl Ensemble {
    /// Loads the given model files as one ensemble (at least two members).
    pub fn load(paths: &[PathBuf]) -> Result<Ensemble, ModelError> {
        Self::build(paths, &EnsembleOptions::default(), None)
    }

    /// Loads a directory: its `ensemble.toml` when present, else every `*.onnx` file in name order.
    pub fn from_dir(dir: &Path) -> Result<Ensemble, ModelError> {
        Self::open(&[dir.to_path_buf()], &EnsembleOptions::default())
    }

    /// Loads an ensemble file: `members = ["a.onnx", "b.onnx", "c.onnx"]`, paths relative to the
    /// file, and optionally its `[interface]` (models of another convention).
    pub fn from_toml(file: &Path) -> Result<Ensemble, ModelError> {
        Self::load_toml(file, &EnsembleOptions::default())
    }

    /// Loads from what a user named: one directory, one `.toml` file, or several model files.
    pub fn open(paths: &[PathBuf], options: &EnsembleOptions) -> Result<Ensemble, ModelError> {
        match ensemble_file_of(paths) {
            Some(file) => Self::load_toml(&file, options),
            None => Self::build(&member_files(paths)?, options, None),
        }
    }

    fn load_toml(file: &Path, options: &EnsembleOptions) -> Result<Ensemble, ModelError> {
        let parsed = EnsembleFile::read(file)?;
        Self::build(&parsed.member_paths(file), options, parsed.interface)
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
        // Reading, hashing and building each member's session (graph optimisation included) are
        // independent and most of a job's start: side by side, one thread per member. The checks
        // between members then run in the members' order, so errors do not depend on timing. (All
        // members' file bytes are in memory at once while their sessions are built.)
        let opened: Vec<Result<(Session, String), ModelError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = paths
                .iter()
                .map(|path| scope.spawn(move || open_member(path, options, env)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                .collect()
        });
        let mut members = Vec::with_capacity(paths.len());
        let mut specs: Vec<MemberSpec> = Vec::with_capacity(paths.len());
        for (path, opened) in paths.iter().zip(opened) {
            let (session, sha256) = opened?;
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
}

/// Reads a member's file and builds its session; with the file's `sha256:` hash.
fn open_member(
    path: &Path,
    options: &EnsembleOptions,
    env: &Environment,
) -> Result<(Session, String), ModelError> {
    let bytes = std::fs::read(path).map_err(|source| ModelError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let sha256 = format!("sha256:{}", hex::encode(Sha256::digest(&bytes)));
    let session = options
        .session_builder(env)
        .map_err(|e| ort_err(path, e))?
        .commit_from_memory(&bytes)
        .map_err(|e| ort_err(path, e))?;
    Ok((session, sha256))
}

fn ort_err(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::Load {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}
