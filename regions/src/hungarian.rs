//! Minimum-cost assignment (the Hungarian method), used to keep region ids stable across
//! rebuilds: new clusters are matched to old regions by centroid distance. K is small (≤ ~100),
//! so the O(n²·m) textbook algorithm with potentials is plenty.

/// Assigns rows to columns at minimum total cost. Returns, per row, the column it got, or
/// `None` when there are more rows than columns and the row was left out. Ties are broken the
/// same way every time (deterministic).
///
/// ```
/// use anyd_regions::min_cost_assignment;
/// let cost = vec![vec![4.0, 1.0, 3.0], vec![2.0, 0.0, 5.0], vec![3.0, 2.0, 2.0]];
/// assert_eq!(min_cost_assignment(&cost), [Some(1), Some(0), Some(2)]);
/// // More rows than columns: the costliest row is left out.
/// assert_eq!(min_cost_assignment(&[vec![1.0], vec![0.5]]), [None, Some(0)]);
/// ```
pub fn min_cost_assignment(cost: &[Vec<f64>]) -> Vec<Option<usize>> {
    let rows = cost.len();
    let cols = cost.first().map_or(0, Vec::len);
    if rows == 0 || cols == 0 {
        return vec![None; rows];
    }
    // The algorithm below needs rows ≤ columns; transpose otherwise.
    if rows > cols {
        let t: Vec<Vec<f64>> = (0..cols)
            .map(|c| (0..rows).map(|r| cost[r][c]).collect())
            .collect();
        let by_col = min_cost_assignment(&t);
        let mut out = vec![None; rows];
        for (c, r) in by_col.into_iter().enumerate() {
            if let Some(r) = r {
                out[r] = Some(c);
            }
        }
        return out;
    }
    let (n, m) = (rows, cols);
    // 1-based potentials u (rows), v (cols); p[j] = row matched to column j (0 = none).
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; m + 1];
    let mut p = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=m {
                if !used[j] {
                    let cur = cost[i0 - 1][j - 1] - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; n];
    for j in 1..=m {
        if p[j] != 0 {
            out[p[j] - 1] = Some(j - 1);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn total(cost: &[Vec<f64>], a: &[Option<usize>]) -> f64 {
        a.iter()
            .enumerate()
            .filter_map(|(r, c)| c.map(|c| cost[r][c]))
            .sum()
    }

    /// Brute force over all permutations of a small square matrix.
    fn best(cost: &[Vec<f64>]) -> f64 {
        fn rec(cost: &[Vec<f64>], row: usize, used: &mut Vec<bool>) -> f64 {
            if row == cost.len() {
                return 0.0;
            }
            let mut b = f64::INFINITY;
            for c in 0..used.len() {
                if !used[c] {
                    used[c] = true;
                    b = b.min(cost[row][c] + rec(cost, row + 1, used));
                    used[c] = false;
                }
            }
            b
        }
        rec(cost, 0, &mut vec![false; cost[0].len()])
    }

    #[test]
    fn matches_brute_force() {
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as f64 / (1u64 << 31) as f64
        };
        for n in 1..=6 {
            for extra in 0..3 {
                let cost: Vec<Vec<f64>> = (0..n)
                    .map(|_| (0..n + extra).map(|_| next() * 100.0).collect())
                    .collect();
                let a = min_cost_assignment(&cost);
                let cols: std::collections::HashSet<_> = a.iter().flatten().collect();
                assert_eq!(cols.len(), n, "every row assigned to a distinct column");
                assert!((total(&cost, &a) - best(&cost)).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn more_rows_than_columns() {
        let cost = vec![vec![5.0, 9.0], vec![1.0, 8.0], vec![7.0, 1.0]];
        assert_eq!(min_cost_assignment(&cost), [None, Some(0), Some(1)]);
        assert_eq!(min_cost_assignment(&[]), Vec::<Option<usize>>::new());
    }
}
