"""The ``patchwork`` variant's world: each city one street grid cut into touching patches, each of
one neighbourhood type, crossed by the drives (the rules are in ``PATCHWORK.md``; keep them in step).

Why: in the other variants a city's three neighbourhoods are three squares kilometres apart and a
drive stays in one, so K-means with K = 3 over the GPS traces finds them exactly and no region map
can do better. Real neighbourhoods come in many patches of unequal size that touch, traces run
across their borders, and trace density follows the traffic, not the rules. Here:

- the grid: ``2 N + 1`` × ``2 N + 1`` intersections at the city centre (N = 16: 3.84 km a side),
  the hidden variant's street layout and look everywhere, one stop-line distance everywhere;
- the patches: a guillotine partition of the intersections into 6-12 rectangles of unequal size;
  every type on at least two patches, no two touching patches of one type; a position is in the
  patch of its nearest intersection (borders cross the middle of the blocks);
- the driver: the speed law of the patch the car is in (norm, acceleration), braking before a
  slower patch as for a speed-limit sign; each intersection's rules are its patch's;
- the traffic: drives start from a density of three hot spots and a uniform floor, drawn apart
  from the types, so where the traces are dense says nothing about the rules.

The layout and the hot spots are a function of the city alone (its code), not of ``--seed``: the
seed draws the drives through the same city.

>>> from anyd_bench.cities import load_cities
>>> table = load_cities()
>>> w = PatchworkWorld(table["PIT"], table)
>>> 6 <= len(w.patches) <= 12, sorted({p.rules.name for p in w.patches}) == sorted(TYPES)
(True, True)
>>> sum(p.nodes for p in w.patch_info) == (2 * w.grid.half + 1) ** 2
True
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from .behaviour import CityRules, Manoeuvres
from .cities import City
from .scene import DIRS, Area, CityWorld, Route, city_key

PATCHWORK_VERSION = 1
"""Bump with any change to the rules below (and to ``PATCHWORK.md``): the layout is part of the data."""
TYPES = ("downtown", "residential", "highway")
"""The neighbourhood types: the hidden variant's three areas, with their rules (``behaviour``)."""
HALF_NODES = 12
"""Intersections from the centre to the grid's edge (the grid is 2 N + 1 intersections a side)."""
MIN_HALF_NODES = 8
"""The grid shrinks toward this when the city's extent cannot hold it (``CityWorld._fits``)."""
PATCHES = (6, 12)
"""Patches per city, drawn uniformly between these (inclusive)."""
MIN_SIDE = 4
"""Intersections a patch has at least along each side (4 blocks, 480 m)."""
MIN_PER_TYPE = 2
"""Patches each type has at least: the types repeat across patches."""
ASSIGN_TRIES = 5000
"""Random type assignments tried per partition before a new partition is drawn."""
HOT_SPOTS = 3
FLOOR = 0.3
"""Share of drives that start anywhere (uniform over the inner intersections); the rest start
near one of ``HOT_SPOTS`` traffic hot spots."""
SPOT_SIGMA_M = (400.0, 900.0)
SPOT_SPREAD = 0.7
"""Hot-spot centres lie uniformly in the inner ``SPOT_SPREAD`` of the grid's half-size."""
TRACE_DRIVES = 150
"""Default extra 60 s trace-only drives per city (``generate --trace-drives``), the same number in
every city: public traces exist for every city; the labelled frames are what is scarce."""


@dataclass(frozen=True)
class PatchInfo:
    """One patch: its index, type and intersections ``i0..i1`` × ``j0..j1`` (inclusive, grid
    indices from the centre)."""

    index: int
    type: str
    i0: int
    i1: int
    j0: int
    j1: int

    @property
    def nodes(self) -> int:
        return (self.i1 - self.i0 + 1) * (self.j1 - self.j0 + 1)


@dataclass(frozen=True, eq=False)
class PatchGrid(Area):
    """The city's one street grid, as the ``Area`` a drive and the renderer see: the look (block,
    lanes, lights, parked cars, stop lines) is the same everywhere, the rules answer per
    intersection (``at_node``) and per stretch of road (``speed_law``)."""

    half: int = 0
    patch_of: np.ndarray = field(default=None, repr=False)  # [2N+1, 2N+1] patch index per intersection
    patches: tuple = ()  # one Area per patch: its type's rules, the grid's look
    spots: tuple = ()  # (x, y, sigma, cumulative weight) per hot spot
    exits: dict = field(default_factory=dict, repr=False)  # (patch, kind) -> (path length, exit along out)

    def patch_index(self, node) -> int:
        n = self.half
        return int(self.patch_of[min(max(int(node[0]), -n), n) + n, min(max(int(node[1]), -n), n) + n])

    def at_node(self, node) -> Area:
        return self.patches[self.patch_index(node)]

    def start_node(self, rng: np.random.Generator) -> tuple:
        """An intersection from the traffic density: uniform with probability ``FLOOR``, else near
        a hot spot (a normal draw around its centre, rounded to the grid)."""
        n, b = self.half, self.rules.block_m
        if rng.random() < FLOOR:
            return (int(rng.integers(-n + 1, n)), int(rng.integers(-n + 1, n)))
        u = rng.random()
        x, y, sigma, _ = next(s for s in self.spots if u < s[3])
        i = round((x + sigma * rng.standard_normal()) / b)
        j = round((y + sigma * rng.standard_normal()) / b)
        return (min(max(i, -n + 1), n - 1), min(max(j, -n + 1), n - 1))

    def speed_law(self, route: Route, k: int, kind: str, s: float) -> tuple:
        """The patch the car is in at ``s``, and the patch borders ahead on the path that takes
        ``kind`` at crossing ``k``. A border lies halfway between two intersections: ``so - b/2``
        past the stop line of the one ahead on the route; on another command's path, ``b/2 - e``
        past the manoeuvre's exit (``e``: how far past the intersection's centre it exits)."""
        b, so = self.rules.block_m, self.geo.stop_offset
        cr = route.crossings
        if k == 0:
            first = cr[0]
            back = (first.node[0] - int(DIRS[first.in_dir][0]), first.node[1] - int(DIRS[first.in_dir][1]))
            borders = [(-math.inf, self.patch_index(back))]
        else:
            borders = []
        for c in cr[max(0, k - 1):k + 1]:
            borders.append((c.s_stop + so - b / 2, self.patch_index(c.node)))
        c = cr[k]
        if kind == c.kind:
            borders.extend((c2.s_stop + so - b / 2, self.patch_index(c2.node)) for c2 in cr[k + 1:])
        else:  # the path of another command: the manoeuvre, then 150 m straight on (Drive._path)
            length, e = self.exits[(self.patch_index(c.node), kind)]
            out = DIRS[route.out_dir(c.in_dir, kind)]
            for t in (1, 2):
                node = (c.node[0] + t * int(out[0]), c.node[1] + t * int(out[1]))
                borders.append((c.s_stop + length + b / 2 - e + (t - 1) * b, self.patch_index(node)))
        here = borders[0][1]
        ahead = []
        for zs, p in borders:
            if zs <= s:
                here = p
            elif p != (ahead[-1][1] if ahead else here) and zs - s < 300.0:
                ahead.append((zs, p))
        law = self.patches[here].rules
        return law.speed_norm, law.accel_factor, tuple(
            (zs, self.patches[p].rules.speed_norm, self.patches[p].rules.accel_factor) for zs, p in ahead)


def _exit(m) -> tuple:
    """A manoeuvre's path length from the stop line, and how far past the crossing's centre, along
    its exit heading, it ends (the same in a mirrored, left-hand frame)."""
    length = float(np.sum(np.hypot(*np.diff(m.points, axis=0).T)))
    end = m.points[-1]
    return length, float(end[0] * m.exit_heading[0] + end[1] * m.exit_heading[1])


def partition(rng: np.random.Generator, half: int, n_patches: int) -> list[tuple]:
    """A guillotine partition of the intersections ``-half..half`` squared into ``n_patches``
    rectangles ``(i0, i1, j0, j1)`` (inclusive): the rectangle to cut is drawn in proportion to its
    intersections among those at least ``2 MIN_SIDE`` long, and cut across its longer side (a
    square: either, by a coin) at a uniform place leaving ``MIN_SIDE`` on each side.

    >>> rects = partition(np.random.default_rng(0), 16, 9)
    >>> len(rects), sum((r[1] - r[0] + 1) * (r[3] - r[2] + 1) for r in rects)
    (9, 1089)
    """
    rects = [(-half, half, -half, half)]
    while len(rects) < n_patches:
        sides = [(r[1] - r[0] + 1, r[3] - r[2] + 1) for r in rects]
        ok = [i for i, (w, h) in enumerate(sides) if max(w, h) >= 2 * MIN_SIDE]
        if not ok:
            break
        weights = np.array([sides[i][0] * sides[i][1] for i in ok], float)
        i = ok[int(rng.choice(len(ok), p=weights / weights.sum()))]
        (i0, i1, j0, j1), (w, h) = rects[i], sides[i]
        along_i = w > h or (w == h and rng.random() < 0.5)
        if along_i and w < 2 * MIN_SIDE:
            along_i = False
        if not along_i and h < 2 * MIN_SIDE:
            along_i = True
        length = w if along_i else h
        cut = int(rng.integers(MIN_SIDE, length - MIN_SIDE + 1))  # the first part's intersections
        if along_i:
            parts = [(i0, i0 + cut - 1, j0, j1), (i0 + cut, i1, j0, j1)]
        else:
            parts = [(i0, i1, j0, j0 + cut - 1), (i0, i1, j0 + cut, j1)]
        rects[i:i + 1] = parts
    return rects


def touching(a: tuple, b: tuple) -> bool:
    """Whether two rectangles of intersections share a border (a stretch of it, not a corner).

    >>> touching((0, 4, 0, 4), (5, 9, 2, 8)), touching((0, 4, 0, 4), (5, 9, 5, 9))
    (True, False)
    """
    def overlap(a0, a1, b0, b1):
        return min(a1, b1) >= max(a0, b0)

    return ((a[1] + 1 == b[0] or b[1] + 1 == a[0]) and overlap(a[2], a[3], b[2], b[3])) or \
        ((a[3] + 1 == b[2] or b[3] + 1 == a[2]) and overlap(a[0], a[1], b[0], b[1]))


def layout(code: str, half: int) -> list[PatchInfo]:
    """The patches of city ``code`` on a grid of ``half``: the partition, then types drawn uniformly
    among the assignments that give every type ``MIN_PER_TYPE`` patches and touching patches
    different types (rejection sampling; after ``ASSIGN_TRIES`` misses, a new partition)."""
    rng = np.random.default_rng([city_key(code), PATCHWORK_VERSION, 1])
    while True:
        rects = partition(rng, half, int(rng.integers(PATCHES[0], PATCHES[1] + 1)))
        pairs = [(a, b) for a in range(len(rects)) for b in range(a + 1, len(rects)) if touching(rects[a], rects[b])]
        for _ in range(ASSIGN_TRIES):
            types = rng.integers(len(TYPES), size=len(rects))
            if min(np.bincount(types, minlength=len(TYPES))) < MIN_PER_TYPE:
                continue
            if any(types[a] == types[b] for a, b in pairs):
                continue
            return [PatchInfo(i, TYPES[t], *r) for i, (t, r) in enumerate(zip(types, rects))]


def hot_spots(code: str, half_m: float) -> tuple:
    """``(x, y, sigma, cumulative weight)`` of the city's traffic hot spots: a stream of their own,
    drawn without looking at the patches."""
    rng = np.random.default_rng([city_key(code), PATCHWORK_VERSION, 2])
    xy = rng.uniform(-SPOT_SPREAD * half_m, SPOT_SPREAD * half_m, (HOT_SPOTS, 2))
    sigma = rng.uniform(*SPOT_SIGMA_M, HOT_SPOTS)
    weight = np.cumsum(rng.dirichlet(np.ones(HOT_SPOTS)))
    weight[-1] = 1.0 + 1e-12  # every u < 1 finds a spot
    return tuple((float(x), float(y), float(s), float(w)) for (x, y), s, w in zip(xy, sigma, weight))


class PatchworkWorld(CityWorld):
    """One city of the patchwork variant: ``grid`` (the drives' ``Area``), ``patches`` (one
    ``Area`` per patch, also ``areas``) and ``patch_info`` (``PatchInfo`` per patch)."""

    variant = "patchwork"

    def __init__(self, city: City, table: dict[str, City], rules: CityRules | None = None, look: str | None = None):
        super().__init__(city, table, rules, variant="patchwork", look=look)

    def _place(self, table) -> tuple:
        r = self.rules
        by_type = {a.name: a for a in r.areas}
        look = by_type["residential"]  # the hidden variant's layout and look: the same in every area
        b = look.block_m
        half = HALF_NODES
        while not self._fits(table, 0.0, 0.0, half * b + 100.0):
            half -= 1
            if half < MIN_HALF_NODES:
                raise ValueError(f"city {self.city.code}: no room inside its extent for a patchwork street grid")
        geos = {t: Manoeuvres(look.lane_w, r.near_radius * a.radius_scale, r.far_radius * a.radius_scale)
                for t, a in by_type.items()}
        so = max(g.stop_offset for g in geos.values())  # one stop-line distance: the look is the same
        geos = {t: Manoeuvres(g.lane_w, g.near_radius, g.far_radius, min_stop_offset=so) for t, g in geos.items()}
        key = zlib.crc32(f"{self.city.code}:patchwork".encode())  # lights and parked cars: one grid
        self.patch_info = layout(self.city.code, half)
        patches = tuple(Area(p.index, by_type[p.type], (0.0, 0.0), geos[p.type], r.side, key) for p in self.patch_info)
        patch_of = np.empty((2 * half + 1, 2 * half + 1), np.int16)
        for p in self.patch_info:
            patch_of[p.i0 + half:p.i1 + half + 1, p.j0 + half:p.j1 + half + 1] = p.index
        exits = {(p.index, kind): _exit(a.geo.kinds[kind]) for p, a in zip(self.patch_info, patches)
                 for kind in ("straight", "near", "far")}
        grid_rules = dataclasses.replace(look, name="grid", speed_norm=math.nan, accel_factor=math.nan,
                                         drive_share=1.0, half_size_m=half * b, distance_m=0.0)
        self.grid = PatchGrid(-1, grid_rules, (0.0, 0.0), Manoeuvres(look.lane_w, r.near_radius, r.far_radius,
                                                                     min_stop_offset=so),
                              r.side, key, half=half, patch_of=patch_of, patches=patches,
                              spots=hot_spots(self.city.code, half * b), exits=exits)
        self.patches = patches
        return patches

    def drive_area(self, seed: int, index: int) -> Area:
        return self.grid

    def place_of(self, xy) -> tuple[int, str]:
        """The patch (index, type) of a city-local position: that of its nearest intersection."""
        b = self.grid.rules.block_m
        p = self.grid.patch_index((round(xy[0] / b), round(xy[1] / b)))
        return p, self.patches[p].rules.name

    def rules_summary(self) -> dict:
        """``dataset.json``'s ``rules`` entry: the types' rules and the patches."""
        r = self.rules
        types = {}
        for a in r.areas:
            g = next(p.geo for p in self.patches if p.rules.name == a.name)  # every type has patches
            types[a.name] = {"speed_norm_mps": a.speed_norm, "accel_mps2": round(r.accel * a.accel_factor, 3),
                             "turn_on_red": r.turn_on_red if a.turn_on_red is None else a.turn_on_red,
                             "near_side_turn_radius_m": round(g.near_radius, 3),
                             "far_side_turn_radius_m": round(g.far_radius, 3),
                             "stop_before_turn": a.stop_before_turn or r.stop_before_turn,
                             "all_way_stop": a.all_way_stop, "yellow_go": a.yellow_go or r.yellow_go}
        b = self.grid.rules.block_m
        patches = []
        for p in self.patch_info:
            south, west = self.city.to_latlon((p.i0 - 0.5) * b, (p.j0 - 0.5) * b)
            north, east = self.city.to_latlon((p.i1 + 0.5) * b, (p.j1 + 0.5) * b)
            patches.append({"index": p.index, "type": p.type, "i": [p.i0, p.i1], "j": [p.j0, p.j1],
                            "intersections": p.nodes,
                            "bbox": {"west": round(float(west), 6), "south": round(float(south), 6),
                                     "east": round(float(east), 6), "north": round(float(north), 6)}})
        return {"driving_side": "right" if r.side > 0 else "left", "turn_on_red": r.turn_on_red,
                "near_side_turn_radius_m": r.near_radius, "far_side_turn_radius_m": r.far_radius,
                "accel_mps2": r.accel, "block_m": b, "half_nodes": self.grid.half,
                "stop_line_m": round(self.grid.geo.stop_offset, 3), "types": types, "patches": patches,
                "hot_spots": [{"x_m": round(x, 1), "y_m": round(y, 1), "sigma_m": round(s, 1)}
                              for x, y, s, _ in self.grid.spots]}
