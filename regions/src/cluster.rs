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

use ndarray::ArrayView2;
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256Plus;
use rayon::prelude::*;

use linfa::prelude::*;
use linfa_clustering::{KMeans, KMeansInit};

/// Points processed per parallel task. Fixed (not derived from the thread count) so that the
/// order of floating-point sums, and hence the result, never depends on the machine.
const CHUNK: usize = 16_384;

/// Points in `dim` dimensions, row-major, with optional weights (default 1).
///
/// ```
/// use anyd_regions::cluster::WeightedPoints;
/// let p = WeightedPoints::new(2, vec![0.0, 0.0, 1.0, 1.0]).unwrap();
/// assert_eq!((p.len(), p.point(1)), (2, &[1.0, 1.0][..]));
/// assert!(WeightedPoints::new(2, vec![0.0, f64::NAN]).is_err());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct WeightedPoints {
    dim: usize,
    coords: Vec<f64>,
    weights: Option<Vec<f64>>,
}

impl WeightedPoints {
    /// Unit-weight points; `coords.len()` must be a multiple of `dim` and every value finite.
    pub fn new(dim: usize, coords: Vec<f64>) -> Result<Self, ClusterError> {
        if dim == 0 || !coords.len().is_multiple_of(dim) {
            return Err(ClusterError::BadInput(format!(
                "{} coordinates do not make whole {dim}-dimensional points",
                coords.len()
            )));
        }
        if let Some(i) = coords.iter().position(|v| !v.is_finite()) {
            return Err(ClusterError::BadInput(format!(
                "coordinate {} of point {} is {}",
                i % dim,
                i / dim,
                coords[i]
            )));
        }
        Ok(Self {
            dim,
            coords,
            weights: None,
        })
    }

    /// Sets per-point weights (finite, ≥ 0, one per point).
    pub fn with_weights(mut self, weights: Vec<f64>) -> Result<Self, ClusterError> {
        if weights.len() != self.len() {
            return Err(ClusterError::BadInput(format!(
                "{} weights for {} points",
                weights.len(),
                self.len()
            )));
        }
        if let Some(i) = weights.iter().position(|w| !(w.is_finite() && *w >= 0.0)) {
            return Err(ClusterError::BadInput(format!(
                "weight of point {i} is {}",
                weights[i]
            )));
        }
        self.weights = Some(weights);
        Ok(self)
    }

    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn len(&self) -> usize {
        self.coords.len() / self.dim
    }
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
    pub fn point(&self, i: usize) -> &[f64] {
        &self.coords[i * self.dim..(i + 1) * self.dim]
    }
    pub fn weight(&self, i: usize) -> f64 {
        self.weights.as_ref().map_or(1.0, |w| w[i])
    }
    /// All coordinates, row-major.
    pub fn coords(&self) -> &[f64] {
        &self.coords
    }
    pub fn weights(&self) -> Option<&[f64]> {
        self.weights.as_deref()
    }
}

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

/// Why clustering failed.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error("K must be at least 1, got 0")]
    ZeroK,
    #[error("{points} points are fewer than K = {k}")]
    TooFewPoints { points: usize, k: usize },
    #[error("invalid points: {0}")]
    BadInput(String),
    #[error("linfa k-means: {0}")]
    Linfa(String),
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

/// The default clusterer: linfa k-means++ seeding on a sample, weighted Lloyd on a grid
/// coreset, Lloyd polish and inertia on the raw points (see the module docs).
///
/// ```
/// use anyd_regions::cluster::{Clusterer, GridKMeans, WeightedPoints};
/// // Two blobs 1 km apart.
/// let mut xy = Vec::new();
/// for i in 0..200 {
///     let j = (i % 10) as f64;
///     xy.extend([j, (i / 10) as f64]);
///     xy.extend([1000.0 + j, (i / 10) as f64]);
/// }
/// let points = WeightedPoints::new(2, xy).unwrap();
/// let c = GridKMeans::default().fit(&points, 2, 0).unwrap();
/// assert_eq!(c.sizes, [200.0, 200.0]);
/// assert!((c.centroid(0)[0] - c.centroid(1)[0]).abs() > 990.0);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct GridKMeans {
    /// How each run picks its initial centres.
    pub seeding: Seeding,
    /// Seeding runs (k-means++ + Lloyd on the sample); the lowest inertia wins.
    pub n_runs: usize,
    /// Size of the seeding sample ([`Seeding::LinfaSample`]).
    pub sample: usize,
    /// Grid cells along the longer side of the bounding box.
    pub grid: usize,
    /// Coreset is only built for at least this many points (below it, raw points are cheap).
    pub coreset_min: usize,
    /// Maximum Lloyd iterations of each seeding run ([`Seeding::LinfaSample`]). The seeding only has to find the
    /// right basin; the coreset and raw stages converge it.
    pub seed_max_iter: usize,
    /// Maximum Lloyd iterations per stage.
    pub max_iter: usize,
    /// Convergence: stop when the squared centroid shift, summed over clusters, is below
    /// `tol ×` the mean per-dimension variance of the points (scikit-learn's rule).
    pub tol: f64,
}

impl Default for GridKMeans {
    fn default() -> Self {
        Self {
            seeding: Seeding::GreedyPlusPlus,
            n_runs: 4,
            sample: 10_000,
            grid: 512,
            coreset_min: 100_000,
            seed_max_iter: 20,
            max_iter: 300,
            tol: 1e-4,
        }
    }
}

/// Initial centres of one [`GridKMeans`] run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Seeding {
    /// Greedy weighted k-means++ on the coreset (scikit-learn's default initialisation, with
    /// `2 + ln k` candidates per centre). Weighted, so the coreset's counts are honoured.
    #[default]
    GreedyPlusPlus,
    /// linfa-clustering's k-means++ and up to `seed_max_iter` Lloyd steps on a uniform sample of
    /// `sample` points. Plain k-means++ lands in worse local minima more often (one candidate
    /// per centre), and linfa's per-point overhead makes it the slower choice.
    LinfaSample,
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

/// Mean over dimensions of the weighted per-dimension variance.
fn mean_variance(points: &WeightedPoints) -> f64 {
    let dim = points.dim;
    let mut total_w = 0.0;
    let mut mean = vec![0.0; dim];
    for i in 0..points.len() {
        let w = points.weight(i);
        total_w += w;
        for (m, v) in mean.iter_mut().zip(points.point(i)) {
            *m += w * v;
        }
    }
    if total_w <= 0.0 {
        return 0.0;
    }
    mean.iter_mut().for_each(|m| *m /= total_w);
    let mut var = 0.0;
    for i in 0..points.len() {
        let w = points.weight(i);
        for (m, v) in mean.iter().zip(points.point(i)) {
            var += w * (v - m) * (v - m);
        }
    }
    var / total_w / dim as f64
}

/// Snaps 2-D points to a grid of `grid` cells along the longer side of their bounding box and
/// returns one weighted point per non-empty cell (at the mean of its points), in cell order.
/// `None` when the cells would be too coarse for the data's spread (see the module docs).
fn grid_coreset(points: &WeightedPoints, grid: usize, var_per_dim: f64) -> Option<WeightedPoints> {
    debug_assert_eq!(points.dim, 2);
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for p in points.coords.chunks_exact(2) {
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    let cell = (x1 - x0).max(y1 - y0) / grid as f64;
    // Quantisation variance of a point in a square cell is cell²/6 (cell²/12 per axis); the
    // points' variance is 2·var_per_dim.
    if cell <= 0.0 || cell * cell / 6.0 > 1e-4 * 2.0 * var_per_dim {
        return None;
    }
    let gx = ((x1 - x0) / cell) as usize + 1;
    let gy = ((y1 - y0) / cell) as usize + 1;
    let mut cells = vec![[0.0f64; 3]; gx * gy];
    for i in 0..points.len() {
        let p = points.point(i);
        let cx = (((p[0] - x0) / cell) as usize).min(gx - 1);
        let cy = (((p[1] - y0) / cell) as usize).min(gy - 1);
        let w = points.weight(i);
        let c = &mut cells[cy * gx + cx];
        c[0] += w;
        c[1] += w * p[0];
        c[2] += w * p[1];
    }
    let mut coords = Vec::new();
    let mut weights = Vec::new();
    for c in cells.iter().filter(|c| c[0] > 0.0) {
        coords.extend([c[1] / c[0], c[2] / c[0]]);
        weights.push(c[0]);
    }
    Some(WeightedPoints {
        dim: 2,
        coords,
        weights: Some(weights),
    })
}

/// Deterministic per-run seed derivation (SplitMix64 step), so run r of seed s never collides
/// with run 0 of seed s + r.
fn derive_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Final pass: labels, sizes and inertia for `centroids`.
fn finish(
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

/// Greedy weighted k-means++ (Arthur & Vassilvitskii, with scikit-learn's `2 + ln k` local
/// trials per centre): each new centre is the best of a few candidates drawn with probability
/// ∝ weight × squared distance to the nearest chosen centre.
fn greedy_kmeans_pp(points: &WeightedPoints, k: usize, rng: &mut Xoshiro256Plus) -> Vec<f64> {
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
    fn seed_centroids(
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

/// Plain linfa-clustering `KMeans::fit` on all points (k-means++, `n_runs`): the reference the
/// default is checked against. Ignores weights, as linfa 0.8's Lloyd step does.
///
/// ```
/// use anyd_regions::cluster::{Clusterer, LinfaKMeans, WeightedPoints};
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

/// Mean silhouette coefficient over a fixed-seed sample of at most `sample_size` points
/// (distances only among the sampled points, like scikit-learn's `silhouette_score` with
/// `sample_size`). `None` when fewer than two clusters are present in the sample.
///
/// ```
/// use anyd_regions::cluster::{silhouette_sampled, WeightedPoints};
/// let points = WeightedPoints::new(1, vec![0.0, 1.0, 100.0, 101.0]).unwrap();
/// let s = silhouette_sampled(&points, &[0, 0, 1, 1], 2000, 0).unwrap();
/// assert!(s > 0.98);
/// ```
pub fn silhouette_sampled(
    points: &WeightedPoints,
    labels: &[u32],
    sample_size: usize,
    seed: u64,
) -> Option<f64> {
    let n = points.len();
    let mut rng = Xoshiro256Plus::seed_from_u64(derive_seed(seed, 3));
    let mut rows = if n > sample_size {
        sample(&mut rng, n, sample_size).into_vec()
    } else {
        (0..n).collect()
    };
    rows.sort_unstable();
    let k = labels.iter().copied().max()? as usize + 1;
    let mut present = vec![0usize; k];
    for &r in &rows {
        present[labels[r] as usize] += 1;
    }
    if present.iter().filter(|&&c| c > 0).count() < 2 {
        return None;
    }
    let scores: Vec<f64> = rows
        .par_iter()
        .map(|&i| {
            let mut sums = vec![0.0; k];
            for &j in &rows {
                if i != j {
                    let d: f64 = points
                        .point(i)
                        .iter()
                        .zip(points.point(j))
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum();
                    sums[labels[j] as usize] += d.sqrt();
                }
            }
            let own = labels[i] as usize;
            if present[own] <= 1 {
                return 0.0; // scikit-learn's convention for singleton clusters
            }
            let a = sums[own] / (present[own] - 1) as f64;
            let b = (0..k)
                .filter(|&c| c != own && present[c] > 0)
                .map(|c| sums[c] / present[c] as f64)
                .fold(f64::INFINITY, f64::min);
            if a.max(b) > 0.0 {
                (b - a) / a.max(b)
            } else {
                0.0
            }
        })
        .collect();
    Some(scores.iter().sum::<f64>() / scores.len() as f64)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::Rng;
    use rand_distr_free::normal;

    /// Box–Muller without an extra crate.
    mod rand_distr_free {
        use rand::Rng;
        pub fn normal(rng: &mut impl Rng) -> f64 {
            let u: f64 = rng.gen_range(f64::EPSILON..1.0);
            let v: f64 = rng.gen();
            (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
        }
    }

    /// A city-like mixture: `blobs` Gaussian hot spots (σ 300–2000 m) in a 40 km square.
    pub fn mixture(n: usize, blobs: usize, seed: u64) -> WeightedPoints {
        let mut rng = Xoshiro256Plus::seed_from_u64(seed);
        let centres: Vec<(f64, f64, f64)> = (0..blobs)
            .map(|_| {
                (
                    rng.gen_range(-20_000.0..20_000.0),
                    rng.gen_range(-20_000.0..20_000.0),
                    rng.gen_range(300.0..2000.0),
                )
            })
            .collect();
        let mut xy = Vec::with_capacity(2 * n);
        for _ in 0..n {
            let (cx, cy, s) = centres[rng.gen_range(0..blobs)];
            xy.push(cx + s * normal(&mut rng));
            xy.push(cy + s * normal(&mut rng));
        }
        WeightedPoints::new(2, xy).unwrap()
    }

    /// The default with smaller thresholds, so that tests exercise every stage on few points
    /// (unoptimised test builds are slow).
    fn small() -> GridKMeans {
        GridKMeans {
            sample: 4_000,
            coreset_min: 10_000,
            grid: 256,
            ..GridKMeans::default()
        }
    }

    #[test]
    fn grid_kmeans_matches_plain_linfa_inertia() {
        let points = mixture(40_000, 14, 7);
        let ours = small().fit(&points, 10, 0).unwrap();
        assert!(
            ours.coreset_len < points.len() / 2,
            "coreset used: {}",
            ours.coreset_len
        );
        let reference = LinfaKMeans::default().fit(&points, 10, 0).unwrap();
        let rel = (ours.inertia - reference.inertia) / reference.inertia;
        assert!(
            rel < 0.005,
            "ours {} vs linfa {} ({rel})",
            ours.inertia,
            reference.inertia
        );
        assert_eq!(ours.sizes.iter().sum::<f64>(), 40_000.0);
        // The linfa-seeded variant runs the same stages to a valid clustering.
        let linfa_seeded = GridKMeans {
            seeding: Seeding::LinfaSample,
            ..small()
        }
        .fit(&points, 10, 0)
        .unwrap();
        assert_eq!(linfa_seeded.sizes.iter().sum::<f64>(), 40_000.0);
        assert!(linfa_seeded.inertia >= reference.inertia * 0.99);
        assert_eq!(ours.labels.len(), 40_000);
    }

    #[test]
    fn same_result_with_one_thread_and_many() {
        let points = mixture(40_000, 8, 3);
        let many = small().fit(&points, 5, 11).unwrap();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| small().fit(&points, 5, 11).unwrap());
        assert_eq!(many, one);
        let other_seed = small().fit(&points, 5, 12).unwrap();
        assert_eq!(other_seed.labels.len(), many.labels.len());
    }

    #[test]
    fn weights_are_honoured() {
        // Two points; weight 3 on the first pulls the single centroid to 1/4 of the way.
        let points = WeightedPoints::new(1, vec![0.0, 4.0])
            .unwrap()
            .with_weights(vec![3.0, 1.0])
            .unwrap();
        let c = GridKMeans::default().fit(&points, 1, 0).unwrap();
        assert!((c.centroids[0] - 1.0).abs() < 1e-12, "{:?}", c.centroids);
        assert!((c.inertia - (3.0 * 1.0 + 9.0)).abs() < 1e-9);
    }

    #[test]
    fn fewer_distinct_points_than_k_still_terminates() {
        // Five copies of two places, K = 3: one cluster must stay empty or duplicate.
        let xy = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0, 5.0].to_vec();
        let points = WeightedPoints::new(2, xy).unwrap();
        let c = GridKMeans::default().fit(&points, 3, 0).unwrap();
        assert_eq!(c.inertia, 0.0);
        assert_eq!(c.sizes.iter().sum::<f64>(), 5.0);
    }

    #[test]
    fn bad_k_and_bad_points() {
        let points = WeightedPoints::new(2, vec![0.0, 0.0, 1.0, 1.0]).unwrap();
        assert!(matches!(
            GridKMeans::default().fit(&points, 0, 0),
            Err(ClusterError::ZeroK)
        ));
        let err = GridKMeans::default().fit(&points, 3, 0).unwrap_err();
        assert_eq!(err.to_string(), "2 points are fewer than K = 3");
        assert!(WeightedPoints::new(2, vec![0.0, f64::INFINITY]).is_err());
        assert!(WeightedPoints::new(2, vec![0.0]).is_err());
        assert!(points.clone().with_weights(vec![1.0]).is_err());
        assert!(points.with_weights(vec![1.0, -1.0]).is_err());
    }

    #[test]
    fn silhouette_is_higher_for_the_right_k() {
        let points = mixture(5_000, 3, 5);
        let s = |k| {
            let c = small().fit(&points, k, 0).unwrap();
            silhouette_sampled(&points, &c.labels, 500, 0).unwrap()
        };
        let (s3, s8) = (s(3), s(8));
        assert!(s3 > s8, "silhouette k=3 {s3} <= k=8 {s8}");
        let one = vec![0u32; points.len()];
        assert_eq!(silhouette_sampled(&points, &one, 1000, 0), None);
    }
}
