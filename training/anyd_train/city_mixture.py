"""City-only answers two ways, on one checkpoint: the city-level id (what anyd serves) against a
mixture of the city's neighbourhoods' answers weighted by their share of trace points (the
city-only issue's third candidate). Balanced ADE of the commanded branch, with GPS for reference.

    python -m anyd_train.city_mixture --run .anyd/runs/anyd-s0 --data .anyd/bench --split val
"""

from __future__ import annotations

import argparse
import json
import sys
from types import SimpleNamespace

import numpy as np
import torch

from . import evaluate, metrics
from .regions import RegionMap


def compare(run: str, data: str, split_name: str, cache: str | None) -> dict:
    from .engine import load_checkpoint, predict

    model, ckpt = load_checkpoint(run)
    rm = RegionMap.load(ckpt["args"]["regions"])
    args = SimpleNamespace(manifest=None, data=data, split=split_name, cache=cache or "", region_source="gps")
    split = evaluate._split(args, rm, ckpt["config"]["input_size"])
    gps_region = split.region.copy()
    preds = {"gps": predict(model, split)}
    levels = rm.city_levels()
    split.region = np.asarray([levels[c] for c in split.cities], np.int64)
    preds["city_level_id"] = predict(model, split)
    mixture = np.zeros_like(preds["gps"])
    cities = np.asarray(split.cities)
    for code in sorted(set(split.cities)):
        tops = [r for r in rm.city(code).regions if r.parent is None]
        total = sum(rm.points[r.id] for r in tops)
        here = cities == code
        for r in tops:
            split.region = np.full(len(split), rm.index[r.id], np.int64)
            mixture[here] += rm.points[r.id] / total * predict(model, split)[here]
    preds["neighbourhood_mixture"] = mixture
    split.region = gps_region
    out = {}
    for name, p in preds.items():
        s = metrics.summary(p, split.waypoints, split.command, split.cities)
        out[name] = {"ade": round(s["ade"], 4), "cities": {c: round(v["ade"], 4) for c, v in sorted(s["cities"].items())}}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.city_mixture", description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="an anyd_train.train run directory")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--cache", default=".anyd/cache")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    print(json.dumps(compare(a.run, a.data, a.split, a.cache), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
