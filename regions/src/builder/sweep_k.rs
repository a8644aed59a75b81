//! K per city by `anyd regions sweep`'s criterion: the highest sampled silhouette.
//!
//! The silhouette compares each point's mean distance to its own cluster with that to the next
//! nearest one: it rewards clusters that are compact and apart in the features clustered (for
//! positions: where the traces are dense), and knows nothing of driving. K = 1 has none and is
//! never chosen.

use crate::cluster::{silhouette_sampled, ClusterError, Clusterer, GridKMeans, WeightedPoints};

/// Each candidate K with its silhouette (`None`: K = 1, or one cluster in the sample).
pub type KScores = Vec<(usize, Option<f64>)>;

/// The K `--builder kmeans-sweep` chose for a city, and every candidate's silhouette.
#[derive(Debug, Clone, PartialEq)]
pub struct ChosenK {
    pub city: String,
    pub k: usize,
    pub scores: KScores,
}

/// The K with the highest silhouette among `(k, silhouette)` pairs; ties go to the smaller K, and
/// pairs without a silhouette (K = 1, or one cluster in the sample) are skipped. `None` when no
/// pair has one.
///
/// ```
/// use anyd_regions::best_k;
/// assert_eq!(best_k(&[(1, None), (3, Some(0.41)), (5, Some(0.47)), (10, Some(0.47))]), Some(5));
/// assert_eq!(best_k(&[(1, None)]), None);
/// ```
pub fn best_k(scores: &[(usize, Option<f64>)]) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for &(k, s) in scores {
        let Some(s) = s else { continue };
        let better = match best {
            None => true,
            Some((bk, bs)) => s > bs || (s == bs && k < bk),
        };
        if better {
            best = Some((k, s));
        }
    }
    best.map(|(k, _)| k)
}

/// Fits K-means for every candidate K that the points can hold and returns the chosen K with
/// every candidate's silhouette (in the order given). A city with fewer points than any
/// candidate gets its point count.
pub(crate) fn choose_k(
    features: &WeightedPoints,
    ks: &[usize],
    clusterer: &GridKMeans,
    seed: u64,
    silhouette_sample: usize,
) -> Result<(usize, KScores), ClusterError> {
    let mut scores = Vec::with_capacity(ks.len());
    for &k in ks.iter().filter(|&&k| k >= 1 && k <= features.len()) {
        let fit = clusterer.fit(features, k, seed)?;
        scores.push((
            k,
            silhouette_sampled(features, &fit.labels, silhouette_sample, seed),
        ));
    }
    let smallest = ks.iter().copied().min().unwrap_or(1).min(features.len());
    Ok((best_k(&scores).unwrap_or(smallest.max(1)), scores))
}
