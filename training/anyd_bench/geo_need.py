"""How much of the truth does place explain beyond what a camera can see?

Fits one random forest per feature set on the ego's *observable* state (speed, command, distance
to the stop line, light state, whether it is still finishing a turn: all things an image shows or
the model is given) and reports the held-out average displacement error (ADE, metres) of its
5-waypoint predictions, without place, with the city one-hot, and with the neighbourhood (region)
one-hot. Lower error with place = geo-conditioning is needed to predict well.

    python -m anyd_bench.geo_need --drives 25

>>> ade = measure(drives=2, frames=5, trees=5)
>>> sorted(ade), all(v >= 0 for v in ade.values())
(['city', 'none', 'region'], True)
"""

from __future__ import annotations

import argparse

import numpy as np

from . import COMMANDS
from .behaviour import DEFAULT_VARIANT, VARIANTS
from .cities import PAPER_CITIES, load_cities
from .scene import CityWorld, Drive

LIGHTS = ("green", "yellow", "red")


def observations(drives: int, frames: int, seed: int = 0, variant: str = DEFAULT_VARIANT):
    """Features (N, 9), city index, region index and truth (N, 10) for every frame × command."""
    table = load_cities()
    X, city, region, Y = [], [], [], []
    for ci, code in enumerate(PAPER_CITIES):
        w = CityWorld(table[code], table, variant=variant)
        for i in range(drives):
            d = Drive(w, seed, i)
            for fr in d.run(frames, 10):
                k = d.route.next_crossing(d.s)
                c = d.route.crossings[k]
                prev = d.route.crossings[k - 1] if k else None
                turning = float(prev is not None and prev.kind != "straight" and d.s < prev.s_arc1)
                for cmd in COMMANDS:
                    X.append([fr.speed, *np.eye(3)[COMMANDS.index(cmd)], min(c.s_stop - d.s, 150.0),
                              *np.eye(3)[LIGHTS.index(fr.light)], turning])
                    city.append(ci)
                    region.append(ci * len(w.areas) + d.area.index)
                    Y.append(fr.truth[cmd].ravel())
    return np.asarray(X), np.asarray(city), np.asarray(region), np.asarray(Y)


def measure(drives: int = 25, frames: int = 30, trees: int = 120, seed: int = 0,
            variant: str = DEFAULT_VARIANT) -> dict:
    """Held-out ADE (m) per feature set: ``none``, ``city``, ``region``."""
    from sklearn.ensemble import RandomForestRegressor  # test/benchmark dependency only

    X, city, region, Y = observations(drives, frames, seed, variant)
    idx = np.random.default_rng(seed).permutation(len(X))
    n = int(0.8 * len(X))
    tr, te = idx[:n], idx[n:]
    sets = {"none": X, "city": np.hstack([X, np.eye(city.max() + 1)[city]]),
            "region": np.hstack([X, np.eye(region.max() + 1)[region]])}
    out = {}
    for name, F in sets.items():
        model = RandomForestRegressor(trees, min_samples_leaf=3, n_jobs=1, random_state=seed).fit(F[tr], Y[tr])
        err = model.predict(F[te]).reshape(-1, 5, 2) - Y[te].reshape(-1, 5, 2)
        out[name] = float(np.linalg.norm(err, axis=2).mean())
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_bench.geo_need", description=__doc__.split("\n\n")[0])
    p.add_argument("--drives", type=int, default=25, help="drives per city")
    p.add_argument("--frames", type=int, default=30, help="frames per drive (1 s apart)")
    p.add_argument("--seed", type=int, default=0)
    # the drive's area is its region here: the patchwork variant's grid is one area of many patches
    p.add_argument("--variant", choices=[v for v in VARIANTS if v != "patchwork"], default=DEFAULT_VARIANT, help="benchmark variant (default %(default)s)")
    a = p.parse_args(argv)
    ade = measure(a.drives, a.frames, seed=a.seed, variant=a.variant)
    print(f"variant {a.variant}, {a.drives} drives per city, {a.frames} frames each, seed {a.seed}")
    for name, v in ade.items():
        print(f"ADE with place = {name:<6}: {v:.3f} m")
    print(f"ratio city/none: {ade['city'] / ade['none']:.2f}  region/city: {ade['region'] / ade['city']:.2f}  "
          f"none/region: {ade['none'] / ade['region']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
