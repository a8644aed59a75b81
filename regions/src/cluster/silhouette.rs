//! The silhouette score of a clustering, on a sample (how `anyd regions sweep` compares K).

use rand::seq::index::sample;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256Plus;
use rayon::prelude::*;

use super::{derive_seed, WeightedPoints};

/// Mean silhouette coefficient over a fixed-seed sample of at most `sample_size` points
/// (distances only among the sampled points, like scikit-learn's `silhouette_score` with
/// `sample_size`). `None` when fewer than two clusters are present in the sample.
///
/// ```
/// use anyd_regions::{silhouette_sampled, WeightedPoints};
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
