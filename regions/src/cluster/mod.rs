//! Per-city K-means on projected points, behind the [`Clusterer`] trait.
//!
//! The default, [`GridKMeans`], gets the same answer as plain Lloyd K-means on every point, at
//! a fraction of the cost, in three stages:
//!
//! 1. **Coreset**: 2-D points are snapped to a fine grid over their bounding box (512 cells
//!    along the longer side); each non-empty cell becomes one point at the mean of its points,
//!    weighted by their count. Snapping moves a point by at most one cell diagonal, and the cell
//!    size is checked against the data's spread (the cells' quantisation variance, `cell²/6`
//!    per point, must be below 1e-4 of the points' variance, else the raw points are used).
//! 2. **Runs**, `n_runs` times with fixed-seed streams: seeding ([`Seeding`]: greedy weighted
//!    k-means++ on the coreset by default, or linfa-clustering's k-means++ on a uniform sample),
//!    then weighted Lloyd iterations on the coreset until converged. These are our own code,
//!    because linfa 0.8's Lloyd step ignores sample weights. The lowest coreset inertia wins.
//! 3. **Polish**: Lloyd iterations on the raw points until the centroids stop moving, so the
//!    result is a fixed point of plain K-means on the raw data; then one assignment pass gives
//!    labels, cluster sizes and the inertia *of the raw points* (never of the coreset).
//!
//! Every pass is parallel over fixed-size chunks whose partial sums are added in chunk order,
//! so results are bit-identical whatever the number of threads.
//!
//! Files follow a fit: [`WeightedPoints`] in (`points`) → [`GridKMeans`] / [`Seeding`]
//! parameters (`hyperparams`) → `coreset` (stage 1) → `init` (seeding, stage 2) → `algorithm`
//! (Lloyd passes, the three stages put together) → [`Clustering`] out. [`LinfaKMeans`]
//! (`reference`) is the plain linfa run the default is checked against; [`silhouette_sampled`]
//! scores a clustering.

mod algorithm;
mod coreset;
mod errors;
mod hyperparams;
mod init;
mod points;
mod reference;
mod silhouette;
#[cfg(test)]
mod tests;

pub use errors::ClusterError;
pub use hyperparams::{GridKMeans, Seeding};
pub use points::WeightedPoints;
pub use reference::LinfaKMeans;
pub use silhouette::silhouette_sampled;

/// Points processed per parallel task. Fixed (not derived from the thread count) so that the
/// order of floating-point sums, and hence the result, never depends on the machine.
const CHUNK: usize = 16_384;

/// A fitted clustering of the points given to [`Clusterer::fit`].
#[derive(Debug, Clone, PartialEq)]
pub struct Clustering {
    pub k: usize,
    pub dim: usize,
    /// `k × dim`, row-major.
    pub centroids: Vec<f64>,
    /// Cluster of each input point.
    pub labels: Vec<u32>,
    /// Total weight (point count when unweighted) of each cluster.
    pub sizes: Vec<f64>,
    /// Weighted sum of squared distances of the input points to their centroid.
    pub inertia: f64,
    /// Lloyd iterations run (coreset + raw).
    pub iterations: usize,
    /// Points the coreset iterations ran on (= input length when no coreset was used).
    pub coreset_len: usize,
}

impl Clustering {
    pub fn centroid(&self, j: usize) -> &[f64] {
        &self.centroids[j * self.dim..(j + 1) * self.dim]
    }
}

/// A K-means algorithm (linfa style: parameters in the value, data in `fit`).
pub trait Clusterer {
    /// Clusters `points` into `k` clusters; the same points, `k` and `seed` give the same result.
    fn fit(&self, points: &WeightedPoints, k: usize, seed: u64)
        -> Result<Clustering, ClusterError>;
}

fn check_k(points: &WeightedPoints, k: usize) -> Result<(), ClusterError> {
    if k == 0 {
        return Err(ClusterError::ZeroK);
    }
    if points.len() < k {
        return Err(ClusterError::TooFewPoints {
            points: points.len(),
            k,
        });
    }
    Ok(())
}

/// Deterministic per-run seed derivation (SplitMix64 step), so run r of seed s never collides
/// with run 0 of seed s + r.
fn derive_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
