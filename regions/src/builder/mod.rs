//! Map builders: how a city's trace points become its regions (`anyd regions build --builder`).
//!
//! Every builder ends in the same map: regions are Voronoi cells of their centroids in the city's
//! projection (the lookup's nearest centroid), so builders differ only in where they put the
//! centroids, how many there are and (`speed-classes`) which of them make one region.
//!
//! - [`Builder::KMeans`]: K-means on the points' features (`--features`, position by default)
//!   with one K for every city: the paper's map with K = 3.
//! - [`Builder::KMeansSweep`]: the same K-means with K per city chosen by `anyd regions sweep`'s
//!   criterion, the highest sampled silhouette among the candidate Ks ([`best_k`]).
//! - [`Builder::SpeedCells`]: regions that follow how people drive there: cells of the city
//!   classed by the speeds driven through them, smoothed, joined into connected areas, each area
//!   drawn with as many centroids as its shape needs ([`SpeedCells`], `speed_cells.rs`).
//! - [`Builder::SpeedClasses`]: the same areas joined by speed class, one region per class: a
//!   region of several centroids (`Region::sites`), the union of their Voronoi cells.
//! - [`Builder::AreaClasses`]: the same areas, classed by each whole area's speeds rather than
//!   by its cells' ([`ClassBy::Areas`]), then joined by class as `speed-classes` does.
//! - [`Builder::SpeedLikelihood`]: the cells classed again by how likely their speeds are under
//!   each class's speed distribution, with their neighbours' votes ([`ClassBy::Likelihood`]),
//!   then joined into areas and by class as `speed-classes` does.

mod speed_cells;
mod sweep_k;

pub(crate) use speed_cells::{speed_cell_regions, speed_class_regions, ClassRegions};
pub use speed_cells::{ClassBy, SpeedCells};
pub(crate) use sweep_k::choose_k;
pub use sweep_k::{best_k, ChosenK, KScores};

/// How `anyd regions build` makes a city's regions (see the module docs).
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Builder {
    /// K-means on the features with K = `BuildOptions::k` in every city.
    #[default]
    KMeans,
    /// K-means on the features with K per city chosen from `ks` by the highest silhouette on a
    /// fixed-seed sample of `silhouette_sample` points (`anyd regions sweep`'s criterion).
    KMeansSweep {
        ks: Vec<usize>,
        silhouette_sample: usize,
    },
    /// Speed-profile cells, smoothed and joined into areas (see [`SpeedCells`]).
    SpeedCells(SpeedCells),
    /// The speed-cells areas joined by speed class: one region per class and city, drawn with
    /// every centroid of its areas.
    SpeedClasses(SpeedCells),
    /// The speed-cells areas classed by their own profiles ([`ClassBy::Areas`]) and joined by
    /// class: one region per class and city.
    AreaClasses(SpeedCells),
    /// The speed-cells cells classed again by the likelihood of their speeds under each class's
    /// distribution ([`ClassBy::Likelihood`]), joined into areas and by class: one region per
    /// class and city.
    SpeedLikelihood(SpeedCells),
}

impl Builder {
    /// The name `--builder` takes.
    ///
    /// ```
    /// use anyd_regions::{Builder, SpeedCells};
    /// assert_eq!(Builder::default().name(), "kmeans");
    /// assert_eq!(Builder::SpeedCells(SpeedCells::default()).name(), "speed-cells");
    /// assert_eq!(Builder::SpeedClasses(SpeedCells::default()).name(), "speed-classes");
    /// assert_eq!(Builder::AreaClasses(SpeedCells::default()).name(), "area-classes");
    /// assert_eq!(Builder::SpeedLikelihood(SpeedCells::default()).name(), "speed-likelihood");
    /// ```
    pub fn name(&self) -> &'static str {
        match self {
            Builder::KMeans => "kmeans",
            Builder::KMeansSweep { .. } => "kmeans-sweep",
            Builder::SpeedCells(_) => "speed-cells",
            Builder::SpeedClasses(_) => "speed-classes",
            Builder::AreaClasses(_) => "area-classes",
            Builder::SpeedLikelihood(_) => "speed-likelihood",
        }
    }

    /// How a builder that joins speed-cells areas by class classes them; `None` for the others.
    ///
    /// ```
    /// use anyd_regions::{Builder, ClassBy, SpeedCells};
    /// assert_eq!(Builder::AreaClasses(SpeedCells::default()).class_by(), Some(ClassBy::Areas));
    /// assert_eq!(Builder::SpeedCells(SpeedCells::default()).class_by(), None);
    /// ```
    pub fn class_by(&self) -> Option<ClassBy> {
        match self {
            Builder::SpeedClasses(_) => Some(ClassBy::Cells),
            Builder::AreaClasses(_) => Some(ClassBy::Areas),
            Builder::SpeedLikelihood(_) => Some(ClassBy::Likelihood),
            _ => None,
        }
    }
}
