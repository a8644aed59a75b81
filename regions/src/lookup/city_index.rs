//! One city's lookup data: its regions as a tree with contiguous siblings, centroids in the
//! city's projection, and the grid that answers most points without a descent.

use std::collections::HashMap;

use crate::map::LatLon;
use crate::project::{LocalProjection, M_PER_DEG_LAT};

/// One region in a city's tree, laid out so that siblings are contiguous.
#[derive(Debug, Clone, Copy)]
struct Node {
    /// Index into the vocabulary.
    vocab: usize,
    /// Children occupy `first_child .. first_child + n_children` of the city's node arrays.
    first_child: u32,
    n_children: u32,
}

/// Precomputed lookup data of one city.
#[derive(Debug, Clone)]
pub(super) struct CityIndex {
    /// The city's projection: the same one `export` and the K-means build use, so lookups,
    /// drawn cells and clusters agree to the bit.
    proj: LocalProjection,
    /// Metres per degree of longitude at the origin (only sizes the grid).
    m_per_deg_lon: f64,
    /// Centroid x/y in metres, in layout order; the top-level regions are `0 .. n_top`.
    xs: Vec<f64>,
    ys: Vec<f64>,
    nodes: Vec<Node>,
    pub(super) n_top: u32,
    /// Vocabulary indices of all this city's lookup-able regions, in map order.
    pub(super) regions: Vec<usize>,
    grid: Grid,
}

/// A grid over the city extent: per cell, the leaf region (layout index) when the whole cell lies
/// in one leaf's cell, else the few top-level regions that can be nearest somewhere in it.
#[derive(Debug, Clone, Default)]
struct Grid {
    west: f64,
    south: f64,
    /// Grid cells per degree of longitude / latitude.
    per_deg_lon: f64,
    per_deg_lat: f64,
    nx: usize,
    ny: usize,
    /// Row-major, `ny × nx`: a leaf's layout index (`< CANDIDATES`), `CANDIDATES | k` for the
    /// top-level candidates `spans[k]`, or [`Grid::SCAN`]. u16 keeps all cities' grids in L2.
    cell: Vec<u16>,
    /// `(start, len)` into `candidates`; deduplicated (a border between two regions has one set).
    spans: Vec<(u32, u32)>,
    /// Top-level layout indices, ascending within a span (the scan's order, so its tie-breaking).
    candidates: Vec<u32>,
}

/// What the grid knows about a point's cell.
enum Cell<'a> {
    /// The leaf region (layout index) of every point of the cell.
    Leaf(usize),
    /// The top-level regions that can be nearest in the cell, ascending.
    Candidates(&'a [u32]),
    /// Nothing: scan every top-level region (outside the grid, or a cell beyond the encoding).
    Scan,
}

impl Grid {
    /// Set on a cell holding a candidate span index rather than a leaf.
    const CANDIDATES: u16 = 0x8000;
    /// A cell without information: the exact scan of every top-level region.
    const SCAN: u16 = u16::MAX;
    /// Cells along the longer side of the extent (in metres).
    const MAX_CELLS: usize = 128;

    #[inline]
    fn cell(&self, lat: f64, lon: f64) -> Cell<'_> {
        let fx = (lon - self.west) * self.per_deg_lon;
        let fy = (lat - self.south) * self.per_deg_lat;
        // Also false for NaN; the east/north edges themselves take the exact path.
        if !(fx >= 0.0 && fy >= 0.0 && fx < self.nx as f64 && fy < self.ny as f64) {
            return Cell::Scan;
        }
        // In range, so `as u32` (fewer instructions than `as usize`) is the floor.
        let at = fy as u32 as usize * self.nx + fx as u32 as usize;
        let Some(&c) = self.cell.get(at) else {
            return Cell::Scan;
        };
        if c < Self::CANDIDATES {
            return Cell::Leaf(c as usize);
        }
        if c == Self::SCAN {
            return Cell::Scan;
        }
        let (start, len) = self.spans[(c & !Self::CANDIDATES) as usize];
        Cell::Candidates(&self.candidates[start as usize..(start + len) as usize])
    }
}

/// How much farther (squared metres) a region must be at a grid cell's corners than another to
/// be ruled out in the cell: far above the rounding of squared distances (~1e-6 m² at 100 km).
pub const GRID_MARGIN_M2: f64 = 1.0;

impl CityIndex {
    #[inline]
    pub(super) fn project(&self, lat: f64, lon: f64) -> (f64, f64) {
        self.proj.to_xy(lat, lon)
    }

    #[inline]
    fn d2(&self, x: f64, y: f64, i: usize) -> f64 {
        let (dx, dy) = (x - self.xs[i], y - self.ys[i]);
        dx * dx + dy * dy
    }

    /// Index (in layout order) of the nearest node among `start .. start + len`; `len > 0`.
    #[inline]
    fn nearest(&self, x: f64, y: f64, start: usize, len: usize) -> (usize, f64) {
        let xs = &self.xs[start..start + len];
        let ys = &self.ys[start..start + len];
        let mut best = 0;
        let mut best_d2 = f64::INFINITY;
        for (i, (cx, cy)) in xs.iter().zip(ys).enumerate() {
            let (dx, dy) = (x - cx, y - cy);
            let d2 = dx * dx + dy * dy;
            // Strict `<`: ties go to the earlier region, matching the Voronoi cells of `export`.
            if d2 < best_d2 {
                best_d2 = d2;
                best = i;
            }
        }
        (start + best, best_d2)
    }

    /// Nearest top-level centroid, then descend into refinements. `None` if the city has no regions.
    #[inline]
    pub(super) fn assign(&self, lat: f64, lon: f64) -> Option<(usize, f64)> {
        if self.n_top == 0 {
            return None;
        }
        let (x, y) = self.project(lat, lon);
        let leaf = match self.grid.cell(lat, lon) {
            Cell::Leaf(leaf) => leaf,
            Cell::Candidates(top) => self.descend_from_candidates(x, y, top),
            Cell::Scan => self.descend_leaf(x, y),
        };
        Some((self.nodes[leaf].vocab, self.d2(x, y, leaf).sqrt()))
    }

    /// The exact descent with the top level restricted to `top` (ascending layout indices, among
    /// them the nearest): the same leaf as [`descend_leaf`](Self::descend_leaf).
    #[inline]
    fn descend_from_candidates(&self, x: f64, y: f64, top: &[u32]) -> usize {
        let mut best = top[0] as usize;
        let mut best_d2 = self.d2(x, y, best);
        for &t in &top[1..] {
            let d2 = self.d2(x, y, t as usize);
            // Strict `<` in ascending order: the scan's tie-breaking.
            if d2 < best_d2 {
                best_d2 = d2;
                best = t as usize;
            }
        }
        self.descend_below(x, y, best)
    }

    /// Exact descent: leaf layout index of the nearest centroid per level.
    #[inline]
    fn descend_leaf(&self, x: f64, y: f64) -> usize {
        let (top, _) = self.nearest(x, y, 0, self.n_top as usize);
        self.descend_below(x, y, top)
    }

    /// From node `i` down: nearest child per level until a leaf.
    #[inline]
    fn descend_below(&self, x: f64, y: f64, mut i: usize) -> usize {
        loop {
            let node = self.nodes[i];
            if node.n_children == 0 {
                return i;
            }
            (i, _) = self.nearest(x, y, node.first_child as usize, node.n_children as usize);
        }
    }

    /// Exact descent with its margin: (leaf layout index, smallest gap between the best and
    /// second-best squared distance over the levels — infinite where a level has one region).
    fn descend(&self, x: f64, y: f64) -> (usize, f64) {
        let (mut start, mut len) = (0usize, self.n_top as usize);
        let mut gap = f64::INFINITY;
        loop {
            let (i, d2) = self.nearest(x, y, start, len);
            if len > 1 {
                let second = (start..start + len)
                    .filter(|&j| j != i)
                    .map(|j| self.d2(x, y, j))
                    .fold(f64::INFINITY, f64::min);
                gap = gap.min(second - d2);
            }
            let node = self.nodes[i];
            if node.n_children == 0 {
                return (i, gap);
            }
            start = node.first_child as usize;
            len = node.n_children as usize;
        }
    }

    /// Build the grid over `extent` (`[w, s, e, n]`, finite, non-empty).
    ///
    /// A cell gets a leaf if its four corners descend to the same leaf with every competing
    /// centroid at least [`GRID_MARGIN_M2`] farther: the difference of two squared distances is
    /// linear in the point, so its minimum over the cell is at a corner, and cells are convex.
    /// Otherwise it gets the top-level regions `t` not ruled out by a reference region `r` (the
    /// nearest to the corners on the whole): `t` is ruled out where `d²(t) − d²(r)` exceeds the
    /// margin at all four corners, so `r` is nearer than `t` everywhere in the cell.
    pub(super) fn build_grid(&mut self, e: [f64; 4]) {
        if self.n_top == 0 {
            return;
        }
        let (w_m, h_m) = (
            (e[2] - e[0]) * self.m_per_deg_lon.abs(),
            (e[3] - e[1]) * M_PER_DEG_LAT,
        );
        if !(w_m > 0.0 && h_m > 0.0) {
            return;
        }
        let longer = w_m.max(h_m);
        let nx =
            ((w_m / longer * Grid::MAX_CELLS as f64).ceil() as usize).clamp(1, Grid::MAX_CELLS);
        let ny =
            ((h_m / longer * Grid::MAX_CELLS as f64).ceil() as usize).clamp(1, Grid::MAX_CELLS);
        let n_top = self.n_top as usize;
        let leaves_fit = self.nodes.len() < Grid::CANDIDATES as usize;
        // One row of corners: per corner its exact descent and its top-level squared distances.
        let corner_row = |j: usize| {
            let lat = e[1] + (e[3] - e[1]) * j as f64 / ny as f64;
            let mut descents = Vec::with_capacity(nx + 1);
            let mut d2 = Vec::with_capacity((nx + 1) * n_top);
            for i in 0..=nx {
                let lon = e[0] + (e[2] - e[0]) * i as f64 / nx as f64;
                let (x, y) = self.project(lat, lon);
                descents.push(self.descend(x, y));
                d2.extend((0..n_top).map(|t| self.d2(x, y, t)));
            }
            (descents, d2)
        };
        let mut cell = vec![Grid::SCAN; nx * ny];
        let mut spans: Vec<(u32, u32)> = Vec::new();
        let mut candidates: Vec<u32> = Vec::new();
        let mut span_of: HashMap<Vec<u32>, u16> = HashMap::new();
        let mut set: Vec<u32> = Vec::with_capacity(n_top);
        let mut below = corner_row(0);
        for j in 0..ny {
            let above = corner_row(j + 1);
            for i in 0..nx {
                let corners = [(&below, i), (&below, i + 1), (&above, i), (&above, i + 1)];
                let descents = corners.map(|(row, i)| row.0[i]);
                let same = descents.iter().all(|&(l, _)| l == descents[0].0);
                let clear = descents.iter().all(|&(_, gap)| gap > GRID_MARGIN_M2);
                if same && clear && leaves_fit {
                    cell[j * nx + i] = descents[0].0 as u16;
                    continue;
                }
                let d2 = corners.map(|(row, i)| &row.1[i * n_top..(i + 1) * n_top]);
                let r = (0..n_top)
                    .min_by(|&a, &b| {
                        let (sa, sb) = (
                            d2.iter().map(|d| d[a]).sum::<f64>(),
                            d2.iter().map(|d| d[b]).sum::<f64>(),
                        );
                        sa.total_cmp(&sb)
                    })
                    .unwrap_or(0);
                set.clear();
                set.extend(
                    (0..n_top)
                        .filter(|&t| t == r || d2.iter().any(|d| d[t] - d[r] <= GRID_MARGIN_M2))
                        .map(|t| t as u32),
                );
                let next = spans.len();
                if let Some(&k) = span_of.get(&set) {
                    cell[j * nx + i] = Grid::CANDIDATES | k;
                } else if next < (Grid::SCAN & !Grid::CANDIDATES) as usize {
                    spans.push((candidates.len() as u32, set.len() as u32));
                    candidates.extend_from_slice(&set);
                    span_of.insert(set.clone(), next as u16);
                    cell[j * nx + i] = Grid::CANDIDATES | next as u16;
                }
                // else: more distinct sets than the encoding holds; the cell scans.
            }
            below = above;
        }
        self.grid = Grid {
            west: e[0],
            south: e[1],
            per_deg_lon: nx as f64 / (e[2] - e[0]),
            per_deg_lat: ny as f64 / (e[3] - e[1]),
            nx,
            ny,
            cell,
            spans,
            candidates,
        };
    }
}

/// Lay out one city's regions as a tree with contiguous siblings (breadth-first).
pub(super) fn build_city(
    city: &crate::map::City,
    vocab_index: &HashMap<String, usize>,
) -> CityIndex {
    let lat0 = city.origin.lat;
    let lon0 = city.origin.lon;
    let m_per_deg_lon = M_PER_DEG_LAT * lat0.to_radians().cos();

    // Regions that can be returned: id in the vocabulary, finite centroid.
    let usable: Vec<usize> = city
        .regions
        .iter()
        .enumerate()
        .filter(|(_, r)| vocab_index.contains_key(&r.id) && r.centroid.is_finite())
        .map(|(i, _)| i)
        .collect();
    let id_to_pos: HashMap<&str, usize> = usable
        .iter()
        .map(|&i| (city.regions[i].id.as_str(), i))
        .collect();
    // children[i]: indices (into city.regions) of region i's usable children, in map order.
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); city.regions.len()];
    let mut top = Vec::new();
    for &i in &usable {
        match &city.regions[i].parent {
            None => top.push(i),
            Some(p) => {
                // A self-parented region would loop forever; treat it, like an orphan, as unusable.
                if let Some(&pi) = id_to_pos.get(p.as_str()) {
                    if pi != i {
                        children[pi].push(i);
                    }
                }
            }
        }
    }

    let mut index = CityIndex {
        proj: LocalProjection::new(city.origin),
        m_per_deg_lon,
        xs: Vec::new(),
        ys: Vec::new(),
        nodes: Vec::new(),
        n_top: 0,
        regions: Vec::new(),
        grid: Grid::default(),
    };
    if !(lat0.is_finite() && lon0.is_finite()) {
        return index;
    }
    // Breadth-first: a level's siblings are pushed together, then their children get ranges later.
    // `visited` guards against parent cycles in a malformed map. A node is (region, position):
    // its centroid, or one of its sites. The top level holds every top-level region's centroid,
    // then their sites (`lookup_positions`), so a region of several centroids answers wherever
    // one of them is nearest (the map allows sites only on regions without refinements: leaves).
    let mut visited = vec![false; city.regions.len()];
    for &i in &top {
        visited[i] = true;
    }
    let top_regions: Vec<&crate::map::Region> = top.iter().map(|&i| &city.regions[i]).collect();
    let mut layout: Vec<(usize, LatLon)> = super::lookup_positions(&top_regions)
        .into_iter()
        .map(|(k, at)| (top[k], at))
        .collect();
    let n_top = layout.len();
    let mut head = 0;
    let mut nodes: Vec<Node> = Vec::new();
    while head < layout.len() {
        let (i, _) = layout[head];
        let first = layout.len();
        if head < top.len() || head >= n_top {
            for &c in &children[i] {
                if !visited[c] {
                    visited[c] = true;
                    layout.push((c, city.regions[c].centroid));
                }
            }
        }
        nodes.push(Node {
            vocab: vocab_index[&city.regions[i].id],
            first_child: first as u32,
            n_children: (layout.len() - first) as u32,
        });
        head += 1;
    }
    for &(_, at) in &layout {
        let (x, y) = index.project(at.lat, at.lon);
        index.xs.push(x);
        index.ys.push(y);
    }
    index.nodes = nodes;
    index.n_top = n_top as u32;
    let mut in_tree: Vec<usize> = layout.iter().map(|&(i, _)| i).collect();
    in_tree.sort_unstable();
    in_tree.dedup();
    index.regions = in_tree
        .into_iter()
        .map(|i| vocab_index[&city.regions[i].id])
        .collect();
    index
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lookup::RegionIndex;
    use crate::map::{LatLon, Region, RegionMap};
    use rand::{Rng, SeedableRng};

    /// The grid fast path answers exactly what the exact descent answers, and labels most cells.
    #[test]
    fn grid_agrees_with_the_exact_descent() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(4);
        let mut map = RegionMap::example();
        let e = map.cities[0].extent;
        let point = |rng: &mut rand_xoshiro::Xoshiro256PlusPlus| LatLon {
            lat: rng.gen_range(e.south..e.north),
            lon: rng.gen_range(e.west..e.east),
        };
        let mut regions: Vec<Region> = (0..10)
            .map(|i| Region {
                id: format!("MIA-{i}"),
                parent: None,
                centroid: point(&mut rng),
                points: 1,
                sites: Vec::new(),
            })
            .collect();
        for j in 0..3 {
            regions.push(Region {
                id: format!("MIA-4.{j}"),
                parent: Some("MIA-4".into()),
                centroid: point(&mut rng),
                points: 1,
                sites: Vec::new(),
            });
        }
        map.vocabulary = regions.iter().map(|r| r.id.clone()).collect();
        map.cities[0].regions = regions;
        let index = RegionIndex::new(&map);
        let city = &index.cities[0];
        let cells = city.grid.cell.len();
        let labelled = city
            .grid
            .cell
            .iter()
            .filter(|&&c| c < Grid::CANDIDATES)
            .count();
        assert!(labelled * 10 > cells * 8, "{labelled} of {cells}");
        assert!(!city.grid.cell.contains(&Grid::SCAN));
        let (mut via_leaf, mut via_candidates, mut compared) = (0, 0, 0);
        for _ in 0..200_000 {
            let p = point(&mut rng);
            let (x, y) = city.project(p.lat, p.lon);
            let exact = city.descend_leaf(x, y);
            match city.grid.cell(p.lat, p.lon) {
                Cell::Leaf(leaf) => {
                    assert_eq!(leaf, exact, "{p:?}");
                    via_leaf += 1;
                }
                Cell::Candidates(top) => {
                    assert!(top.windows(2).all(|w| w[0] < w[1]), "{top:?}");
                    assert_eq!(city.descend_from_candidates(x, y, top), exact, "{p:?}");
                    via_candidates += 1;
                    compared += top.len();
                }
                Cell::Scan => panic!("{p:?} is inside the grid"),
            }
            assert_eq!(
                index.lookup(p.lat, p.lon).unwrap().region,
                city.nodes[exact].vocab
            );
        }
        assert!(via_leaf > 150_000, "{via_leaf}");
        // A border cell compares a few of the 10 top-level centroids, not all of them.
        assert!(
            via_candidates > 0 && compared < 3 * via_candidates,
            "{compared} / {via_candidates}"
        );
        // Corners and edges of the extent, where the grid index is clamped or absent.
        for (lat, lon) in [
            (e.south, e.west),
            (e.north, e.east),
            (e.north, e.west),
            (e.south, e.east),
        ] {
            let (x, y) = city.project(lat, lon);
            let exact = city.nodes[city.descend_leaf(x, y)].vocab;
            assert_eq!(index.lookup(lat, lon).unwrap().region, exact);
        }
    }
}
