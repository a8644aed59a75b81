//! Stage 2's initial centres: greedy weighted k-means++
//! ([`Seeding::GreedyPlusPlus`](super::Seeding::GreedyPlusPlus)) or linfa-clustering's k-means++
//! on a sample ([`Seeding::LinfaSample`](super::Seeding::LinfaSample)).

use linfa::prelude::*;
use linfa_clustering::{KMeans, KMeansInit};
use ndarray::ArrayView2;
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256Plus;
use rayon::prelude::*;

use super::{derive_seed, ClusterError, GridKMeans, WeightedPoints, CHUNK};

/// Greedy weighted k-means++ (Arthur & Vassilvitskii, with scikit-learn's `2 + ln k` local
/// trials per centre): each new centre is the best of a few candidates drawn with probability
/// ∝ weight × squared distance to the nearest chosen centre.
pub(super) fn greedy_kmeans_pp(
    points: &WeightedPoints,
    k: usize,
    rng: &mut Xoshiro256Plus,
) -> Vec<f64> {
    use rand::Rng;
    let (n, dim) = (points.len(), points.dim);
    let dist2 = |i: usize, c: &[f64]| -> f64 {
        points
            .point(i)
            .iter()
            .zip(c)
            .map(|(a, b)| (a - b) * (a - b))
            .sum()
    };
    // Index whose cumulative mass first exceeds `target` (linear scan: k·trials scans per run).
    let draw = |mass: &[f64], total: f64, rng: &mut Xoshiro256Plus| -> usize {
        let target = rng.gen::<f64>() * total;
        let mut acc = 0.0;
        for (i, m) in mass.iter().enumerate() {
            acc += m;
            if acc > target {
                return i;
            }
        }
        n - 1
    };
    let trials = 2 + (k as f64).ln() as usize;
    let weights: Vec<f64> = (0..n).map(|i| points.weight(i)).collect();
    let total_w: f64 = weights.iter().sum();
    let first = draw(&weights, total_w, rng);
    let mut centroids = points.point(first).to_vec();
    let mut closest: Vec<f64> = (0..n).map(|i| dist2(i, points.point(first))).collect();
    let mut mass: Vec<f64> = (0..n).map(|i| weights[i] * closest[i]).collect();
    for _ in 1..k {
        let pot: f64 = mass.iter().sum();
        if pot <= 0.0 {
            // Every point sits on a centre: any point will do for the rest.
            centroids.extend_from_slice(points.point(0));
            continue;
        }
        let mut best: Option<(f64, usize)> = None;
        for _ in 0..trials {
            let cand = draw(&mass, pot, rng);
            let c = points.point(cand);
            // Potential if `cand` were chosen, summed per chunk in chunk order (deterministic).
            let new_pot: f64 = closest
                .par_chunks(CHUNK)
                .enumerate()
                .map(|(ci, chunk)| {
                    let mut sum = 0.0;
                    for (j, &d) in chunk.iter().enumerate() {
                        let i = ci * CHUNK + j;
                        sum += weights[i] * d.min(dist2(i, c));
                    }
                    sum
                })
                .collect::<Vec<f64>>()
                .iter()
                .sum();
            if best.as_ref().is_none_or(|(b, _)| new_pot < *b) {
                best = Some((new_pot, cand));
            }
        }
        let (_, cand) = best.expect("at least one trial");
        let c = points.point(cand);
        closest
            .par_iter_mut()
            .zip(mass.par_iter_mut())
            .enumerate()
            .for_each(|(i, (d, m))| {
                *d = d.min(dist2(i, c));
                *m = weights[i] * *d;
            });
        centroids.extend_from_slice(c);
    }
    debug_assert_eq!(centroids.len(), k * dim);
    centroids
}

impl GridKMeans {
    /// linfa k-means++ with `n_runs` on a fixed-seed sample of the points.
    pub(super) fn seed_centroids(
        &self,
        points: &WeightedPoints,
        k: usize,
        seed: u64,
        var_per_dim: f64,
    ) -> Result<Vec<f64>, ClusterError> {
        let dim = points.dim;
        let mut rng = Xoshiro256Plus::seed_from_u64(derive_seed(seed, 1));
        let n = points.len();
        let mut rows: Vec<usize> = if points.weights.is_none() && n > self.sample {
            let mut idx = sample(&mut rng, n, self.sample).into_vec();
            idx.sort_unstable();
            idx
        } else if let Some(w) = points.weights.as_ref().filter(|_| n > self.sample) {
            // Weighted points: sample by weight (with replacement) to keep the density.
            use rand::distributions::{Distribution, WeightedIndex};
            let dist = WeightedIndex::new(w).map_err(|e| ClusterError::BadInput(e.to_string()))?;
            (0..self.sample).map(|_| dist.sample(&mut rng)).collect()
        } else {
            (0..n).collect()
        };
        if rows.len() < k {
            rows = (0..n).collect();
        }
        let mut data = Vec::with_capacity(rows.len() * dim);
        for &r in &rows {
            data.extend_from_slice(points.point(r));
        }
        let view = ArrayView2::from_shape((rows.len(), dim), &data)
            .expect("sample shape matches its data");
        let dataset = DatasetBase::new(view, ());
        let model = KMeans::params_with_rng(k, Xoshiro256Plus::seed_from_u64(derive_seed(seed, 2)))
            .init_method(KMeansInit::KMeansPlusPlus)
            .n_runs(1)
            .max_n_iterations(self.seed_max_iter.max(1) as u64)
            // linfa's tolerance is an absolute centroid shift; scale it to the data.
            .tolerance(1e-3 * var_per_dim.sqrt().max(1e-12))
            .fit(&dataset)
            .map_err(|e| ClusterError::Linfa(e.to_string()))?;
        Ok(model.centroids().iter().copied().collect())
    }
}
