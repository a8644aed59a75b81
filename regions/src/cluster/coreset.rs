//! Stage 1: the grid coreset, one weighted point per non-empty cell.

use super::WeightedPoints;

/// Snaps 2-D points to a grid of `grid` cells along the longer side of their bounding box and
/// returns one weighted point per non-empty cell (at the mean of its points), in cell order.
/// `None` when the cells would be too coarse for the data's spread (see the module docs).
pub(super) fn grid_coreset(
    points: &WeightedPoints,
    grid: usize,
    var_per_dim: f64,
) -> Option<WeightedPoints> {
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
