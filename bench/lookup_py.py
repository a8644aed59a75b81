"""`anyd` (the Python package) against the lookups a Python user would reach for, on the same NumPy
points, side by side in one process, one thread each: prints each rate and the ratios.

- ``anyd``: ``RegionMap.lookup_many(lat, lon)`` (float64 arrays in, int64/float64 arrays out; the
  extent test, nearest centroid, refinements and "no region" included), and with ``.ids`` read
  (the object array of region ids, a NumPy ``take``) for what that costs on top.
- scipy ``cKDTree``: one tree over the map's centroids as unit vectors on the sphere, one batch
  query of all points (``workers=1``) including the lat/lon → unit vector conversion — the
  nearest centroid anywhere, without extents or "no region": less than the lookup does (the
  agreement on points inside a city is printed).
- h3-py ``latlng_to_cell`` (resolution 9): a hexagon cell per point, a different question (no
  map), called once per point as h3-py 4 has no vectorised form; the str API users see first and
  the faster int API.

Points: ``N`` (default 1 M) from a fixed seed, 90 % uniform over a random city's extent, 10 %
anywhere on Earth (the mix of ``bench/benches/lookup.rs``). Each timing is the best of
``--repeat`` runs (h3: of ``max(1, repeat // 2)``), in wall-clock time; the CPU time of the same
runs (``time.thread_time``) is printed beside it for anyd and cKDTree, as on a machine shared with
other work the wall clock also counts the time the process waited for the core.

    python bench/lookup_py.py [--map data/regions.json] [--n 1000000] [--repeat 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def points(region_map, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    extents = np.array([c.extent for c in region_map.cities.values()])  # west, south, east, north
    which = rng.integers(0, len(extents), n)
    e = extents[which]
    lat = rng.uniform(e[:, 1], e[:, 3])
    lon = rng.uniform(e[:, 0], e[:, 2])
    anywhere = rng.random(n) < 0.1
    lat[anywhere] = rng.uniform(-90, 90, anywhere.sum())
    lon[anywhere] = rng.uniform(-180, 180, anywhere.sum())
    return lat, lon


def unit_vectors(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    la, lo = np.radians(lat), np.radians(lon)
    c = np.cos(la)
    return np.column_stack((c * np.cos(lo), c * np.sin(lo), np.sin(la)))


def best_of(repeat: int, fn) -> tuple[float, float, object]:
    """(best wall-clock time, best CPU time of this thread, the last result) over `repeat` runs."""
    walls, cpus, out = [], [], None
    for _ in range(repeat):
        start, cpu = time.perf_counter(), time.thread_time()
        out = fn()
        cpus.append(time.thread_time() - cpu)
        walls.append(time.perf_counter() - start)
    return min(walls), min(cpus), out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", type=Path, default=REPO / "data" / "regions.json")
    p.add_argument("--n", type=int, default=1_000_000)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--h3-resolution", type=int, default=9)
    p.add_argument("--json", action="store_true", help="also print one JSON object (last line)")
    args = p.parse_args()

    import anyd
    import h3
    import h3.api.basic_int as h3_int
    from scipy.spatial import cKDTree

    m = anyd.RegionMap.open(args.map)
    lat, lon = points(m, args.n)
    n = len(lat)

    t_anyd, c_anyd, hits = best_of(args.repeat, lambda: m.lookup_many(lat, lon))
    t_ids, _, _ = best_of(args.repeat, lambda: m.lookup_many(lat, lon).ids)

    # cKDTree over the regions a lookup can return (leaves: regions without children), vocabulary order
    leaves = [r for c in m.cities.values() for r in c.regions if not any(x.parent == r.id for x in c.regions)]
    tree = cKDTree(unit_vectors(np.array([r.lat for r in leaves]), np.array([r.lon for r in leaves])))
    leaf_index = np.array([r.index for r in leaves])
    t_tree, c_tree, (_, nearest) = best_of(args.repeat, lambda: tree.query(unit_vectors(lat, lon), k=1, workers=1))
    inside = hits.index >= 0
    agreement = float((leaf_index[nearest[inside]] == hits.index[inside]).mean()) if inside.any() else float("nan")

    res = args.h3_resolution
    h3_repeat = max(1, args.repeat // 2)
    pairs = list(zip(lat.tolist(), lon.tolist()))
    t_h3, _, _ = best_of(h3_repeat, lambda: [h3.latlng_to_cell(a, b, res) for a, b in pairs])
    t_h3_int, _, _ = best_of(h3_repeat, lambda: [h3_int.latlng_to_cell(a, b, res) for a, b in pairs])

    rate = {k: n / t for k, t in [("anyd", t_anyd), ("anyd_ids", t_ids), ("ckdtree", t_tree), ("h3_str", t_h3), ("h3_int", t_h3_int)]}
    cpu_rate = {"anyd": n / c_anyd, "ckdtree": n / c_tree}
    print(f"{n:,} points ({inside.mean():.1%} in a city) on {args.map.name} ({m.version[:19]}…, {len(leaves)} regions); "
          f"anyd {anyd.__version__} built in the {anyd.BUILD_PROFILE} profile; one thread each, best of {args.repeat}")
    rows = [
        ("anyd RegionMap.lookup_many", f"{rate['anyd'] / 1e6:8.2f} M points/s ({t_anyd / n * 1e9:6.1f} ns each; "
                                       f"CPU time {cpu_rate['anyd'] / 1e6:.2f} M points/s)"),
        ("anyd lookup_many + .ids", f"{rate['anyd_ids'] / 1e6:8.2f} M points/s"),
        ("scipy cKDTree.query (batch)", f"{rate['ckdtree'] / 1e6:8.2f} M points/s (CPU time {cpu_rate['ckdtree'] / 1e6:.2f} M points/s)"),
        (f"h3 latlng_to_cell (str, res {res})", f"{rate['h3_str'] / 1e6:8.2f} M points/s (a Python loop: h3-py has no vectorised form)"),
        (f"h3 latlng_to_cell (int, res {res})", f"{rate['h3_int'] / 1e6:8.2f} M points/s"),
        ("ratio anyd / cKDTree", f"{rate['anyd'] / rate['ckdtree']:8.2f}x   (target >= 10x; CPU time "
                                 f"{cpu_rate['anyd'] / cpu_rate['ckdtree']:.2f}x)"),
        ("ratio anyd / h3 (str)", f"{rate['anyd'] / rate['h3_str']:8.2f}x"),
        ("ratio anyd / h3 (int)", f"{rate['anyd'] / rate['h3_int']:8.2f}x"),
    ]
    for label, value in rows:
        print(f"{label:<34} : {value}")
    print(f"same region as cKDTree's nearest centroid on in-city points: {agreement:.4f}")
    if args.json:
        print(json.dumps({"points": n, "map": str(args.map), "version": m.version, "build_profile": anyd.BUILD_PROFILE,
                          "points_per_s": rate, "points_per_cpu_s": cpu_rate, "agreement_inside": agreement}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
