//! One city's lookup data: its regions as a tree with contiguous siblings, centroids in the
//! city's projection, and the grid that answers most points without a descent.

use std::collections::HashMap;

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

/// Leaf region (layout index) of each cell of a grid over the city extent, or [`Grid::MIXED`].
#[derive(Debug, Clone, Default)]
struct Grid {
    west: f64,
    south: f64,
    /// Grid cells per degree of longitude / latitude.
    per_deg_lon: f64,
    per_deg_lat: f64,
    nx: usize,
    ny: usize,
    /// Row-major, `ny × nx`.
    leaf: Vec<u16>,
}

impl Grid {
    const MIXED: u16 = u16::MAX;
    /// Cells along the longer side of the extent (in metres).
    const MAX_CELLS: usize = 128;
}

/// How much farther (squared metres) every competing centroid must be at a grid cell's corners
/// for the cell to be labelled: far above the rounding of squared distances (~1e-6 m² at 100 km).
pub const GRID_MARGIN_M2: f64 = 1.0;

impl CityIndex {
    #[inline]
    pub(super) fn project(&self, lat: f64, lon: f64) -> (f64, f64) {
        self.proj.to_xy(lat, lon)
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
        let leaf = match self.grid_leaf(lat, lon) {
            Some(leaf) => leaf,
            None => self.descend_leaf(x, y),
        };
        let node = self.nodes[leaf];
        let (dx, dy) = (x - self.xs[leaf], y - self.ys[leaf]);
        Some((node.vocab, (dx * dx + dy * dy).sqrt()))
    }

    /// The grid's label for a point, if its grid cell lies in one region (`None` outside the grid).
    #[inline]
    fn grid_leaf(&self, lat: f64, lon: f64) -> Option<usize> {
        let g = &self.grid;
        let fx = (lon - g.west) * g.per_deg_lon;
        let fy = (lat - g.south) * g.per_deg_lat;
        // Also false for NaN; the east/north edges themselves take the exact path.
        if !(fx >= 0.0 && fy >= 0.0 && fx < g.nx as f64 && fy < g.ny as f64) {
            return None;
        }
        let leaf = *g.leaf.get(fy as usize * g.nx + fx as usize)?;
        (leaf != Grid::MIXED).then_some(leaf as usize)
    }

    /// Exact descent: leaf layout index of the nearest centroid per level.
    #[inline]
    fn descend_leaf(&self, x: f64, y: f64) -> usize {
        let (mut start, mut len) = (0usize, self.n_top as usize);
        loop {
            let (i, _) = self.nearest(x, y, start, len);
            let node = self.nodes[i];
            if node.n_children == 0 {
                return i;
            }
            start = node.first_child as usize;
            len = node.n_children as usize;
        }
    }

    /// Exact descent with its margin: (leaf layout index, smallest gap between the best and second-best squared
    /// distance over the levels — infinite where a level has one region).
    #[inline]
    fn descend(&self, x: f64, y: f64) -> (usize, f64) {
        let (mut start, mut len) = (0usize, self.n_top as usize);
        let mut gap = f64::INFINITY;
        loop {
            let (i, d2) = self.nearest(x, y, start, len);
            if len > 1 {
                let second = (start..start + len)
                    .filter(|&j| j != i)
                    .map(|j| (x - self.xs[j]).powi(2) + (y - self.ys[j]).powi(2))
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

    /// Label the grid over `extent` (`[w, s, e, n]`, finite, non-empty).
    pub(super) fn build_grid(&mut self, e: [f64; 4]) {
        if self.n_top == 0 || self.nodes.len() >= Grid::MIXED as usize {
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
        // Corner (i, j) of the grid, descended exactly.
        let corner = |i: usize, j: usize| {
            let lon = e[0] + (e[2] - e[0]) * i as f64 / nx as f64;
            let lat = e[1] + (e[3] - e[1]) * j as f64 / ny as f64;
            let (x, y) = self.project(lat, lon);
            self.descend(x, y)
        };
        let corners: Vec<(usize, f64)> = (0..=ny)
            .flat_map(|j| (0..=nx).map(move |i| (i, j)))
            .map(|(i, j)| corner(i, j))
            .collect();
        let at = |i: usize, j: usize| corners[j * (nx + 1) + i];
        let mut leaf = vec![Grid::MIXED; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let c = [at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1)];
                let same = c.iter().all(|&(l, _)| l == c[0].0);
                let clear = c.iter().all(|&(_, gap)| gap > GRID_MARGIN_M2);
                if same && clear {
                    leaf[j * nx + i] = c[0].0 as u16;
                }
            }
        }
        self.grid = Grid {
            west: e[0],
            south: e[1],
            per_deg_lon: nx as f64 / (e[2] - e[0]),
            per_deg_lat: ny as f64 / (e[3] - e[1]),
            nx,
            ny,
            leaf,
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
        .filter(|(_, r)| {
            vocab_index.contains_key(&r.id)
                && r.centroid.lat.is_finite()
                && r.centroid.lon.is_finite()
        })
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
    // `visited` guards against parent cycles in a malformed map.
    let mut visited = vec![false; city.regions.len()];
    let mut layout: Vec<usize> = Vec::new();
    for &i in &top {
        visited[i] = true;
        layout.push(i);
    }
    let mut head = 0;
    let mut nodes: Vec<Node> = Vec::new();
    while head < layout.len() {
        let i = layout[head];
        let first = layout.len();
        for &c in &children[i] {
            if !visited[c] {
                visited[c] = true;
                layout.push(c);
            }
        }
        nodes.push(Node {
            vocab: vocab_index[&city.regions[i].id],
            first_child: first as u32,
            n_children: (layout.len() - first) as u32,
        });
        head += 1;
    }
    for &i in &layout {
        let (x, y) = index.project(city.regions[i].centroid.lat, city.regions[i].centroid.lon);
        index.xs.push(x);
        index.ys.push(y);
    }
    index.nodes = nodes;
    index.n_top = top.len() as u32;
    let mut in_tree: Vec<usize> = layout.clone();
    in_tree.sort_unstable();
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
            })
            .collect();
        for j in 0..3 {
            regions.push(Region {
                id: format!("MIA-4.{j}"),
                parent: Some("MIA-4".into()),
                centroid: point(&mut rng),
                points: 1,
            });
        }
        map.vocabulary = regions.iter().map(|r| r.id.clone()).collect();
        map.cities[0].regions = regions;
        let index = RegionIndex::new(&map);
        let city = &index.cities[0];
        let labelled = city.grid.leaf.iter().filter(|&&l| l != Grid::MIXED).count();
        assert!(
            labelled * 10 > city.grid.leaf.len() * 8,
            "{labelled} of {}",
            city.grid.leaf.len()
        );
        let mut via_grid = 0;
        for _ in 0..200_000 {
            let p = point(&mut rng);
            let (x, y) = city.project(p.lat, p.lon);
            let exact = city.descend_leaf(x, y);
            if let Some(leaf) = city.grid_leaf(p.lat, p.lon) {
                assert_eq!(leaf, exact, "{p:?}");
                via_grid += 1;
            }
            assert_eq!(
                index.lookup(p.lat, p.lon).unwrap().region,
                city.nodes[exact].vocab
            );
        }
        assert!(via_grid > 150_000, "{via_grid}");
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
