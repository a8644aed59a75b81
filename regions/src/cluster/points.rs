//! [`WeightedPoints`]: the validated input of every clusterer.

use super::ClusterError;

/// Points in `dim` dimensions, row-major, with optional weights (default 1).
///
/// ```
/// use anyd_regions::WeightedPoints;
/// let p = WeightedPoints::new(2, vec![0.0, 0.0, 1.0, 1.0]).unwrap();
/// assert_eq!((p.len(), p.point(1)), (2, &[1.0, 1.0][..]));
/// assert!(WeightedPoints::new(2, vec![0.0, f64::NAN]).is_err());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct WeightedPoints {
    pub(super) dim: usize,
    pub(super) coords: Vec<f64>,
    pub(super) weights: Option<Vec<f64>>,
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

/// Mean over dimensions of the weighted per-dimension variance.
pub(super) fn mean_variance(points: &WeightedPoints) -> f64 {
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
