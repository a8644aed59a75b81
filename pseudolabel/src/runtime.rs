//! Finding and loading ONNX Runtime.
//!
//! `ort` is built with `load-dynamic`: the shared library comes from the PyPI `onnxruntime` wheel that
//! `scripts/setup.sh` installs into `.venv`, so nothing is downloaded at build or run time. The library
//! can be loaded once per process, and ort allows one environment per process, so both live in a
//! process-wide cell and every [`Ensemble`](crate::Ensemble) shares them.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;

/// ONNX Runtime could not be found or loaded.
#[derive(Debug, Clone, thiserror::Error)]
#[error("ONNX Runtime is not available: {problem} (tried: {tried}); run scripts/setup.sh or set ORT_DYLIB_PATH to libonnxruntime.so")]
pub struct RuntimeError {
    /// What went wrong.
    pub problem: String,
    /// The places that were looked at, in order.
    pub tried: String,
}

static ENVIRONMENT: OnceLock<Result<(PathBuf, Environment), RuntimeError>> = OnceLock::new();

/// Loads ONNX Runtime (once per process) and returns the shared environment.
///
/// The library is `$ORT_DYLIB_PATH` when set, else
/// `<repo>/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so*`.
pub(crate) fn environment() -> Result<&'static Environment, RuntimeError> {
    match ENVIRONMENT.get_or_init(load) {
        Ok((_, env)) => Ok(env),
        Err(e) => Err(e.clone()),
    }
}

/// Loads ONNX Runtime and returns the path of the library that was loaded.
///
/// ```
/// match anyd_pseudolabel::init_runtime() {
///     Ok(path) => assert!(path.to_string_lossy().contains("onnxruntime")),
///     // Not installed (scripts/setup.sh installs it): the error says what was tried.
///     Err(err) => assert!(err.to_string().contains("scripts/setup.sh")),
/// }
/// ```
pub fn init_runtime() -> Result<&'static Path, RuntimeError> {
    environment()?;
    match ENVIRONMENT.get() {
        Some(Ok((path, _))) => Ok(path),
        _ => unreachable!("environment() succeeded"),
    }
}

/// The candidate library paths, in the order they are tried.
fn candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        out.push(PathBuf::from(p));
        // An explicit path is the user's choice: don't silently fall back to another library.
        return out;
    }
    let repo = anyd_io::default_data_dir().join("..");
    let lib = repo.join(".venv").join("lib");
    if let Ok(entries) = std::fs::read_dir(&lib) {
        let mut pythons: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("python3"))
            })
            .collect();
        pythons.sort();
        for py in pythons {
            let capi = py.join("site-packages/onnxruntime/capi");
            if let Ok(files) = std::fs::read_dir(&capi) {
                let mut libs: Vec<PathBuf> = files
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| {
                        p.file_name()
                            .and_then(|n| n.to_str())
                            .is_some_and(|n| n.starts_with("libonnxruntime.so"))
                    })
                    .collect();
                // Prefer the versioned file (the real library) over a bare symlink name.
                libs.sort_by_key(|p| std::cmp::Reverse(p.as_os_str().len()));
                out.extend(libs);
            }
        }
    }
    if out.is_empty() {
        out.push(lib.join("python3*/site-packages/onnxruntime/capi/libonnxruntime.so*"));
    }
    out
}

fn load() -> Result<(PathBuf, Environment), RuntimeError> {
    let candidates = candidates();
    let tried = candidates
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let mut problem = String::from("no library file found");
    for path in &candidates {
        if !path.is_file() {
            problem = format!("{} does not exist", path.display());
            continue;
        }
        match ort::init_from(path) {
            Ok(builder) => {
                return builder
                    .with_name("anyd-pseudolabel")
                    .with_telemetry(false)
                    .build()
                    .map(|env| {
                        // ONNX Runtime's own info logs (session options, devices) are noise in batch jobs.
                        env.set_log_level(ort::logging::LogLevel::Warning);
                        (path.clone(), env)
                    })
                    .map_err(|e| RuntimeError {
                        problem: format!("creating the environment: {e}"),
                        tried: tried.clone(),
                    });
            }
            Err(e) => problem = e.to_string(),
        }
    }
    Err(RuntimeError { problem, tried })
}
