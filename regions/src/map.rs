//! The region map (`regions.json`, schema `anyd.regions/1`): the contract every other crate reads.
//!
//! The order of [`RegionMap::vocabulary`] is the region index `g` a model is conditioned on, so it
//! only ever grows: rebuilding with `--previous` keeps existing ids at their index.

use serde::{Deserialize, Serialize};

/// The schema tag written to and required from every region map.
pub const SCHEMA: &str = "anyd.regions/1";

/// A WGS84 position in degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatLon {
    pub lat: f64,
    pub lon: f64,
}

/// A lat/lon rectangle in degrees (`west <= east`; cities never straddle the antimeridian).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Extent {
    pub west: f64,
    pub south: f64,
    pub east: f64,
    pub north: f64,
}

/// What the clustering saw for each point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Features {
    /// Projected position (x, y metres) only.
    #[default]
    Position,
    /// Position plus speed and heading derived from timestamped tracks, scaled.
    Traffic,
}

/// One region (a K-means cluster, possibly a refinement of a parent region).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Region {
    /// Stable id, e.g. `MIA-0`, or `MIA-1.0` for a refinement of `MIA-1`.
    pub id: String,
    /// Id of the region this one refines, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent: Option<String>,
    /// Centroid position.
    pub centroid: LatLon,
    /// Number of trace points assigned to this region by the build.
    pub points: u64,
}

/// Point counts of a city's build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct PointCounts {
    /// Points read from the inputs for this city.
    pub read: u64,
    /// Points clustered.
    pub used: u64,
    /// Valid points outside the city's extent.
    pub outside: u64,
    /// NaN, infinite or out-of-range coordinates.
    pub invalid: u64,
}

/// One city of the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct City {
    /// Short code, e.g. `MIA`.
    pub code: String,
    pub name: String,
    pub extent: Extent,
    /// Origin of the local metric projection (the city centre).
    pub origin: LatLon,
    /// Number of top-level clusters.
    pub k: usize,
    pub features: Features,
    pub points: PointCounts,
    /// Sum of squared distances (m²) of points to their centroid, in the projected plane.
    pub inertia: f64,
    /// Regions of the city: top-level ones first, refinements after their parent.
    pub regions: Vec<Region>,
}

/// One input file of the build.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Input {
    /// File name as given (relative paths stay relative, so maps are byte-identical across checkouts).
    pub file: String,
    pub points: u64,
    /// `sha256:` of the file's bytes.
    pub sha256: String,
}

/// Build settings recorded in the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildConfig {
    pub seed: u64,
    pub n_runs: usize,
    pub features: Features,
}

/// A versioned region map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionMap {
    /// Always [`SCHEMA`].
    pub schema: String,
    /// The tool that wrote it, e.g. `anyd 0.1.0`.
    pub generator: String,
    pub config: BuildConfig,
    pub inputs: Vec<Input>,
    pub cities: Vec<City>,
    /// All region ids in index order: the index is the model's one-hot region `g`.
    pub vocabulary: Vec<String>,
    /// `sha256:` over the canonical JSON of everything above; also the map's version.
    pub content_hash: String,
}
