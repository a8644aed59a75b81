//! [`LinfaKMeans`]: plain linfa-clustering K-means, the reference the default is checked against.

use linfa::prelude::*;
use linfa_clustering::KMeans;
use ndarray::ArrayView2;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256Plus;

use super::algorithm::finish;
use super::{check_k, ClusterError, Clusterer, Clustering, WeightedPoints};

/// Plain linfa-clustering `KMeans::fit` on all points (k-means++, `n_runs`): the reference the
/// default is checked against. Ignores weights, as linfa 0.8's Lloyd step does.
///
/// ```
/// use anyd_regions::{Clusterer, LinfaKMeans, WeightedPoints};
/// let points = WeightedPoints::new(2, vec![0.0, 0.0, 0.0, 1.0, 1e4, 0.0, 1e4, 1.0]).unwrap();
/// let c = LinfaKMeans::default().fit(&points, 2, 0).unwrap();
/// assert!((c.inertia - 1.0).abs() < 1e-6); // linfa stops at a 1e-4 centroid shift
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct LinfaKMeans {
    pub n_runs: usize,
    pub max_iter: u64,
    /// Absolute centroid shift (linfa's rule), in the points' units.
    pub tolerance: f64,
}

impl Default for LinfaKMeans {
    fn default() -> Self {
        Self {
            n_runs: 4,
            max_iter: 300,
            tolerance: 1e-4,
        }
    }
}

impl Clusterer for LinfaKMeans {
    fn fit(
        &self,
        points: &WeightedPoints,
        k: usize,
        seed: u64,
    ) -> Result<Clustering, ClusterError> {
        check_k(points, k)?;
        let view = ArrayView2::from_shape((points.len(), points.dim), &points.coords)
            .expect("points shape matches its data");
        let model = KMeans::params_with_rng(k, Xoshiro256Plus::seed_from_u64(seed))
            .n_runs(self.n_runs.max(1))
            .max_n_iterations(self.max_iter)
            .tolerance(self.tolerance)
            .fit(&DatasetBase::new(view, ()))
            .map_err(|e| ClusterError::Linfa(e.to_string()))?;
        let centroids = model.centroids().iter().copied().collect();
        Ok(finish(points, centroids, k, 0, points.len()))
    }
}
