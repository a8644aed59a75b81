"""The peer of regions/examples/kmeans_points.rs: the same file, projection and timing scope,
clustered by scikit-learn KMeans(n_clusters=K, n_init=1, algorithm="lloyd").

Prints one JSON line: seconds (read + project + fit), inertia on the raw points (recomputed in
chunks from the final centres, exactly as the Rust side computes it), iterations.
"""
import argparse
import json
import time

import numpy as np
from sklearn.cluster import KMeans

R = 6_371_008.8


def inertia(xy: np.ndarray, centres: np.ndarray) -> float:
    total = 0.0
    for s in range(0, len(xy), 1 << 20):
        d = ((xy[s : s + (1 << 20), None, :] - centres[None, :, :]) ** 2).sum(-1)
        total += float(d.min(1).sum())
    return total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("points")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    start = time.perf_counter()
    ll = np.fromfile(args.points, dtype="<f8").reshape(-1, 2)
    lat0, lon0 = ll[:, 0].mean(), ll[:, 1].mean()
    m_lat = R * np.pi / 180
    xy = np.empty_like(ll)
    xy[:, 0] = (ll[:, 1] - lon0) * m_lat * np.cos(np.radians(lat0))
    xy[:, 1] = (ll[:, 0] - lat0) * m_lat
    del ll
    model = KMeans(n_clusters=args.k, n_init=1, algorithm="lloyd", random_state=args.seed).fit(xy)
    seconds = time.perf_counter() - start
    print(json.dumps({
        "points": len(xy), "k": args.k, "seconds": round(seconds, 4),
        "inertia": inertia(xy, model.cluster_centers_), "sklearn_inertia": float(model.inertia_),
        "iterations": int(model.n_iter_),
    }))


if __name__ == "__main__":
    main()
