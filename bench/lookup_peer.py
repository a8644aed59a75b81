"""Peer for `bench/benches/lookup.rs`: scipy cKDTree nearest-centroid queries of the same points.

Reads what the Rust bench wrote (little-endian f64 (lat, lon) pairs): `points.f64` (1 M query
points), `centroids.f64` (11 cities x K=10, in vocabulary order) and `answers.i64` (the Rust
lookup's vocabulary index per point, -1 = no region). Builds one cKDTree over the centroids as
unit vectors on the sphere and times a single batch query of all points on one core
(`workers=1`), including the lat/lon -> unit-vector conversion a lookup also has to do.

The tree answers "nearest centroid anywhere" with no city extents, so it does less than the Rust
lookup (no extent test, no "no region"); the agreement printed on points the Rust lookup placed
in a city shows both answer the same question where they overlap.

    python bench/lookup_peer.py --dir target/bench-lookup [--repeat 5] [--json]
"""

import argparse
import json
import pathlib
import time

import numpy as np
from scipy.spatial import cKDTree


def unit_vectors(latlon: np.ndarray) -> np.ndarray:
    lat = np.radians(latlon[:, 0])
    lon = np.radians(latlon[:, 1])
    cos_lat = np.cos(lat)
    return np.column_stack((cos_lat * np.cos(lon), cos_lat * np.sin(lon), np.sin(lat)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=pathlib.Path, default=pathlib.Path("target/bench-lookup"))
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    def read(name: str, dtype: str, width: int) -> np.ndarray:
        path = args.dir / name
        if not path.exists():
            raise SystemExit(f"{path} missing: run `cargo bench -p anyd-regions --bench lookup` first")
        data = np.fromfile(path, dtype=dtype)
        if data.size % width:
            raise SystemExit(f"{path}: {data.size} values is not a multiple of {width}")
        return data.reshape(-1, width) if width > 1 else data

    points = read("points.f64", "<f8", 2)
    centroids = read("centroids.f64", "<f8", 2)
    answers = read("answers.i64", "<i8", 1)
    if len(answers) != len(points):
        raise SystemExit(f"answers.i64 has {len(answers)} entries for {len(points)} points")

    tree = cKDTree(unit_vectors(centroids))
    times = []
    for _ in range(args.repeat):
        start = time.perf_counter()
        _, nearest = tree.query(unit_vectors(points), k=1, workers=1)
        times.append(time.perf_counter() - start)
    best = min(times)
    median = float(np.median(times))

    inside = answers >= 0
    agree = float(np.mean(nearest[inside] == answers[inside])) if inside.any() else float("nan")
    result = {
        "points": int(len(points)),
        "centroids": int(len(centroids)),
        "best_s": best,
        "median_s": median,
        "lookups_per_s": len(points) / median,
        "agreement_inside": agree,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"scipy cKDTree: {len(points)} points, {len(centroids)} centroids, "
            f"median {median * 1e3:.1f} ms -> {result['lookups_per_s'] / 1e6:.2f} M lookups/s "
            f"(agreement with the Rust lookup on in-city points: {agree:.4f})"
        )


if __name__ == "__main__":
    main()
