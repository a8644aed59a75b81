//! The model ensemble as the service uses it: loaded from the configured paths, checked against
//! the region map, and fed through a [`Batcher`] thread.

use std::sync::Arc;
use std::time::Duration;

use anyd_pseudolabel::{Ensemble, JpegDecoding};
use anyd_regions::RegionMap;
use image::RgbImage;
use serde::Serialize;

use super::batcher::Batcher;
use super::config::ServeConfig;
use super::metrics::Metrics;

pub use anyd_pseudolabel::{BranchStats, FrameInput, FrameStats};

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

/// A loaded ensemble with its inference thread.
pub struct Models {
    pub info: ModelsInfo,
    /// How uploaded JPEGs are decoded before the resize (the config's `jpeg_decoding`).
    pub jpeg_decoding: JpegDecoding,
    /// The threshold `passes_filter` uses: the config's `filter_max_variance`, else the
    /// ensemble's calibrated default filter, else [`UNCALIBRATED_FILTER_MAX_VARIANCE`].
    pub filter_max_variance: f32,
    pub batcher: Batcher<FrameInput, FrameStats>,
}

/// `passes_filter`'s threshold (m²) for an ensemble without a `[calibration]` table.
pub const UNCALIBRATED_FILTER_MAX_VARIANCE: f32 = 0.5;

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

    /// The models' input of a decoded image: [`anyd_pseudolabel::model_input`] at their input size
    /// (CPU work: call off the async workers).
    pub fn model_input(&self, image: &RgbImage) -> Vec<f32> {
        let [h, w] = self.info.input_size;
        anyd_pseudolabel::model_input(image, (h, w))
    }

    /// Loads the configured ensemble and checks its region vocabulary against `map`.
    pub fn load(
        config: &ServeConfig,
        map: &RegionMap,
        metrics: Arc<Metrics>,
    ) -> Result<Self, String> {
        for p in &config.models {
            if !p.exists() {
                return Err(format!("model path {} does not exist", p.display()));
            }
        }
        anyd_pseudolabel::init_runtime().map_err(|e| e.to_string())?;
        let options = config.ensemble;
        let ensemble = Ensemble::open(&config.models, &options).map_err(|e| e.to_string())?;
        tracing::info!(ort = %options.describe(), "ensemble loaded");
        let calibration =
            anyd_pseudolabel::calibration_of(&config.models).map_err(|e| e.to_string())?;
        // Requests carry the map's region index; the models may encode regions their own way.
        let region_inputs = ensemble.region_inputs(map).map_err(|e| e.to_string())?;
        let spec = ensemble.spec();
        let info = ModelsInfo {
            members: spec
                .members
                .iter()
                .map(|m| MemberVersion {
                    file: m
                        .path
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                    sha256: m.sha256.clone(),
                    seed: m.seed.clone(),
                    architecture: m.architecture.clone(),
                })
                .collect(),
            input_size: [spec.input_size.0, spec.input_size.1],
            region_map_hash: spec.members.first().and_then(|m| m.region_map_hash.clone()),
        };
        let mut models = Self::from_parts(
            info,
            move |mut frames: Vec<FrameInput>| {
                for f in &mut frames {
                    f.region = usize::try_from(f.region)
                        .ok()
                        .and_then(|i| region_inputs.get(i).copied())
                        .ok_or_else(|| format!("region index {} is not in the map", f.region))?;
                }
                ensemble.predict(&frames).map_err(|e| e.to_string())
            },
            config,
            metrics,
        )?;
        if config.filter_max_variance.is_none() {
            if let Some(c) = calibration {
                models.filter_max_variance = c.max_variance;
            }
        }
        Ok(models)
    }

    /// Wraps an already loaded predictor (used by [`Models::load`]).
    pub fn from_parts<F>(
        info: ModelsInfo,
        predict: F,
        config: &ServeConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Self, String>
    where
        F: Fn(Vec<FrameInput>) -> Result<Vec<FrameStats>, String> + Send + 'static,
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
            jpeg_decoding: config.decode.jpeg_decoding,
            filter_max_variance: config
                .filter_max_variance
                .unwrap_or(UNCALIBRATED_FILTER_MAX_VARIANCE),
            batcher,
        })
    }
}
