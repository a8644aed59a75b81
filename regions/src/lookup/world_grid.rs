//! Which cities can contain a point: a 1° grid over the globe that names, per cell, the city
//! whose extent meets the cell, and where several do, an 8 × 8 grid of 1/8° sub-cells that names
//! them per sub-cell. A lookup then tests one extent, and several only where extents overlap or
//! nearly touch (neighbouring cities such as San Francisco and Palo Alto); a point far from every
//! city stops at one read.

/// Sub-cells per degree (and per cell along each axis).
const FINE: u32 = 8;
/// Cells of the globe (1°).
const NX: usize = 360;
const NY: usize = 180;

/// The cities of one cell or sub-cell.
pub(super) enum Cities<'a> {
    None,
    One(usize),
    /// Ascending: the order of the full scan, so overlapping extents break ties as it does.
    Many(&'a [u32]),
}

#[derive(Debug, Clone)]
pub(super) struct WorldGrid {
    /// Row-major `NY × NX`: [`WorldGrid::NONE`], a city index, or `MANY | offset` of the cell's
    /// 8 × 8 sub-cells in `sub`.
    cell: Vec<u32>,
    /// Sub-cells, row-major per cell: `NONE`, a city index, or `MANY | offset` into `lists`.
    sub: Vec<u32>,
    /// Per many-city sub-cell: its length, then its city indices, ascending.
    lists: Vec<u32>,
}

impl WorldGrid {
    const MANY: u32 = 1 << 31;
    /// Below `MANY`, so one test tells a city (or none) from a list.
    const NONE: u32 = Self::MANY - 1;

    /// The grid of the city extents `[w, s, e, n]`; an empty one (`w > e` or `s > n`, or NaN)
    /// is in no cell. Cities from 2³¹ − 1 on are left out (they could not be named).
    pub(super) fn new(extents: impl Iterator<Item = [f64; 4]>) -> Self {
        // Per city, its sub-cell columns and rows [i0, i1] × [j0, j1]. A valid point in the extent
        // lies in the extent clipped to the globe, and its (sub-)cell index is a monotone
        // function of the coordinate, so it falls between the clipped corners' indices.
        let mut ranges: Vec<(u32, [u32; 4])> = Vec::new();
        for (city, [w, s, e, n]) in extents.enumerate() {
            // Empty or NaN (before clipping: `max` would replace a NaN), or beyond the globe.
            if !(w <= e && s <= n) || city >= Self::NONE as usize {
                continue;
            }
            let (w, e) = (w.max(-180.0), e.min(180.0));
            let (s, n) = (s.max(-90.0), n.min(90.0));
            if !(w <= e && s <= n) {
                continue;
            }
            ranges.push((city as u32, [col(w), row(s), col(e), row(n)]));
        }
        let mut cities_of: Vec<Vec<u32>> = vec![Vec::new(); NX * NY];
        for &(city, [i0, j0, i1, j1]) in &ranges {
            for j in j0 / FINE..=j1 / FINE {
                for i in i0 / FINE..=i1 / FINE {
                    // Ascending: `ranges` is in map order.
                    cities_of[j as usize * NX + i as usize].push(city);
                }
            }
        }
        let mut grid = WorldGrid {
            cell: vec![Self::NONE; NX * NY],
            sub: Vec::new(),
            lists: Vec::new(),
        };
        let mut in_sub: Vec<u32> = Vec::new();
        for (c, cities) in cities_of.iter().enumerate() {
            match cities[..] {
                [] => {}
                [one] => grid.cell[c] = one,
                _ => {
                    grid.cell[c] = Self::MANY | grid.sub.len() as u32;
                    let (ci, cj) = ((c % NX) as u32 * FINE, (c / NX) as u32 * FINE);
                    for b in 0..FINE {
                        for a in 0..FINE {
                            let (i, j) = (ci + a, cj + b);
                            in_sub.clear();
                            in_sub.extend(cities.iter().copied().filter(|&city| {
                                let [i0, j0, i1, j1] =
                                    ranges[ranges.partition_point(|r| r.0 < city)].1;
                                (i0..=i1).contains(&i) && (j0..=j1).contains(&j)
                            }));
                            let entry = grid.entry(&in_sub);
                            grid.sub.push(entry);
                        }
                    }
                }
            }
        }
        grid
    }

    /// The entry naming `cities` (ascending): NONE, the one city, or a new list.
    fn entry(&mut self, cities: &[u32]) -> u32 {
        match cities {
            [] => Self::NONE,
            [one] => *one,
            _ => {
                let at = Self::MANY | self.lists.len() as u32;
                self.lists.push(cities.len() as u32);
                self.lists.extend_from_slice(cities);
                at
            }
        }
    }

    /// The cities whose extent meets the (sub-)cell of a valid point (`valid_lat_lon`).
    #[inline]
    pub(super) fn cities(&self, lat: f64, lon: f64) -> Cities<'_> {
        let (i, j) = (col(lon), row(lat));
        let cell = (j / FINE) as usize * NX + (i / FINE) as usize;
        let Some(&c) = self.cell.get(cell) else {
            return Cities::None;
        };
        if c & Self::MANY == 0 {
            return Self::one(c);
        }
        let at = (c & !Self::MANY) as usize + ((j % FINE) * FINE + i % FINE) as usize;
        let Some(&s) = self.sub.get(at) else {
            return Cities::None;
        };
        if s & Self::MANY == 0 {
            return Self::one(s);
        }
        let at = (s & !Self::MANY) as usize;
        let len = self.lists[at] as usize;
        Cities::Many(&self.lists[at + 1..at + 1 + len])
    }

    #[inline]
    fn one(entry: u32) -> Cities<'static> {
        if entry == Self::NONE {
            Cities::None
        } else {
            Cities::One(entry as usize)
        }
    }
}

/// Sub-cell column of a longitude in [-180, 180] (180 itself in the last column). The product
/// by 8 is exact, so the cell column (`/ 8`) is the floor of `lon + 180`.
#[inline]
fn col(lon: f64) -> u32 {
    // `as u32` saturates (NaN → 0); u32 converts in fewer instructions than usize.
    (((lon + 180.0) * FINE as f64) as u32).min(NX as u32 * FINE - 1)
}

/// Sub-cell row of a latitude in [-90, 90] (90 itself in the last row).
#[inline]
fn row(lat: f64) -> u32 {
    (((lat + 90.0) * FINE as f64) as u32).min(NY as u32 * FINE - 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cell_names_the_extents_that_meet_it_in_map_order() {
        let grid = WorldGrid::new(
            [
                [-80.5, 25.5, -80.0, 26.0],   // 0: its east edge on a cell border
                [-80.3, 25.5, -78.5, 26.0],   // 1: overlaps 0, three cells wide
                [170.0, -10.0, 180.0, -5.0],  // 2: up to the antimeridian
                [1.0, 1.0, 0.0, 2.0],         // 3: empty (west > east)
                [f64::NAN, 0.0, 1.0, 1.0],    // 4: NaN
                [181.0, 0.0, 190.0, 1.0],     // 5: east of the antimeridian
                [-200.0, 89.5, -179.5, 95.0], // 6: beyond the globe, clipped
            ]
            .into_iter(),
        );
        // The overlap, and the sub-cell of 0's east edge, name both; 0's west part only 0.
        assert!(matches!(grid.cities(25.7, -80.2), Cities::Many(&[0, 1])));
        assert!(matches!(grid.cities(25.7, -80.0), Cities::Many(&[0, 1])));
        assert!(matches!(grid.cities(25.7, -80.45), Cities::One(0)));
        // Sub-cells of a shared cell beyond every extent of it: none.
        assert!(matches!(grid.cities(25.2, -80.45), Cities::None));
        assert!(matches!(grid.cities(25.7, -78.7), Cities::One(1)));
        assert!(matches!(grid.cities(-7.0, 180.0), Cities::One(2)));
        assert!(matches!(grid.cities(1.5, 0.5), Cities::None));
        assert!(matches!(grid.cities(0.5, 0.5), Cities::None));
        assert!(matches!(grid.cities(0.5, 180.0), Cities::None));
        assert!(matches!(grid.cities(90.0, -180.0), Cities::One(6)));
        assert!(matches!(grid.cities(0.0, 0.0), Cities::None));
    }
}
