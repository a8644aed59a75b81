"""Can the pixels tell the place? Linear probes of rendered frames for the city and for the
neighbourhood within its city.

Renders frames of every city's drives (no files written), pools each frame to a 12×20 RGB grid
(720 numbers: enough for palettes, markings, kerbs and the side of the road), and fits a
logistic regression on 80% of the drives, scored on the other 20% (whole drives held out, so
neighbouring frames of one drive cannot leak) by balanced accuracy (the mean recall over the
classes, so the uneven city sizes do not count): chance is 1 / the number of classes. In the ``painted`` variant the palette gives the city away; in ``hidden`` the
probe should do no better than chance plus a few points, except for what a real camera shows
too: the side of the road (SGP drives on the left), reported separately.

    python -m anyd_bench.probe --variant hidden --drives 30 --frames 4

>>> r = measure("hidden", drives=3, frames_per_drive=2, cities=("PIT", "MIA"))
>>> sorted(r), 0.0 <= r["city"]["accuracy"] <= 1.0
(['city', 'neighbourhood'], True)
"""

from __future__ import annotations

import argparse

import numpy as np

from .behaviour import DEFAULT_VARIANT, VARIANTS
from .cities import PAPER_CITIES, load_cities
from .render import Renderer
from .scene import CityWorld, Drive

POOL = (12, 20)
"""Rows × columns of the pooled grid (the 96×160 frame in 8×8 blocks)."""


def pooled_frames(variant: str, drives: int, frames: int, cities=PAPER_CITIES, seed: int = 0):
    """Pooled pixels (N, 720), city index, area index (within the city) and drive id per frame."""
    table = load_cities()
    X, city, area, drive_id = [], [], [], []
    for ci, code in enumerate(cities):
        w = CityWorld(table[code], table, variant=variant)
        r = Renderer(w)
        for i in range(drives):
            d = Drive(w, seed, i)
            rng = np.random.default_rng([seed, w.key, i, 1])
            for fr in d.run(frames, 10):
                img = r.render(d.area, fr, rng).astype(np.float32) / 255.0
                h, wd = img.shape[0] // POOL[0], img.shape[1] // POOL[1]
                X.append(img.reshape(POOL[0], h, POOL[1], wd, 3).mean((1, 3)).ravel())
                city.append(ci)
                area.append(d.area.index)
                drive_id.append(ci * 100_000 + i)
    return np.asarray(X), np.asarray(city), np.asarray(area), np.asarray(drive_id)


def _probe(X, y, train, test) -> tuple[float, float]:
    from sklearn.linear_model import LogisticRegression  # test/benchmark dependency only
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from sklearn.metrics import balanced_accuracy_score

    chance = 1.0 / len(set(y[test]))
    if len(set(y[train])) < 2:
        return chance, chance
    clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=3000, C=0.1))
    clf.fit(X[train], y[train])
    return float(balanced_accuracy_score(y[test], clf.predict(X[test]))), chance


def measure(variant: str = DEFAULT_VARIANT, drives: int = 30, frames_per_drive: int = 4, cities=PAPER_CITIES,
            seed: int = 0) -> dict:
    """Held-out accuracy and chance of the city probe (all cities, and without left-hand cities)
    and of the neighbourhood probe within each city (frame-weighted over cities)."""
    X, city, area, drive_id = pooled_frames(variant, drives, frames_per_drive, cities, seed)
    drives_all = np.unique(drive_id)
    held = set(np.random.default_rng(seed).permutation(drives_all)[: max(1, len(drives_all) // 5)].tolist())
    test = np.array([d in held for d in drive_id])
    train = ~test
    acc, chance = _probe(X, city, train, test)
    out = {"city": {"accuracy": acc, "chance": chance}}
    table = load_cities()
    right = [i for i, c in enumerate(cities) if table[c].driving_side == "right"]
    if len(right) < len(cities) and len(right) > 1:
        keep = np.isin(city, right)
        a, c = _probe(X, city, train & keep, test & keep)
        out["city"]["right_hand_only"] = {"accuracy": a, "chance": c}
    hits = total = 0.0
    chance_hits = 0.0
    for ci in range(len(cities)):
        sel = city == ci
        if (test & sel).sum() == 0:
            continue
        a, c = _probe(X, area, train & sel, test & sel)
        n = (test & sel).sum()
        hits += a * n
        chance_hits += c * n
        total += n
    out["neighbourhood"] = {"accuracy": hits / total, "chance": chance_hits / total}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_bench.probe", description=__doc__.split("\n\n")[0])
    # the drive's area is its region here: the patchwork variant's grid is one area of many patches
    p.add_argument("--variant", choices=[v for v in VARIANTS if v != "patchwork"], default=DEFAULT_VARIANT)
    p.add_argument("--drives", type=int, default=30, help="drives per city")
    p.add_argument("--frames", type=int, default=4, help="frames per drive (1 s apart)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    r = measure(a.variant, a.drives, a.frames, seed=a.seed)
    print(f"variant {a.variant}: linear probe of 12x20 pooled pixels, {a.drives} drives per city x {a.frames} frames, "
          "20% of drives held out")
    for name in ("city", "neighbourhood"):
        v = r[name]
        print(f"{name:<14} accuracy {v['accuracy']:.3f}  chance {v['chance']:.3f}  (+{100 * (v['accuracy'] - v['chance']):.1f} points)")
    if "right_hand_only" in r["city"]:
        v = r["city"]["right_hand_only"]
        print(f"{'city, RHT only':<14} accuracy {v['accuracy']:.3f}  chance {v['chance']:.3f}  (+{100 * (v['accuracy'] - v['chance']):.1f} points)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
