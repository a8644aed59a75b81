"""How much of a frame's place is visible in the image itself: linear probes for the city and for
the region (K-means neighbourhood) of every frame.

    python -m anyd_train.geo_visibility --data .anyd/bench --regions data/regions.json \\
        [--run planner=.anyd/runs/planner-s0] [--gate anyd=.anyd/runs/anyd-s0]

Features: (a) the palette — mean RGB of the top and bottom fifths of the frame (sky, ground), 6
numbers; (b) with ``--run``, the pooled backbone features F of a trained no-geo planner.
A logistic regression is fit on the train split and scored on the test split. If the city is
readable from the palette, region input can only add what the image does not show: the
neighbourhood within a city (speed norms) — which is where AnyD can beat the planner at all.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from .data import Split, load_split
from .regions import RegionMap
from .engine import load_checkpoint


def palette(split: Split) -> np.ndarray:
    h = split.images.shape[2]
    top, bottom = split.images[:, :, : h // 5], split.images[:, :, -h // 5 :]
    return np.concatenate([top.mean((2, 3)), bottom.mean((2, 3))], 1) / 255.0


@torch.no_grad()
def backbone_features(model, split: Split, batch: int = 256) -> np.ndarray:
    model.eval()
    out = []
    for s in range(0, len(split), batch):
        x = torch.from_numpy(split.images[s : s + batch]).float().div_(255.0)
        out.append(model.backbone((x - model.mean) / model.std).mean((2, 3)).numpy())
    return np.concatenate(out)


def probe(train_x, train_y, test_x, test_y) -> float:
    clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000))
    clf.fit(train_x, train_y)
    return float((clf.predict(test_x) == test_y).mean())


def within_city_accuracy(train_x, train, test_x, test) -> float:
    """Region probe per city (the city given), frame-weighted over the test split."""
    right = 0
    for city in sorted(set(test.cities)):
        tr = np.array([c == city for c in train.cities])
        te = np.array([c == city for c in test.cities])
        if len(set(train.region[tr])) < 2:
            right += te.sum()
            continue
        right += probe(train_x[tr], train.region[tr], test_x[te], test.region[te]) * te.sum()
    return float(right / len(test))


@torch.no_grad()
def gate_spread(model, split: Split, frames: int = 256) -> tuple[float, float, float]:
    """AnyD's channel gate F_g / F (least-squares per channel over the grid) on ``frames`` test
    frames under every region: (mean gate, std across regions, std across frames), averaged over
    frames and channels. A gate that barely moves with the region means the model is a planner."""
    model.eval()
    x = torch.from_numpy(split.images[:frames]).float().div_(255.0)
    f = model.backbone((x - model.mean) / model.std)
    gates = []
    for r in range(model.cfg.n_regions):
        fg, _ = model.geo(f, torch.full((len(x),), r, dtype=torch.long))
        gates.append((fg * f).sum((2, 3)) / (f * f).sum((2, 3)).clamp_min(1e-9))
    g = torch.stack(gates)  # [G, frames, C]
    return float(g.mean()), float(g.std(0).mean()), float(g.std(1).mean())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.geo_visibility", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--regions", required=True)
    p.add_argument("--run", action="append", default=[], metavar="NAME=DIR", help="a trained model whose backbone features to probe")
    p.add_argument("--gate", action="append", default=[], metavar="NAME=DIR", help="an AnyD run whose gate to measure per region")
    p.add_argument("--input-size", type=int, nargs=2, default=(48, 80))
    p.add_argument("--cache", default=".anyd/cache")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rmap = RegionMap.load(args.regions)
    train = load_split(args.data, "train", rmap, tuple(args.input_size), args.cache or None)
    test = load_split(args.data, "test", rmap, tuple(args.input_size), args.cache or None)
    feats = {"palette (6 numbers)": (palette(train), palette(test))}
    for spec in args.run:
        name, _, path = spec.partition("=")
        model, _ = load_checkpoint(path)
        feats[f"{name} backbone F pooled"] = (backbone_features(model, train), backbone_features(model, test))
    chance_city = max(test.cities.count(c) for c in set(test.cities)) / len(test)
    print(f"linear probes, train {len(train)} → test {len(test)} frames (majority-class city accuracy {chance_city:.3f})")
    print(f"{'features':<32}| city acc | region acc | region acc within the true city")
    cities_tr, cities_te = np.array(train.cities), np.array(test.cities)
    for name, (xtr, xte) in feats.items():
        print(f"{name:<32}|  {probe(xtr, cities_tr, xte, cities_te):.3f}   |   {probe(xtr, train.region, xte, test.region):.3f}    |"
              f"  {within_city_accuracy(xtr, train, xte, test):.3f}")
    if args.gate:
        print("\nAnyD channel gate F_g/F on 256 test frames under each region")
        print(f"{'run':<32}| mean gate | std across regions | std across frames")
    for spec in args.gate:
        name, _, path = spec.partition("=")
        model, _ = load_checkpoint(path)
        mean, by_region, by_frame = gate_spread(model, test)
        print(f"{name:<32}|  {mean:7.3f}  |      {by_region:.4f}        |     {by_frame:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
