"""ADE of models on a split sliced by the benchmark's conditions (``anyd_bench.generate
--conditions fleet-web`` records each frame's in its manifest line): per light, weather, camera
mount, traffic and whether the frame's camera is its fleet's rig.

    python -m anyd_train.condition_slices --data .anyd/ssl-fleet-web/bench --split test \\
        --run cl-s0=.anyd/ssl-fleet-web/runs/cl-s0 --json slices.json

Each slice's number is the balanced ADE (the mean over the cities with frames in it) of the
commanded branch, with each frame's region from its GPS (``anyd_train.evaluate``'s default).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from . import metrics
from .data import DataError, read_jsonl
from .regions import RegionMapError

BINS = {
    "cam_hfov_deg": (75.0, 95.0),
    "cam_height_m": (1.6, 2.0),
    "cam_pitch_deg": (3.0, 6.0),
    "traffic": (0.6, 1.5),
}
"""Edges of the three bins of a continuous condition: below the first, between, from the second on."""


def slice_keys(cond: dict) -> dict[str, str]:
    """The slices a frame's ``conditions`` put it in.

    >>> k = slice_keys({"fleet": "web", "light": "night", "weather": "rain", "cam_hfov_deg": 100.0,
    ...                 "cam_height_m": 1.5, "cam_pitch_deg": 6.0, "traffic": 1.0})
    >>> k["light"], k["weather"], k["cam_hfov_deg"], k["cam_height_m"], k["cam_pitch_deg"], k["traffic"]
    ('night', 'rain', '>=95', '<1.6', '>=6', '0.6-1.5')
    """
    out = {"light": cond["light"], "weather": cond["weather"]}
    for key, (lo, hi) in BINS.items():
        v = cond[key]
        out[key] = f"<{lo:g}" if v < lo else (f">={hi:g}" if v >= hi else f"{lo:g}-{hi:g}")
    return out


def slices(pred: np.ndarray, split, conds: list[dict]) -> dict:
    """``{condition: {bin: {"ade", "frames"}}}`` of the predictions [N,3,5,2] on ``split``."""
    from anyd_bench.conditions import FLEETS, fleet_of

    keys = [slice_keys(c) for c in conds]
    fields = ("cam_height_m", "cam_pitch_deg", "cam_hfov_deg")
    for k, c, city in zip(keys, conds, split.cities):
        rig = FLEETS[fleet_of(city)]
        near = all(abs(c[f] - rig[f]) <= tol for f, tol in zip(fields, (0.15, 1.5, 10.0)))
        k["camera_vs_fleet_rig"] = "near the city's fleet rig" if near else "other mount"
    p = metrics.commanded(pred, split.command)
    t = metrics.commanded(split.waypoints, split.command)
    out: dict = {}
    for cond in keys[0]:
        out[cond] = {}
        for b in sorted({k[cond] for k in keys}):
            sel = np.array([k[cond] == b for k in keys])
            s = metrics.summary_commanded(p[sel], t[sel], split.command[sel], [c for c, m in zip(split.cities, sel) if m])
            out[cond][b] = {"ade": s["ade"], "fde": s["fde"], "frames": int(sel.sum())}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.condition_slices", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="benchmark directory (generated with --conditions)")
    p.add_argument("--split", default="test")
    p.add_argument("--run", action="append", default=[], metavar="NAME=RUN_DIR", required=True)
    p.add_argument("--cache", default=".anyd/cache")
    p.add_argument("--json", help="write the slices here")
    a = p.parse_args(argv)
    import torch

    from .evaluate import evaluate_run

    torch.set_num_threads(2)
    args = argparse.Namespace(data=a.data, split=a.split, manifest=None, truth=None, cache=a.cache, region_source="gps")
    try:
        manifest = read_jsonl(Path(a.data) / a.split / "manifest.jsonl")
        by_id = {m["id"]: m.get("conditions") for m in manifest}
        report = {"split": a.split, "region_source": "gps", "bins": {k: list(v) for k, v in BINS.items()}, "models": {}}
        for spec in a.run:
            name, summ, pred, split = evaluate_run(spec, args)
            conds = [by_id[i] for i in split.ids]
            if any(c is None for c in conds):
                raise DataError(f"{Path(a.data) / a.split / 'manifest.jsonl'}: frames without \"conditions\" "
                                "(a benchmark generated with --conditions same has no slices)")
            report["models"][name] = {"ade": summ["ade"], "slices": slices(pred, split, conds)}
            print(f"{name}: " + "; ".join(f"{c} " + ", ".join(f"{b} {v['ade']:.3f}" for b, v in bins.items())
                                          for c, bins in report["models"][name]["slices"].items()), file=sys.stderr)
    except (DataError, RegionMapError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
