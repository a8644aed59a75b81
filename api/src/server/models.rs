//! The model ensemble as the service uses it: loaded from the configured paths, checked against
//! the region map, and fed through a [`Batcher`] thread.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyd_regions::map::RegionMap;
use image::DynamicImage;
use serde::Serialize;

use super::batcher::Batcher;
use super::config::ServeConfig;
use super::metrics::Metrics;

/// Command branches in model order.
pub const COMMANDS: [&str; 3] = ["left", "forward", "right"];

/// One frame ready for the ensemble.
#[derive(Debug, Clone)]
pub struct FrameIn {
    /// Preprocessed pixels, `3 × H × W`, RGB in [0, 1].
    pub pixels: Vec<f32>,
    /// m/s.
    pub speed: f32,
    /// Vocabulary index of the region.
    pub region: i64,
}

/// Ensemble statistics of one command branch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BranchOut {
    /// Mean waypoints over the members, metres, ego frame (x right, y forward).
    pub mean: [[f32; 2]; 5],
    /// Variance over the members per waypoint (m², x and y summed).
    pub variance: [f32; 5],
    /// Confidence score (higher is more confident).
    pub score: f32,
    /// Largest of `variance`: what the pseudo-label filter compares.
    pub max_variance: f32,
}

/// Ensemble statistics of one frame: all three branches, order left, forward, right.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameOut {
    pub branches: [BranchOut; 3],
}

/// One member model file.
#[derive(Debug, Clone, Serialize)]
pub struct MemberVersion {
    pub file: String,
    pub sha256: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub architecture: Option<String>,
}

/// What a client needs to know about the models that answered.
#[derive(Debug, Clone, Serialize)]
pub struct ModelsInfo {
    pub members: Vec<MemberVersion>,
    /// `[H, W]` the images are resized to.
    pub input_size: [usize; 2],
    /// The region map the models were trained for (`anyd.region_map_hash`), when recorded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub region_map_hash: Option<String>,
}

type Preprocess = dyn Fn(&DynamicImage) -> Vec<f32> + Send + Sync;

/// A loaded ensemble with its inference thread.
pub struct Models {
    pub info: ModelsInfo,
    preprocess: Arc<Preprocess>,
    pub batcher: Batcher<FrameIn, FrameOut>,
}

impl std::fmt::Debug for Models {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Models").field("info", &self.info).finish()
    }
}

impl Models {
    /// The `sha256:` of each member, in ensemble order.
    pub fn member_hashes(&self) -> Vec<String> {
        self.info.members.iter().map(|m| m.sha256.clone()).collect()
    }

    /// Resizes and scales a decoded image to the models' input (CPU work: call off the async workers).
    pub fn preprocess(&self, image: &DynamicImage) -> Vec<f32> {
        (self.preprocess)(image)
    }

    /// Loads the configured ensemble and checks its region vocabulary against `map`.
    pub fn load(
        config: &ServeConfig,
        map: &RegionMap,
        metrics: Arc<Metrics>,
    ) -> Result<Self, String> {
        let paths = resolve_model_paths(&config.models)?;
        let _ = (map, metrics, paths);
        Err("the anyd-pseudolabel ensemble API is not available in this build yet".to_string())
    }

    /// Wraps an already loaded predictor (used by [`Models::load`]).
    pub fn from_parts<F>(
        info: ModelsInfo,
        preprocess: Arc<Preprocess>,
        predict: F,
        config: &ServeConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Self, String>
    where
        F: Fn(Vec<FrameIn>) -> Result<Vec<FrameOut>, String> + Send + 'static,
    {
        let batcher = Batcher::spawn(
            "ensemble",
            predict,
            config.max_batch,
            Duration::from_millis(config.max_wait_ms),
            config.queue,
            metrics,
        )
        .map_err(|e| format!("starting the inference thread: {e}"))?;
        Ok(Self {
            info,
            preprocess,
            batcher,
        })
    }
}

/// Expands the configured model paths: a directory means its `ensemble.toml`.
fn resolve_model_paths(paths: &[PathBuf]) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let toml = p.join("ensemble.toml");
            if !toml.is_file() {
                return Err(format!(
                    "model directory {} has no ensemble.toml",
                    p.display()
                ));
            }
            out.push(toml);
        } else if p.is_file() {
            out.push(p.clone());
        } else {
            return Err(format!("model path {} does not exist", p.display()));
        }
    }
    Ok(out)
}
