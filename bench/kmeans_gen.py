"""Write N GPS-like points as little-endian f64 (lat, lon) pairs for bench/kmeans.sh.

A city-like mixture around Miami's centre (from data/cities.toml): 24 Gaussian hot spots of
300 m – 3 km inside the city extent holding 90% of the points, plus 10% uniform background.
Fixed seed: the same N always gives the same file.
"""
import argparse
import tomllib
from pathlib import Path

import numpy as np

R = 6_371_008.8


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("n", type=int)
    ap.add_argument("out", type=Path)
    ap.add_argument("--city", default="MIA")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cities = tomllib.loads((Path(__file__).parent.parent / "data/cities.toml").read_text())["city"]
    city = next(c for c in cities if c["code"] == args.city)
    e, c = city["extent"], city["center"]
    rng = np.random.default_rng(args.seed)
    m_lat = R * np.pi / 180
    m_lon = m_lat * np.cos(np.radians(c["lat"]))
    hot = 24
    h_lat = rng.uniform(e["south"], e["north"], hot)
    h_lon = rng.uniform(e["west"], e["east"], hot)
    h_sigma = rng.uniform(300, 3000, hot)
    h_share = rng.dirichlet(np.ones(hot))
    n_bg = args.n // 10
    which = rng.choice(hot, size=args.n - n_bg, p=h_share)
    lat = h_lat[which] + rng.standard_normal(which.size) * h_sigma[which] / m_lat
    lon = h_lon[which] + rng.standard_normal(which.size) * h_sigma[which] / m_lon
    lat = np.concatenate([lat, rng.uniform(e["south"], e["north"], n_bg)])
    lon = np.concatenate([lon, rng.uniform(e["west"], e["east"], n_bg)])
    order = rng.permutation(args.n)  # no spatial order to exploit
    pts = np.empty((args.n, 2), dtype="<f8")
    pts[:, 0], pts[:, 1] = lat[order], lon[order]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    pts.tofile(args.out)


if __name__ == "__main__":
    main()
