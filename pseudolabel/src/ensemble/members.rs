//! What `--model` names, resolved: one directory (its `ensemble.toml`, else its `*.onnx` files),
//! one ensemble file (its members, `[calibration]` and `[interface]`), or the model files
//! themselves.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::filter::Calibration;
use crate::interface::Interface;
use crate::model::ModelError;

/// The ensemble file format (`ensemble.toml`): member paths relative to the file, and optionally
/// the calibrated default filter.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct EnsembleFile {
    members: Vec<PathBuf>,
    #[serde(default)]
    pub(super) calibration: Option<Calibration>,
    /// How to feed and read models of another convention.
    #[serde(default)]
    pub(super) interface: Option<Interface>,
}

impl EnsembleFile {
    /// Reads and checks an ensemble file.
    pub(super) fn read(file: &Path) -> Result<EnsembleFile, ModelError> {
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

    /// The member files, resolved relative to the ensemble file at `file`.
    pub(super) fn member_paths(&self, file: &Path) -> Vec<PathBuf> {
        let base = file.parent().unwrap_or(Path::new("."));
        self.members.iter().map(|m| base.join(m)).collect()
    }
}

/// The ensemble file `--model` names: one directory holding `ensemble.toml`, or one `.toml` file.
pub(super) fn ensemble_file_of(paths: &[PathBuf]) -> Option<PathBuf> {
    match paths {
        [one] if one.is_dir() && one.join("ensemble.toml").is_file() => {
            Some(one.join("ensemble.toml"))
        }
        [one] if one.extension().is_some_and(|e| e == "toml") => Some(one.clone()),
        _ => None,
    }
}

/// The member files of what `--model` names when it names no ensemble file
/// ([`ensemble_file_of`]): a directory's `*.onnx` files, or the model files themselves.
pub(super) fn member_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>, ModelError> {
    match paths {
        [one] if one.is_dir() => onnx_files_in(one),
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

/// The `*.onnx` files of a directory without `ensemble.toml`, sorted by name.
fn onnx_files_in(dir: &Path) -> Result<Vec<PathBuf>, ModelError> {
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

/// The calibrated default filter of what `--model` names: the `[calibration]` of its
/// `ensemble.toml` (one directory holding one, or the file itself); `None` for model files listed
/// one by one, a directory without `ensemble.toml`, or a file without the table.
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// let toml = dir.path().join("ensemble.toml");
/// std::fs::write(&toml, "members = [\"a.onnx\", \"b.onnx\"]\n").unwrap();
/// assert_eq!(anyd_pseudolabel::calibration_of(&[toml.clone()]).unwrap(), None);
/// std::fs::write(&toml, "members = [\"a.onnx\", \"b.onnx\"]\n[calibration]\nmax_variance = 0.02\n\
///     target_ade = 0.3\nscore_p50 = 0.01\nscore_p90 = 0.05\n").unwrap();
/// let c = anyd_pseudolabel::calibration_of(&[dir.path().to_path_buf()]).unwrap().unwrap();
/// assert_eq!(c.max_variance, 0.02);
/// std::fs::write(&toml, "members = [\"a.onnx\"]\n[calibration]\nmax_variance = -1\n\
///     target_ade = 0.3\nscore_p50 = 0.01\nscore_p90 = 0.05\n").unwrap();
/// let err = anyd_pseudolabel::calibration_of(&[toml]).unwrap_err().to_string();
/// assert!(err.contains("[calibration]: max_variance -1"), "{err}");
/// ```
pub fn calibration_of(paths: &[PathBuf]) -> Result<Option<Calibration>, ModelError> {
    match ensemble_file_of(paths) {
        Some(file) => Ok(EnsembleFile::read(&file)?.calibration),
        None => Ok(None),
    }
}
