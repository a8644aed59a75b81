//! `--builder speed-cells`: regions drawn where the driving changes, not where the traces are.
//!
//! K-means on positions cuts a city where its traces are dense; the paper's neighbourhoods came
//! from traffic patterns. This builder looks at how fast people drive in each place:
//!
//! 1. **Cells.** A square grid of `cell_m` over the city's points. Each point's speed is the
//!    track's speed there (`features`: from the previous or next timed point, ≤ 60 s apart).
//! 2. **Profiles.** A cell's profile is the 90th percentile of the speeds in the window of cells
//!    around it (`window` cells each side; 0 by default: the cell alone, as a wider window blurred
//!    the borders of small neighbourhoods on the development cities), when the window has at least
//!    `min_speeds` of them. The high quantile is the speed people reach there between lights and
//!    turns — the place's norm — where the mean is mostly how often they stop.
//! 3. **Classes.** 1-D K-means of the profiles into `classes` speed classes (each cell weighted by
//!    its points), numbered slow to fast. Cells without a profile take the class of the nearest
//!    cell with one.
//! 4. **Smoothing.** A majority filter over each cell and its 8 neighbours, votes weighted by
//!    their points (plus 0.1, so empty cells follow their neighbours), until nothing changes (at
//!    most 5 passes): a class must hold a neighbourhood, not a cell.
//!    `speed-likelihood` then classes every cell again by how likely its speeds are under each
//!    class's speed histogram, plus its neighbours' votes ([`ClassBy::Likelihood`]).
//! 5. **Areas.** Cells of one class joined by their sides; an area with fewer than `min_share` of
//!    the city's points joins the neighbouring area it shares the most cell sides with.
//! 6. **Centroids.** A map region is the Voronoi cell of one centroid, so an area that is not
//!    convex, or a small area beside a large one, needs several: each area starts with one at the
//!    mean of its points; then, while more than `tolerance` of the points would be looked up into
//!    another area's region (and the city has fewer than `max_regions`), the area with the most
//!    such points gets another centroid at their mean, and each area's centroids are re-fitted to
//!    its own points (Lloyd, 10 passes). Each centroid is one region.
//!
//! `speed-classes`, `area-classes` and `speed-likelihood` then join the areas of one class into one
//! region ([`speed_class_regions`]; `area-classes` classes each area by its own speeds first,
//! [`ClassBy::Areas`]).
//!
//! Everything is sequential and ordered, so the same points give the same regions.
//!
//! The defaults were chosen on the patchwork benchmark's development cities (NRU, DEN, SIT: not
//! among the 11 cities the results report), two seeds each: window 0 against 1, tolerance 0.03,
//! 0.05 and 0.08, cells of 100, 150 and 200 m.

use std::collections::VecDeque;

use crate::cluster::{ClusterError, Clusterer, GridKMeans, WeightedPoints};
use crate::features::{speed_bin, speed_log_p, SPEED_BINS};

/// Settings of the speed-cells builder (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedCells {
    /// Side of a cell (m).
    pub cell_m: f64,
    /// Speed classes.
    pub classes: usize,
    /// Cells on each side of a cell whose speeds make its profile.
    pub window: usize,
    /// Fewest timed points in a window for the cell to have a profile.
    pub min_speeds: usize,
    /// Areas with fewer than this share of the city's points join a neighbour.
    pub min_share: f64,
    /// Centroids are added until at most this share of the points would be looked up into another
    /// area's region.
    pub tolerance: f64,
    /// Most regions (centroids) per city.
    pub max_regions: usize,
    /// [`ClassBy::Likelihood`]: what each of a cell's 8 neighbours in a class adds to the cell's
    /// log-likelihood of that class.
    pub neighbour_weight: f64,
}

impl Default for SpeedCells {
    fn default() -> Self {
        Self {
            cell_m: 150.0,
            classes: 3,
            window: 0,
            min_speeds: 5,
            min_share: 0.01,
            tolerance: 0.05,
            max_regions: 48,
            neighbour_weight: 2.0,
        }
    }
}

/// The profile's quantile of the window's speeds.
const QUANTILE: f64 = 0.9;
/// Most cells of a city's grid; a larger city gets coarser cells.
const MAX_CELLS: usize = 4_000_000;
/// Majority-filter passes at most.
const SMOOTH_PASSES: usize = 5;
/// [`refine_by_likelihood`]'s passes at most.
const LIKELIHOOD_PASSES: usize = 10;
/// Lloyd passes per centroid added.
const LLOYD_PASSES: usize = 10;

/// Regions of a city: per region, its points (indices) and its centroid (x, y metres).
pub(crate) type Regions = Vec<(Vec<u32>, (f64, f64))>;

/// Regions of several centroids: per region, its points and its centroids (x, y metres), the
/// one holding the most points first.
pub(crate) type ClassRegions = Vec<(Vec<u32>, Vec<(f64, f64)>)>;

/// One centroid of an area: its points under the lookup, its position (x, y metres) and its
/// area (in [`speed_cell_sites`]' answer: its area's speed class).
type Site = (Vec<u32>, (f64, f64), usize);

/// The regions of one city. `speeds[i]` is point i's speed (NaN: unknown).
pub(crate) fn speed_cell_regions(
    positions: &WeightedPoints,
    speeds: &[f64],
    opts: &SpeedCells,
    clusterer: &GridKMeans,
    seed: u64,
) -> Result<Regions, ClusterError> {
    let sites = speed_cell_sites(positions, speeds, opts, clusterer, seed)?;
    Ok(sites.into_iter().map(|(m, at, _)| (m, at)).collect())
}

/// How `speed-classes` puts the speed-cells areas into classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClassBy {
    /// An area's class is its cells' (step 3: the classes of single cells' profiles).
    #[default]
    Cells,
    /// The areas themselves are classed: 1-D K-means of each area's profile (the 90th
    /// percentile of every speed driven in it), weighted by its points. A cell's profile comes
    /// from a few dozen speeds and is pulled down near every crossing; an area's from thousands.
    Areas,
    /// The cells are classed again after step 4 by how likely their speeds are under each class's
    /// speed distribution, with their neighbours' votes (`refine_by_likelihood`); an area's class
    /// is then its cells'. A cell's 90th percentile calls a fast street's cells slow wherever the
    /// cars brake for its crossings; the whole distribution does not: a speed above a class's norm
    /// makes the class unlikely, and a cell of slow speeds goes where its neighbours are.
    Likelihood,
}

/// `--builder speed-classes` (`area-classes`: `by` = [`ClassBy::Areas`]; `speed-likelihood`:
/// [`ClassBy::Likelihood`]): one region per speed
/// class of the city, the union of every area of that class, drawn with the centroids
/// `speed-cells` draws those areas with. Where neighbourhoods that drive alike lie apart (a
/// patchwork of types), a region then holds all of them, and a model conditioned on it learns the
/// class from all of its frames rather than from each patch's few.
pub(crate) fn speed_class_regions(
    positions: &WeightedPoints,
    speeds: &[f64],
    opts: &SpeedCells,
    clusterer: &GridKMeans,
    seed: u64,
    by: ClassBy,
) -> Result<ClassRegions, ClusterError> {
    let areas = speed_cell_areas(positions, speeds, opts, clusterer, seed, by)?;
    let area_class = match by {
        ClassBy::Cells | ClassBy::Likelihood => areas.cell_class.clone(),
        ClassBy::Areas => classify_areas(positions, speeds, &areas, opts, clusterer, seed)?,
    };
    let classes = area_class.iter().map(|c| c + 1).max().unwrap_or(0);
    let mut by_class: Vec<Regions> = vec![Vec::new(); classes];
    for (members, at, area) in areas.sites {
        by_class[area_class[area]].push((members, at));
    }
    Ok(by_class
        .into_iter()
        .filter(|c| !c.is_empty())
        .map(|mut c| {
            // The centroid holding the most points first; ties by position, for a stable file.
            c.sort_by(|a, b| {
                b.0.len()
                    .cmp(&a.0.len())
                    .then(b.1 .1.total_cmp(&a.1 .1))
                    .then(a.1 .0.total_cmp(&b.1 .0))
            });
            let at = c.iter().map(|s| s.1).collect();
            let mut members: Vec<u32> = c.into_iter().flat_map(|s| s.0).collect();
            members.sort_unstable();
            (members, at)
        })
        .collect())
}

/// The city's areas (steps 1-6): every centroid (`Site`, its third field the area), each point's
/// area, and each area's class from its cells.
struct Areas {
    sites: Vec<Site>,
    point_area: Vec<usize>,
    cell_class: Vec<usize>,
}

/// Every centroid of the city's areas with its area's speed class from its cells.
fn speed_cell_sites(
    positions: &WeightedPoints,
    speeds: &[f64],
    opts: &SpeedCells,
    clusterer: &GridKMeans,
    seed: u64,
) -> Result<Vec<Site>, ClusterError> {
    let areas = speed_cell_areas(positions, speeds, opts, clusterer, seed, ClassBy::Cells)?;
    Ok(areas
        .sites
        .into_iter()
        .map(|(m, at, a)| (m, at, areas.cell_class[a]))
        .collect())
}

/// [`ClassBy::Areas`]: each area's class from its own profile, slow to fast. An area with fewer
/// than `min_speeds` timed points takes the class of the profiled area whose points' mean is
/// nearest its own.
fn classify_areas(
    positions: &WeightedPoints,
    speeds: &[f64],
    areas: &Areas,
    opts: &SpeedCells,
    clusterer: &GridKMeans,
    seed: u64,
) -> Result<Vec<usize>, ClusterError> {
    let n_areas = areas.cell_class.len();
    let mut area_speeds: Vec<Vec<f64>> = vec![Vec::new(); n_areas];
    // Per area: its points and the sum of their positions.
    let mut sums = vec![(0usize, 0.0, 0.0); n_areas];
    for (i, &a) in areas.point_area.iter().enumerate() {
        let p = positions.point(i);
        sums[a] = (sums[a].0 + 1, sums[a].1 + p[0], sums[a].2 + p[1]);
        if speeds[i].is_finite() {
            area_speeds[a].push(speeds[i]);
        }
    }
    let profiled: Vec<usize> = (0..n_areas)
        .filter(|&a| sums[a].0 > 0 && area_speeds[a].len() >= opts.min_speeds.max(1))
        .collect();
    if profiled.is_empty() {
        return Ok(areas.cell_class.clone());
    }
    let profile: Vec<f64> = profiled
        .iter()
        .map(|&a| quantile(&mut area_speeds[a], QUANTILE))
        .collect();
    let weight: Vec<f64> = profiled.iter().map(|&a| sums[a].0 as f64).collect();
    let mut class = vec![0; n_areas];
    for (&a, c) in profiled.iter().zip(speed_classes(
        profile,
        weight,
        opts.classes,
        clusterer,
        seed,
    )?) {
        class[a] = c;
    }
    let centre = |a: usize| {
        let (m, x, y) = sums[a];
        (x / m as f64, y / m as f64)
    };
    for a in (0..n_areas).filter(|&a| sums[a].0 > 0 && !profiled.contains(&a)) {
        let (x, y) = centre(a);
        let d = |b: usize| (centre(b).0 - x).powi(2) + (centre(b).1 - y).powi(2);
        let near = profiled
            .iter()
            .copied()
            .min_by(|&p, &q| d(p).total_cmp(&d(q)).then(p.cmp(&q)))
            .expect("a profiled area");
        class[a] = class[near];
    }
    Ok(class)
}

/// Weighted 1-D K-means of speed profiles into `classes` classes (fewer where the profiles hold
/// fewer distinct values): each profile's class, numbered by the classes' centroid speed, slow
/// to fast.
fn speed_classes(
    profile: Vec<f64>,
    weight: Vec<f64>,
    classes: usize,
    clusterer: &GridKMeans,
    seed: u64,
) -> Result<Vec<usize>, ClusterError> {
    let mut distinct = profile.clone();
    distinct.sort_by(f64::total_cmp);
    distinct.dedup();
    let k = classes.max(1).min(distinct.len());
    let fit = clusterer.fit(
        &WeightedPoints::new(1, profile)?.with_weights(weight)?,
        k,
        seed,
    )?;
    let mut order: Vec<usize> = (0..k).collect();
    order.sort_by(|&a, &b| fit.centroid(a)[0].total_cmp(&fit.centroid(b)[0]));
    let mut rank = vec![0; k];
    for (r, &c) in order.iter().enumerate() {
        rank[c] = r;
    }
    Ok(fit.labels.iter().map(|&l| rank[l as usize]).collect())
}

/// Steps 1-6.
fn speed_cell_areas(
    positions: &WeightedPoints,
    speeds: &[f64],
    opts: &SpeedCells,
    clusterer: &GridKMeans,
    seed: u64,
    by: ClassBy,
) -> Result<Areas, ClusterError> {
    let n = positions.len();
    if n == 0 {
        return Err(ClusterError::TooFewPoints { points: 0, k: 1 });
    }
    let grid = Grid::new(positions, opts.cell_m);
    let cell_of: Vec<usize> = (0..n).map(|i| grid.cell(positions.point(i))).collect();
    let mut counts = vec![0u32; grid.len()];
    let mut cell_speeds: Vec<Vec<f64>> = vec![Vec::new(); grid.len()];
    for (i, &c) in cell_of.iter().enumerate() {
        counts[c] += 1;
        if speeds[i].is_finite() {
            cell_speeds[c].push(speeds[i]);
        }
    }
    let class = classify(&grid, &counts, &cell_speeds, opts, clusterer, seed)?;
    let mut class = smooth(&grid, &counts, class);
    if by == ClassBy::Likelihood {
        refine_by_likelihood(&grid, &cell_speeds, &mut class, opts.neighbour_weight);
    }
    let mut area = areas(&grid, &class);
    let min_points = (opts.min_share * n as f64).ceil() as usize;
    merge_small(&grid, &cell_of, &mut area, min_points);
    let point_area: Vec<usize> = cell_of.iter().map(|&c| area[c]).collect();
    // An area's class: its points' most common one (a small area that joined a neighbour
    // brought its own class along).
    let n_areas = area.iter().max().map_or(0, |m| m + 1);
    let classes = class.iter().max().map_or(0, |m| m + 1);
    let mut votes = vec![0usize; n_areas * classes];
    for &c in &cell_of {
        votes[area[c] * classes + class[c]] += 1;
    }
    let area_class: Vec<usize> = (0..n_areas)
        .map(|a| {
            let v = &votes[a * classes..(a + 1) * classes];
            (0..classes)
                .max_by_key(|&k| (v[k], std::cmp::Reverse(k)))
                .unwrap_or(0)
        })
        .collect();
    let sites = centroids(positions, &point_area, opts, min_points);
    tracing::debug!(
        "speed-cells: {} cells of {:.0} m, {} areas with points, {} regions",
        grid.len(),
        grid.size,
        {
            let mut used = point_area.clone();
            used.sort_unstable();
            used.dedup();
            used.len()
        },
        sites.len()
    );
    Ok(Areas {
        sites,
        point_area,
        cell_class: area_class,
    })
}

/// The city's cells: `nx × ny` squares of `size` metres from the points' south-west corner.
struct Grid {
    x0: f64,
    y0: f64,
    size: f64,
    nx: usize,
    ny: usize,
}

impl Grid {
    fn new(points: &WeightedPoints, cell_m: f64) -> Self {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for i in 0..points.len() {
            let p = points.point(i);
            (x0, y0, x1, y1) = (x0.min(p[0]), y0.min(p[1]), x1.max(p[0]), y1.max(p[1]));
        }
        let mut size = cell_m;
        loop {
            let nx = ((x1 - x0) / size).floor() as usize + 1;
            let ny = ((y1 - y0) / size).floor() as usize + 1;
            if nx.saturating_mul(ny) <= MAX_CELLS {
                return Self {
                    x0,
                    y0,
                    size,
                    nx,
                    ny,
                };
            }
            size *= 2.0;
        }
    }

    fn len(&self) -> usize {
        self.nx * self.ny
    }

    fn cell(&self, p: &[f64]) -> usize {
        let ix = (((p[0] - self.x0) / self.size).floor() as usize).min(self.nx - 1);
        let iy = (((p[1] - self.y0) / self.size).floor() as usize).min(self.ny - 1);
        iy * self.nx + ix
    }

    /// The cells sharing a side with `c`.
    fn sides(&self, c: usize) -> impl Iterator<Item = usize> + '_ {
        let (x, y) = (c % self.nx, c / self.nx);
        [
            (x > 0).then(|| c - 1),
            (x + 1 < self.nx).then(|| c + 1),
            (y > 0).then(|| c - self.nx),
            (y + 1 < self.ny).then(|| c + self.nx),
        ]
        .into_iter()
        .flatten()
    }

    /// The cells within `w` cells of `c` each way (c included), row by row.
    fn window(&self, c: usize, w: usize) -> impl Iterator<Item = usize> + '_ {
        let (x, y) = (c % self.nx, c / self.nx);
        let (xa, xb) = (x.saturating_sub(w), (x + w).min(self.nx - 1));
        let (ya, yb) = (y.saturating_sub(w), (y + w).min(self.ny - 1));
        (ya..=yb).flat_map(move |yy| (xa..=xb).map(move |xx| yy * self.nx + xx))
    }
}

/// Steps 2-3: each cell's speed class, slow to fast.
fn classify(
    grid: &Grid,
    counts: &[u32],
    cell_speeds: &[Vec<f64>],
    opts: &SpeedCells,
    clusterer: &GridKMeans,
    seed: u64,
) -> Result<Vec<usize>, ClusterError> {
    let mut profiled = Vec::new();
    let mut profile = Vec::new();
    let mut weight = Vec::new();
    let mut window = Vec::new();
    for (c, &count) in counts.iter().enumerate() {
        if count == 0 {
            continue;
        }
        window.clear();
        for w in grid.window(c, opts.window) {
            window.extend_from_slice(&cell_speeds[w]);
        }
        if window.len() < opts.min_speeds.max(1) {
            continue;
        }
        profiled.push(c);
        profile.push(quantile(&mut window, QUANTILE));
        weight.push(count as f64);
    }
    let mut class = vec![usize::MAX; grid.len()];
    if profiled.is_empty() {
        tracing::warn!(
            "speed-cells: no place has {} timed points in its window: one speed class (the \
             builder needs timestamped tracks)",
            opts.min_speeds
        );
        return Ok(vec![0; grid.len()]);
    }
    let mut queue = VecDeque::new();
    for (&c, k) in profiled.iter().zip(speed_classes(
        profile,
        weight,
        opts.classes,
        clusterer,
        seed,
    )?) {
        class[c] = k;
        queue.push_back(c);
    }
    // Cells without a profile: the class of the nearest cell with one (breadth first).
    while let Some(c) = queue.pop_front() {
        for s in grid.sides(c) {
            if class[s] == usize::MAX {
                class[s] = class[c];
                queue.push_back(s);
            }
        }
    }
    Ok(class)
}

/// [`ClassBy::Likelihood`]: each class's speed distribution is the histogram of the speeds in its
/// cells (`features::speed_bin`); then every cell,
/// in order, takes the class that maximises the log-likelihood of its speeds plus
/// `neighbour_weight` for each of its 8 neighbours in that class (a cell without speeds: its
/// neighbours' majority). A pass re-counts the distributions first; passes repeat until no cell
/// changes, at most [`LIKELIHOOD_PASSES`] (the distributions move within a pass, so a pass may
/// undo an earlier one's change; on the benchmark's cities 2 to 9 passes settle it).
fn refine_by_likelihood(
    grid: &Grid,
    cell_speeds: &[Vec<f64>],
    class: &mut [usize],
    neighbour_weight: f64,
) {
    let classes = class.iter().max().map_or(0, |m| m + 1);
    if classes < 2 {
        return;
    }
    // Per cell: (bin, speeds in it), sparse.
    let binned: Vec<Vec<(usize, f64)>> = cell_speeds
        .iter()
        .map(|speeds| {
            let mut counts = vec![0usize; SPEED_BINS];
            speeds.iter().for_each(|&v| counts[speed_bin(v)] += 1);
            (0..SPEED_BINS)
                .filter(|&b| counts[b] > 0)
                .map(|b| (b, counts[b] as f64))
                .collect()
        })
        .collect();
    let mut log_p = vec![0.0; classes * SPEED_BINS];
    let mut score = vec![0.0; classes];
    for _ in 0..LIKELIHOOD_PASSES {
        let mut hist = vec![0.0; classes * SPEED_BINS];
        for (c, cell) in binned.iter().enumerate() {
            for &(b, n) in cell {
                hist[class[c] * SPEED_BINS + b] += n;
            }
        }
        for k in 0..classes {
            let row = &hist[k * SPEED_BINS..(k + 1) * SPEED_BINS];
            for b in 0..SPEED_BINS {
                log_p[k * SPEED_BINS + b] = speed_log_p(row, b);
            }
        }
        let mut changed = false;
        for c in 0..grid.len() {
            for (k, s) in score.iter_mut().enumerate() {
                *s = binned[c]
                    .iter()
                    .map(|&(b, n)| n * log_p[k * SPEED_BINS + b])
                    .sum();
            }
            for w in grid.window(c, 1).filter(|&w| w != c) {
                score[class[w]] += neighbour_weight;
            }
            let best = (0..classes)
                .max_by(|&a, &b| score[a].total_cmp(&score[b]).then(b.cmp(&a)))
                .unwrap_or(class[c]);
            if score[best] > score[class[c]] {
                class[c] = best;
                changed = true;
            }
        }
        if !changed {
            return;
        }
    }
    tracing::debug!("speed-likelihood: cells still changing after {LIKELIHOOD_PASSES} passes");
}

/// The `q` quantile with linear interpolation between order statistics (numpy's default).
fn quantile(values: &mut [f64], q: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    let pos = q * (values.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    values[lo] + (values[hi] - values[lo]) * (pos - lo as f64)
}

/// Step 4: the majority filter.
fn smooth(grid: &Grid, counts: &[u32], mut class: Vec<usize>) -> Vec<usize> {
    let classes = class.iter().max().map_or(1, |m| m + 1);
    let mut votes = vec![0.0; classes];
    for _ in 0..SMOOTH_PASSES {
        let mut next = class.clone();
        for (c, slot) in next.iter_mut().enumerate() {
            votes.iter_mut().for_each(|v| *v = 0.0);
            for w in grid.window(c, 1) {
                votes[class[w]] += counts[w] as f64 + 0.1;
            }
            let top = votes.iter().copied().fold(f64::MIN, f64::max);
            if votes[class[c]] < top {
                *slot = votes.iter().position(|&v| v == top).unwrap_or(class[c]);
            }
        }
        if next == class {
            break;
        }
        class = next;
    }
    class
}

/// Step 5: connected areas of one class (by cell sides), numbered in cell order.
fn areas(grid: &Grid, class: &[usize]) -> Vec<usize> {
    let mut area = vec![usize::MAX; grid.len()];
    let mut next = 0;
    let mut stack = Vec::new();
    for start in 0..grid.len() {
        if area[start] != usize::MAX {
            continue;
        }
        area[start] = next;
        stack.push(start);
        while let Some(c) = stack.pop() {
            for s in grid.sides(c) {
                if area[s] == usize::MAX && class[s] == class[start] {
                    area[s] = next;
                    stack.push(s);
                }
            }
        }
        next += 1;
    }
    area
}

/// Step 5's merge: the smallest area under `min_points` (with points) joins the neighbour it
/// shares the most cell sides with, until none is left.
fn merge_small(grid: &Grid, cell_of: &[usize], area: &mut [usize], min_points: usize) {
    let n_areas = area.iter().max().map_or(0, |m| m + 1);
    loop {
        let mut points = vec![0usize; n_areas];
        for &c in cell_of {
            points[area[c]] += 1;
        }
        let Some(small) = (0..n_areas)
            .filter(|&a| points[a] > 0 && points[a] < min_points)
            .min_by_key(|&a| (points[a], a))
        else {
            return;
        };
        let mut border = vec![0usize; n_areas];
        for c in (0..grid.len()).filter(|&c| area[c] == small) {
            for s in grid.sides(c) {
                if area[s] != small {
                    border[area[s]] += 1;
                }
            }
        }
        let Some(target) = (0..n_areas)
            .filter(|&a| border[a] > 0)
            .max_by_key(|&a| (border[a], std::cmp::Reverse(a)))
        else {
            return; // the only area: nothing to join
        };
        area.iter_mut()
            .filter(|a| **a == small)
            .for_each(|a| *a = target);
    }
}

/// Step 6: centroids per area until the Voronoi cells of all of them hold each area's points
/// (within `tolerance`), or a new centroid would hold fewer than `min_points` of its area's points
/// (then it is dropped and the fitting stops); returns each centroid's points under the lookup
/// (nearest centroid), its position and its area.
fn centroids(
    positions: &WeightedPoints,
    point_area: &[usize],
    opts: &SpeedCells,
    min_points: usize,
) -> Vec<Site> {
    let n = positions.len();
    let mut used: Vec<usize> = point_area.to_vec();
    used.sort_unstable();
    used.dedup();
    // (x, y, area) per centroid; each area starts at the mean of its points.
    let mut sites: Vec<(f64, f64, usize)> = used
        .iter()
        .map(|&a| {
            let (x, y) = mean(positions, (0..n).filter(|&i| point_area[i] == a));
            (x, y, a)
        })
        .collect();
    let nearest = |sites: &[(f64, f64, usize)], p: &[f64], area: Option<usize>| -> usize {
        let mut best = (f64::INFINITY, usize::MAX);
        for (s, &(x, y, a)) in sites.iter().enumerate() {
            if area.is_some_and(|want| want != a) {
                continue;
            }
            let d = (p[0] - x).powi(2) + (p[1] - y).powi(2);
            if d < best.0 {
                best = (d, s);
            }
        }
        best.1
    };
    let max_sites = opts.max_regions.max(used.len());
    loop {
        if sites.len() > used.len() {
            // Lloyd within each area: its points to its nearest own centroid, centroids to means.
            let before = sites.clone();
            let mut held = Vec::new();
            for _ in 0..LLOYD_PASSES {
                let mut sums = vec![(0.0, 0.0, 0usize); sites.len()];
                for (i, &own) in point_area.iter().enumerate() {
                    let p = positions.point(i);
                    let s = nearest(&sites, p, Some(own));
                    sums[s] = (sums[s].0 + p[0], sums[s].1 + p[1], sums[s].2 + 1);
                }
                for (site, &(sx, sy, m)) in sites.iter_mut().zip(&sums) {
                    if m > 0 {
                        (site.0, site.1) = (sx / m as f64, sy / m as f64);
                    }
                }
                held = sums.iter().map(|s| s.2).collect();
            }
            if held.last().is_some_and(|&m| m < min_points) {
                // Drawn as well as centroids holding a real share of the points can draw it.
                sites = before;
                sites.pop();
                break;
            }
        }
        if sites.len() >= max_sites {
            break;
        }
        let mut wrong = vec![Vec::new(); used.iter().max().map_or(0, |m| m + 1)];
        let mut n_wrong = 0;
        for i in 0..n {
            let s = nearest(&sites, positions.point(i), None);
            if sites[s].2 != point_area[i] {
                wrong[point_area[i]].push(i);
                n_wrong += 1;
            }
        }
        if n_wrong as f64 <= opts.tolerance * n as f64 {
            break;
        }
        let worst = (0..wrong.len())
            .max_by_key(|&a| (wrong[a].len(), std::cmp::Reverse(a)))
            .expect("an area");
        let (x, y) = mean(positions, wrong[worst].iter().copied());
        sites.push((x, y, worst));
    }
    let mut members = vec![Vec::new(); sites.len()];
    for i in 0..n {
        members[nearest(&sites, positions.point(i), None)].push(i as u32);
    }
    sites
        .into_iter()
        .zip(members)
        .filter(|(_, m)| !m.is_empty())
        .map(|((x, y, a), m)| (m, (x, y), a))
        .collect()
}

fn mean(positions: &WeightedPoints, rows: impl Iterator<Item = usize>) -> (f64, f64) {
    let (mut sx, mut sy, mut m) = (0.0, 0.0, 0usize);
    for i in rows {
        let p = positions.point(i);
        (sx, sy, m) = (sx + p[0], sy + p[1], m + 1);
    }
    (sx / m.max(1) as f64, sy / m.max(1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tracks on two touching halves of a 3 × 1.5 km street grid: slow (6 m/s) west of x = 0 and
    /// fast (18 m/s) east of it, one point every 2 s along east-west streets 150 m apart.
    fn two_halves() -> (WeightedPoints, Vec<f64>, Vec<bool>) {
        let (mut xy, mut speed, mut fast) = (Vec::new(), Vec::new(), Vec::new());
        for street in 0..10 {
            let y = street as f64 * 150.0;
            for (x0, v) in [(-1500.0, 6.0), (0.0, 18.0)] {
                let mut x = x0 + 5.0;
                while x < x0 + 1500.0 {
                    xy.extend([x, y]);
                    speed.push(v);
                    fast.push(v > 10.0);
                    x += 2.0 * v;
                }
            }
        }
        (WeightedPoints::new(2, xy).unwrap(), speed, fast)
    }

    #[test]
    fn regions_follow_the_speeds_not_the_points() {
        let (xy, speed, fast) = two_halves();
        let opts = SpeedCells {
            classes: 2,
            ..SpeedCells::default()
        };
        let regions = speed_cell_regions(&xy, &speed, &opts, &GridKMeans::default(), 0).unwrap();
        // Every region is (almost) all slow or all fast: the border at x = 0 is found.
        let mut mixed = 0;
        for (members, _) in &regions {
            let f = members.iter().filter(|&&i| fast[i as usize]).count();
            mixed += f.min(members.len() - f);
        }
        assert!(
            mixed as f64 <= 0.03 * xy.len() as f64,
            "{mixed} of {}",
            xy.len()
        );
        // The slow half holds 3x the points of the fast half, yet gets no more regions: two areas,
        // each a convex rectangle, one centroid each.
        assert_eq!(regions.len(), 2, "{regions:?}");
        let total: usize = regions.iter().map(|(m, _)| m.len()).sum();
        assert_eq!(total, xy.len());
    }

    #[test]
    fn without_speeds_a_city_is_one_region() {
        let (xy, speed, _) = two_halves();
        let none = vec![f64::NAN; speed.len()];
        let regions = speed_cell_regions(
            &xy,
            &none,
            &SpeedCells::default(),
            &GridKMeans::default(),
            0,
        )
        .unwrap();
        assert_eq!(regions.len(), 1);
    }

    #[test]
    fn areas_are_classed_by_their_own_speeds() {
        // Four areas along a street: slow, fast, slow that its cells called fast, and one without
        // timed points beside the fast one.
        let (mut xy, mut speed, mut point_area) = (Vec::new(), Vec::new(), Vec::new());
        for (area, x0, v, n) in [
            (0, 0.0, 6.0, 50),
            (1, 1000.0, 18.0, 50),
            (2, 2000.0, 6.5, 50),
            (3, 1400.0, f64::NAN, 10),
        ] {
            for i in 0..n {
                xy.extend([x0 + i as f64 * 5.0, 0.0]);
                speed.push(v);
                point_area.push(area);
            }
        }
        let areas = Areas {
            sites: Vec::new(),
            point_area,
            cell_class: vec![0, 1, 1, 0],
        };
        let opts = SpeedCells {
            classes: 2,
            ..SpeedCells::default()
        };
        let xy = WeightedPoints::new(2, xy).unwrap();
        let class = classify_areas(&xy, &speed, &areas, &opts, &GridKMeans::default(), 0).unwrap();
        // Numbered slow to fast; the untimed area takes its nearest timed neighbour's class.
        assert_eq!(class, vec![0, 1, 0, 1]);
        // Without a timed point anywhere, the cells' classes stand.
        let none = vec![f64::NAN; speed.len()];
        let class = classify_areas(&xy, &none, &areas, &opts, &GridKMeans::default(), 0).unwrap();
        assert_eq!(class, areas.cell_class);
    }

    #[test]
    fn cells_are_classed_again_by_their_speeds_and_neighbours() {
        // One row of ten cells: slow in the west, fast in the east. Cell 6's 90th percentile
        // called it slow (cars braked there), and cell 8 has no speeds but was filled as slow.
        let grid = Grid {
            x0: 0.0,
            y0: 0.0,
            size: 150.0,
            nx: 10,
            ny: 1,
        };
        let slow = vec![5.2, 5.5, 6.1, 5.8, 6.3];
        let fast = vec![18.2, 20.5, 21.1, 19.4, 22.0];
        let mut speeds = vec![slow; 5];
        speeds.extend([
            fast.clone(),
            vec![4.5, 5.5, 21.5],
            fast.clone(),
            Vec::new(),
            fast,
        ]);
        let mut class = vec![0, 0, 0, 0, 0, 1, 0, 1, 0, 1];
        refine_by_likelihood(&grid, &speeds, &mut class, 2.0);
        assert_eq!(class, vec![0, 0, 0, 0, 0, 1, 1, 1, 1, 1]);
        // Without neighbours' votes a cell goes by its speeds alone: two of cell 6's three are
        // slow, and cell 8 has none to go by.
        let mut class = vec![0, 0, 0, 0, 0, 1, 0, 1, 0, 1];
        refine_by_likelihood(&grid, &speeds, &mut class, 0.0);
        assert_eq!(class, vec![0, 0, 0, 0, 0, 1, 0, 1, 0, 1]);
        // One class: nothing to choose.
        let mut one = vec![0; 10];
        refine_by_likelihood(&grid, &speeds, &mut one, 2.0);
        assert_eq!(one, vec![0; 10]);
    }

    #[test]
    fn quantile_interpolates_like_numpy() {
        let mut v = vec![4.0, 1.0, 3.0, 2.0];
        assert!((quantile(&mut v, 0.9) - 3.7).abs() < 1e-12);
    }
}
