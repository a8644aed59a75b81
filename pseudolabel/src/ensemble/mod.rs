//! The three-seed ensemble: loading and cross-checking members, inference and the per-branch
//! statistics whose variance is each pseudo-label's confidence.
//!
//! The files follow a batch's path: `members` (what `--model` names → the member files and the
//! `ensemble.toml`), `load` (sessions, cross-checks), `infer` (a batch through every member, in
//! anyd's convention whatever the models' own) and `statistics` (member outputs → mean, variance,
//! score); `options` is how ONNX Runtime runs them. The frames come in already as model input
//! ([`crate::model_input`]).

mod infer;
mod load;
mod members;
mod options;
mod statistics;

pub use infer::FrameInput;
pub use members::calibration_of;
pub use options::{EnsembleOptions, GraphOptimization};
pub use statistics::{member_statistics, BranchStats, FrameStats};

use std::path::PathBuf;
use std::sync::Mutex;

use anyd_regions::RegionMap;
use ort::session::Session;

use crate::interface::Interface;
use crate::model::{self, ModelError, ModelSpec};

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
/// # if anyd_pseudolabel::init_runtime().is_err() { return; }
/// let ensemble = Ensemble::from_toml(&dir.join("ensemble.toml")).unwrap();
/// let (h, w) = ensemble.spec().input_size;
/// let image = image::RgbImage::new(64, 48);
/// let pixels = anyd_pseudolabel::model_input(&image, (h, w));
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

impl Ensemble {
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

    /// The options the members' sessions were built with.
    pub fn options(&self) -> &EnsembleOptions {
        &self.options
    }
}
