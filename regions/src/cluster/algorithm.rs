//! The default clusterer's fit: seeding runs and weighted Lloyd on the coreset, then Lloyd polish
//! and the final assignment on the raw points. Every pass is parallel over fixed [`CHUNK`]s
//! summed in chunk order.

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256Plus;
use rayon::prelude::*;

use super::coreset::grid_coreset;
use super::init::greedy_kmeans_pp;
use super::points::mean_variance;
use super::{
    check_k, derive_seed, ClusterError, Clusterer, Clustering, GridKMeans, Seeding, WeightedPoints,
    CHUNK,
};

impl Clusterer for GridKMeans {
    fn fit(
        &self,
        points: &WeightedPoints,
        k: usize,
        seed: u64,
    ) -> Result<Clustering, ClusterError> {
        check_k(points, k)?;
        let var = mean_variance(points);
        let shift_tol = self.tol * var;
        let coreset = if points.dim == 2 && points.len() >= self.coreset_min {
            grid_coreset(points, self.grid, var)
        } else {
            None
        };
        // Each run: its own sample and k-means++ seeding, then Lloyd to convergence on the
        // coreset (or the raw points when there is none); the lowest inertia wins.
        let stage = coreset.as_ref().unwrap_or(points);
        let mut iterations = 0;
        let mut best: Option<(f64, Vec<f64>)> = None;
        for run in 0..self.n_runs.max(1) {
            let run_seed = derive_seed(seed, 16 + run as u64);
            let mut centroids = match self.seeding {
                Seeding::GreedyPlusPlus => {
                    let mut rng = Xoshiro256Plus::seed_from_u64(run_seed);
                    greedy_kmeans_pp(stage, k, &mut rng)
                }
                Seeding::LinfaSample => self.seed_centroids(points, k, run_seed, var)?,
            };
            iterations += lloyd(stage, &mut centroids, k, self.max_iter, shift_tol);
            let inertia = assign(stage, &centroids, k, None).inertia;
            // Strictly lower wins, so ties keep the earlier run: deterministic.
            if best.as_ref().is_none_or(|(b, _)| inertia < *b) {
                best = Some((inertia, centroids));
            }
        }
        let (_, mut centroids) = best.expect("at least one run");
        if coreset.is_some() {
            iterations += lloyd(points, &mut centroids, k, self.max_iter, shift_tol);
        }
        Ok(finish(points, centroids, k, iterations, stage.len()))
    }
}

/// Accumulated sums of one chunk of an assignment pass.
struct Partial {
    sums: Vec<f64>,
    weights: Vec<f64>,
    inertia: f64,
    /// Point farthest from its centroid (distance², index): the re-seed for an empty cluster.
    far: (f64, usize),
}

/// One assignment pass: nearest centroid of every point, per-cluster weighted sums, inertia.
/// Writes labels when given a buffer.
fn assign(
    points: &WeightedPoints,
    centroids: &[f64],
    k: usize,
    labels: Option<&mut [u32]>,
) -> Partial {
    let dim = points.dim;
    let chunk_pass = |c: usize, out: Option<&mut [u32]>| -> Partial {
        let start = c * CHUNK;
        let end = (start + CHUNK).min(points.len());
        let mut p = Partial {
            sums: vec![0.0; k * dim],
            weights: vec![0.0; k],
            inertia: 0.0,
            far: (-1.0, 0),
        };
        let mut out = out;
        for i in start..end {
            let x = points.point(i);
            let (mut best, mut best_d) = (0usize, f64::INFINITY);
            if dim == 2 {
                // The common case, written out so the compiler keeps it in registers.
                for j in 0..k {
                    let dx = x[0] - centroids[2 * j];
                    let dy = x[1] - centroids[2 * j + 1];
                    let d = dx * dx + dy * dy;
                    if d < best_d {
                        best_d = d;
                        best = j;
                    }
                }
            } else {
                for j in 0..k {
                    let c = &centroids[j * dim..(j + 1) * dim];
                    let d: f64 = x.iter().zip(c).map(|(a, b)| (a - b) * (a - b)).sum();
                    if d < best_d {
                        best_d = d;
                        best = j;
                    }
                }
            }
            let w = points.weight(i);
            p.weights[best] += w;
            for (s, v) in p.sums[best * dim..(best + 1) * dim].iter_mut().zip(x) {
                *s += w * v;
            }
            p.inertia += w * best_d;
            if w > 0.0 && best_d > p.far.0 {
                p.far = (best_d, i);
            }
            if let Some(out) = out.as_deref_mut() {
                out[i - start] = best as u32;
            }
        }
        p
    };
    let n_chunks = points.len().div_ceil(CHUNK);
    let partials: Vec<Partial> = match labels {
        Some(labels) => labels
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(c, out)| chunk_pass(c, Some(out)))
            .collect(),
        None => (0..n_chunks)
            .into_par_iter()
            .map(|c| chunk_pass(c, None))
            .collect(),
    };
    // Sequential reduction in chunk order: deterministic regardless of thread count.
    let mut total = Partial {
        sums: vec![0.0; k * dim],
        weights: vec![0.0; k],
        inertia: 0.0,
        far: (-1.0, 0),
    };
    for p in partials {
        for (a, b) in total.sums.iter_mut().zip(&p.sums) {
            *a += b;
        }
        for (a, b) in total.weights.iter_mut().zip(&p.weights) {
            *a += b;
        }
        total.inertia += p.inertia;
        if p.far.0 > total.far.0 {
            total.far = p.far;
        }
    }
    total
}

/// Lloyd iterations from `centroids` until the shift criterion or `max_iter`. Returns the
/// iterations run. An empty cluster is moved onto the point farthest from its centroid.
fn lloyd(
    points: &WeightedPoints,
    centroids: &mut [f64],
    k: usize,
    max_iter: usize,
    shift_tol: f64,
) -> usize {
    let dim = points.dim;
    for iter in 1..=max_iter {
        let total = assign(points, centroids, k, None);
        let mut shift = 0.0;
        for j in 0..k {
            let new: Vec<f64> = if total.weights[j] > 0.0 {
                total.sums[j * dim..(j + 1) * dim]
                    .iter()
                    .map(|s| s / total.weights[j])
                    .collect()
            } else {
                points.point(total.far.1).to_vec()
            };
            for (c, v) in centroids[j * dim..(j + 1) * dim].iter_mut().zip(&new) {
                shift += (*c - v) * (*c - v);
                *c = *v;
            }
        }
        if shift <= shift_tol {
            return iter;
        }
    }
    max_iter
}

/// Final pass: labels, sizes and inertia for `centroids`.
pub(super) fn finish(
    points: &WeightedPoints,
    centroids: Vec<f64>,
    k: usize,
    iterations: usize,
    coreset_len: usize,
) -> Clustering {
    let mut labels = vec![0u32; points.len()];
    let total = assign(points, &centroids, k, Some(&mut labels));
    Clustering {
        k,
        dim: points.dim,
        centroids,
        labels,
        sizes: total.weights,
        inertia: total.inertia,
        iterations,
        coreset_len,
    }
}
