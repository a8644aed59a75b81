//! The parameters of the default clusterer, [`GridKMeans`], and its [`Seeding`] choice.

/// The default clusterer: [`Seeding`] runs and weighted Lloyd on a grid coreset, Lloyd polish and
/// inertia on the raw points (see the module docs).
///
/// ```
/// use anyd_regions::{Clusterer, GridKMeans, WeightedPoints};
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
