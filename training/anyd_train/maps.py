"""Region maps compared (issue 36): every map builder of ``anyd regions build`` on a benchmark
variant, scored against the truth, and (``--train``) AnyD conditioned on each map.

    python -m anyd_train.maps --variant patchwork        # full size: simulate, build, score (a minute or two)
    python -m anyd_train.maps --variant hidden           # the same builders where the paper's map is right
    python -m anyd_train.maps --small --out /tmp/maps    # the test suite's size (3 cities, 600 frames)
    python -m anyd_train.maps --variant patchwork --train --bench .anyd/bench-patchwork   # + AnyD, 3 seeds a map

**The frames and traces** come from the generator's label-only simulation
(``anyd_bench.generate.simulate_places``: the benchmark's drives, frame positions and traces, byte
for byte, without rendering), with ``run_all.sh``'s arguments (seed 0, no videos). The patchwork
variant's maps are built from its own traces (``traces/<CITY>/sim-drives.gpx``, with its 150
trace-only drives per city); the hidden variant's from ``data/traces``, the traces today's
``data/regions.json`` is built from, so that its ``paper`` map is today's map.

**Scores** (``anyd_bench/PATCHWORK.md``), over the frames of train, val and test, each placed by
the map's own lookup (the Python package ``anyd``): *type purity*, the share of frames whose
region's most common type is their own; *regions*, the regions frames fall in; the *adjusted Rand
index* (ARI) of regions against patches (the hidden variant: its three areas), per city and its
mean. Each builder's wall time is the ``anyd regions build`` command's. The ``oracle`` row is no
builder: one centroid at the centre of each true patch, the best a map of one centroid per patch
can do (a region is the Voronoi cell of its centroid).

**Downstream** (``--train``, on a rendered benchmark ``--bench`` generated with the same
arguments): per map, AnyD with the recipe of ``anyd_train/recipe.py`` (``run_all.sh``'s flags) for
each seed of ``--seeds`` (``steps.supervised_flags``: Table 2's command), and the no-geo planner once; test ADE with GPS and with the city only
(``anyd_train.evaluate``). The training runs go two side by side (``--jobs``), one thread and one
process each, as ``anyd_train.table2``'s do (one run after another left a core of the two idle);
the evaluations run in this process. Runs resume (the trainer's ``resume.pt``; a finished run is
skipped), so a killed invocation started again continues where it stopped. A builder whose map is
byte for byte an earlier builder's (the same ``map_version``; on the hidden variant ``kmeans-sweep``
picks the paper's K = 3) is not trained again: its results are that builder's runs (``"status":
"same map"``, ``same_map_as``).

Writes ``<results>/maps.json`` (one block per variant, merged with the blocks already there) and
``maps.md``, and with ``--figure`` a PNG of one city: its true patches beside each builder's regions.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from .recipe import DEFAULT as RECIPE, SMALL
from .regions import RegionMap
from .steps import supervised_flags

ROOT = Path(__file__).resolve().parents[2]
SCHEMA = "anyd.maps/1"
SPLITS = ("train", "val", "test")
"""The frames scored: the labelled splits, which a model reads with their GPS."""
BUILDERS = {
    "paper": (["--builder", "kmeans", "--k", "3"],
              "K-means on positions, K = 3 in every city (the paper's map; the default)"),
    "kmeans-sweep": (["--builder", "kmeans-sweep"],
                     "K-means on positions, K per city by the highest silhouette over 2-12 (anyd regions sweep's criterion)"),
    "traffic": (["--builder", "kmeans", "--k", "3", "--features", "traffic"],
                "K-means on the traffic features (position, speed, heading), K = 3"),
    "speed-cells": (["--builder", "speed-cells"],
                    "150 m cells classed by the 90th-percentile speed driven through them (3 classes), smoothed, "
                    "joined into areas, each drawn with as many centroids as its shape needs"),
    "speed-classes": (["--builder", "speed-classes"],
                      "speed-cells' areas joined by speed class: one region per class (3) and city, the union of "
                      "every area where people drive alike, drawn with all of their centroids"),
    "area-classes": (["--builder", "area-classes"],
                     "speed-cells' areas classed by each whole area's 90th-percentile speed (3 classes) rather than "
                     "by their cells', then joined by class as speed-classes does"),
    "speed-likelihood": (["--builder", "speed-likelihood"],
                         "speed-classes with each cell classed again by the likelihood of its speeds under each "
                         "class's speed distribution plus its 8 neighbours' votes, then joined into areas and by class"),
    "kmeans-matched": (None,
                       "control: K-means on positions with as many regions as speed-cells (its mean K per city, "
                       "rounded), in every city: how much of speed-cells' purity more regions alone give"),
}
"""Each builder's ``anyd regions build`` flags and what it does, in the report's order
(``kmeans-matched``'s flags are ``--builder kmeans --k K``, K from the speed-cells map)."""


def default_anyd() -> str:
    """The ``anyd`` binary: ``$ANYD_BIN``, else the newer of the checkout's debug and release
    builds (under ``$CARGO_TARGET_DIR`` when set), as the tests pick it."""
    if os.environ.get("ANYD_BIN"):
        return os.environ["ANYD_BIN"]
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    built = [p for p in (target / "debug" / "anyd", target / "release" / "anyd") if p.is_file()]
    return str(max(built, key=lambda p: p.stat().st_mtime) if built else target / "debug" / "anyd")


class MapsError(RuntimeError):
    """A step failed (a build, a missing binary or benchmark): the message says which."""


# -- the scores ------------------------------------------------------------------------------------

def adjusted_rand(a, b) -> float:
    """Adjusted Rand index of two labellings (Hubert and Arabie), as scikit-learn's
    ``adjusted_rand_score``; 1.0 when both put everything in one group.

    >>> adjusted_rand([0, 0, 1, 1], [5, 5, 7, 7]), round(adjusted_rand([0, 0, 1, 1], [0, 1, 0, 1]), 3)
    (1.0, -0.5)
    """
    _, ia = np.unique(np.asarray(a), return_inverse=True)
    _, ib = np.unique(np.asarray(b), return_inverse=True)
    n = len(ia)
    table = np.zeros((ia.max() + 1, ib.max() + 1), np.int64)
    np.add.at(table, (ia, ib), 1)

    def pairs(x):
        return float((x * (x - 1) // 2).sum())

    index, rows, cols, total = pairs(table), pairs(table.sum(1)), pairs(table.sum(0)), n * (n - 1) / 2
    expected = rows * cols / total if total else 0.0
    best = (rows + cols) / 2
    if best == expected:
        return 1.0
    return (index - expected) / (best - expected)


def purity(regions, types) -> float:
    """Share of frames whose region's most common type is their own.

    >>> purity([0, 0, 0, 1], ["a", "a", "b", "b"])
    0.75
    """
    by_region = defaultdict(Counter)
    for g, t in zip(regions, types):
        by_region[g][t] += 1
    return sum(c.most_common(1)[0][1] for c in by_region.values()) / max(1, len(regions))


def score(regions: dict[str, list], places: list[dict]) -> dict:
    """Scores of one map: ``regions[city]`` the region of each of the city's frames (in ``places``
    order, which holds only scored frames)."""
    by_city = defaultdict(list)
    for p in places:
        by_city[p["city"]].append(p)
    cities, all_regions, all_types = {}, [], []
    for code, recs in by_city.items():
        g = regions[code]
        types, patches = [p["type"] for p in recs], [p["patch"] for p in recs]
        cities[code] = {"frames": len(recs), "regions": len(set(g)), "purity": round(purity(g, types), 4),
                        "ari": round(adjusted_rand(patches, g), 4), "patches": len(set(patches))}
        all_regions += [f"{code}/{x}" for x in g]
        all_types += types
    return {"frames": len(all_types), "regions": sum(c["regions"] for c in cities.values()),
            "purity": round(purity(all_regions, all_types), 4),
            "purity_city_mean": round(float(np.mean([c["purity"] for c in cities.values()])), 4),
            "ari_mean": round(float(np.mean([c["ari"] for c in cities.values()])), 4),
            "cities": dict(sorted(cities.items()))}


def map_regions(map_path: str | Path, places: list[dict]) -> dict[str, list]:
    """Each scored frame's region (vocabulary index) by the map's lookup, per city."""
    rm = RegionMap.load(map_path)
    out = defaultdict(list)
    for p in places:
        out[p["city"]].append(rm.region_of(p["city"], p["lat"], p["lon"]))
    return out


def oracle_regions(places: list[dict], patch_centres: dict[str, list]) -> dict[str, list]:
    """Regions of a map with one centroid at each true patch's centre (nearest centroid in the
    city's projection, as the lookup)."""
    from anyd_bench.cities import load_cities

    table = load_cities()
    out = defaultdict(list)
    for p in places:
        x, y = table[p["city"]].to_xy(p["lat"], p["lon"])
        c = np.asarray(patch_centres[p["city"]])
        out[p["city"]].append(int(np.argmin(((c - [x, y]) ** 2).sum(1))))
    return out


# -- the steps -------------------------------------------------------------------------------------

def bench_config(variant: str, small: bool, frames: int | None, seed: int, trace_drives: int | None):
    """The generator's configuration of the benchmark the maps are scored on (``run_all.sh``'s)."""
    from anyd_bench.cities import PAPER_CITIES
    from anyd_bench.generate import Config
    from anyd_bench.patchwork import TRACE_DRIVES

    recipe = SMALL if small else RECIPE
    cities = recipe.cities.split(",") if recipe.cities else list(PAPER_CITIES)
    if trace_drives is None:
        trace_drives = (20 if small else TRACE_DRIVES) if variant == "patchwork" else 0
    return Config(out="", frames=frames or recipe.frames, seed=seed, cities=cities, videos_per_city=0,
                  variant=variant, trace_drives=trace_drives)


def simulate(cfg, work: Path) -> tuple[list[dict], Path]:
    """The scored frames' places and the traces directory to build from."""
    from anyd_bench.generate import simulate_places

    traces = work / "traces" if cfg.variant == "patchwork" else ROOT / "data" / "traces"
    recs = simulate_places(cfg, traces_out=work if cfg.variant == "patchwork" else None)
    return [r for r in recs if r["split"] in SPLITS], traces


def patch_centres(cfg) -> dict[str, list]:
    """The centre (city metres) of each true patch, by index: the patchwork's rectangles, the
    hidden variant's area squares."""
    from anyd_bench.cities import load_cities
    from anyd_bench.worlds import make_world

    table = load_cities()
    out = {}
    for code in cfg.cities:
        w = make_world(table[code], table, cfg.variant)
        if cfg.variant == "patchwork":
            b = w.grid.rules.block_m
            out[code] = [((p.i0 + p.i1) / 2 * b, (p.j0 + p.j1) / 2 * b) for p in w.patch_info]
        else:
            out[code] = [a.centre for a in w.areas]
    return out


def build_map(anyd: str, name: str, traces: Path, cities: list[str], out: Path, flags: list[str] | None = None) -> dict:
    """``anyd regions build`` with builder ``name``'s flags; its command, wall time and output."""
    flags = flags or BUILDERS[name][0]
    cmd = [anyd, "regions", "build", "--traces", str(traces), "--city", ",".join(cities), *flags, "--out", str(out)]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise MapsError(f"builder {name}: `{shlex.join(cmd)}` exited {proc.returncode}: {proc.stderr.strip()}")
    return {"command": shlex.join(["anyd", *cmd[1:]]), "wall_s": round(wall, 3), "stdout": proc.stdout}


def speed_information(anyd: str, maps: dict[str, Path], traces: Path, cities: list[str]) -> dict:
    """``anyd regions sweep --maps``: each map's held-out speed information (bits per timed trace
    point that knowing a point's region saves in coding its speed), the CLI's points-weighted mean
    over the cities where every map has a score; ``{"bits": {name: bits}, "command", "pick"}`` (pick: the CLI's own choice of the
    map of the most, the label-free criterion a user has without a benchmark)."""
    names = list(maps)
    cmd = [anyd, "regions", "sweep", "--traces", str(traces), "--city", ",".join(cities), "--json",
           "--maps", ",".join(str(maps[n]) for n in names)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise MapsError(f"`{shlex.join(cmd)}` exited {proc.returncode}: {proc.stderr.strip()}")
    by_path = {str(maps[n]): n for n in names}
    out = json.loads(proc.stdout)
    # the CLI's own means (over the cities every map has a score in), the ones its pick is made from
    bits = {by_path[m]: None if b is None else round(b, 4) for m, b in out["mean_bits"].items()}
    return {"bits": bits, "pick": by_path.get(out["most"]),
            "command": shlex.join(["anyd", *cmd[1:-1], ",".join(f"WORK/maps/{n}.json" for n in names)])}


# -- training on each map (--train) ----------------------------------------------------------------

TYPE_STAND_IN_M = 1500.0
"""How far from its city's origin each type's stand-in position is (``oracle_types_bench``): three
points 120° apart, far enough that the three K-means centroids on them are the points themselves."""


def oracle_types_bench(anyd: str, bench: Path, places: list[dict], out: Path) -> tuple[Path, Path]:
    """The ceiling of any map on this variant, for training: a copy of ``bench`` (its images linked,
    not copied) in which each frame's GPS position is replaced by a stand-in position of its true
    type, and the map whose regions are those positions (``anyd regions build``, K-means with K = 3
    on traces holding only the three points). AnyD trained and tested on it knows each frame's type
    exactly (purity 1.0, three regions per city), which no map of real positions can tell it better.
    Returns the copy and the map."""
    from anyd_bench.cities import load_cities

    table = load_cities()
    types = {p["id"]: (p["city"], p["type"]) for p in places}
    names = sorted({t for _, t in types.values()})
    stand_in = {}
    for code in sorted({c for c, _ in types.values()}):
        for i, t in enumerate(names):
            a = 2 * np.pi * i / len(names)
            stand_in[code, t] = table[code].to_latlon(TYPE_STAND_IN_M * np.cos(a), TYPE_STAND_IN_M * np.sin(a))
    # the traces: each stand-in position a few times, one file per city
    traces = out / "traces"
    for code in {c for c, _ in stand_in}:
        (traces / code).mkdir(parents=True, exist_ok=True)
        rows = [f"{stand_in[code, t][0]:.7f},{stand_in[code, t][1]:.7f}" for t in names for _ in range(10)]
        (traces / code / "types.csv").write_text("lat,lon\n" + "\n".join(rows) + "\n")
    regions = out / "oracle-types.json"
    build_map(anyd, "oracle-types", traces, sorted({c for c, _ in stand_in}), regions,
              ["--builder", "kmeans", "--k", str(len(names))])
    copy = out / "bench"
    for split in SPLITS:
        src, dst = bench / split, copy / split
        dst.mkdir(parents=True, exist_ok=True)
        for d in src.iterdir():
            if d.is_dir() and not (dst / d.name).exists():
                (dst / d.name).symlink_to(d.resolve(), target_is_directory=True)
        shutil.copyfile(src / "labels.jsonl", dst / "labels.jsonl")
        lines = []
        for line in (src / "manifest.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if rec["id"] not in types:
                raise MapsError(f"{src / 'manifest.jsonl'}: frame {rec['id']!r} has no place in the simulation")
            rec["lat"], rec["lon"] = (round(float(v), 7) for v in stand_in[types[rec["id"]]])
            lines.append(json.dumps(rec))
        (dst / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    shutil.copyfile(bench / "dataset.json", copy / "dataset.json")
    # the map must give each frame its type: checked here, not assumed
    rm = RegionMap.load(regions)
    region_of_type = {}
    for p in places:
        lat, lon = stand_in[p["city"], p["type"]]
        g = rm.region_of(p["city"], lat, lon)
        if region_of_type.setdefault((p["city"], p["type"]), g) != g or \
                list(region_of_type.values()).count(g) != 1:
            raise MapsError(f"oracle-types: the map does not give {p['city']}'s type {p['type']} a region of its own")
    return copy, regions


def _train(argv: list[str], log: Path) -> None:
    """``python -m anyd_train.train ARGV`` in its own process (two run side by side), its output
    appended to ``log``."""
    env = dict(os.environ, PYTHONPATH=str(ROOT / "training") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with log.open("a") as f:
        print("$ python -m anyd_train.train " + shlex.join(argv), file=f, flush=True)
        code = subprocess.run([sys.executable, "-m", "anyd_train.train", *argv], stdout=f, stderr=subprocess.STDOUT,
                              env=env).returncode
    if code:
        raise MapsError(f"`python -m anyd_train.train {shlex.join(argv)}` exited {code}; its log: {log}")


def _run(module: str, argv: list[str], log: Path) -> None:
    """``python -m anyd_train.<module> ARGV`` in this process (the evaluations: PyTorch imported
    once), its output appended to ``log``."""
    import contextlib
    import importlib

    main = importlib.import_module(f"anyd_train.{module}").main
    with log.open("a") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        print("$ python -m anyd_train." + module + " " + shlex.join(argv), flush=True)
        code = main(argv)
    if code:
        raise MapsError(f"`python -m anyd_train.{module} {shlex.join(argv)}` exited {code}; its log: {log}")


def train_and_evaluate(bench: Path, maps: dict[str, Path], work: Path, recipe, seeds, extra: list[str],
                       cache: str, log=print, jobs_side_by_side: int = 2, planner: bool = True) -> dict:
    """AnyD per map and seed, and (``planner``) the planner once; test ADE with GPS and with the city
    only. Returns ``{map: {"seeds": {seed: {"gps", "city"}}, "gps", "city"}, "planner": {...}}``."""
    runs = work / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    # the planner ignores the region: any map gives the same run (the paper's, when built);
    # each job: (run directory, report name, seed key, model, seed, map, region dropout)
    jobs = [("planner", "planner", "0", "planner", 0, maps.get("paper", next(iter(maps.values()))), 0.0)] if planner else []
    jobs += [(f"{name}-s{s}", name, str(s), "anyd", s, path, recipe.region_dropout)
             for name, path in maps.items() for s in seeds]

    def train(run, model, seed, regions, region_dropout):
        log(f"maps: training {run}", flush=True)
        flags = [str(a) for a in supervised_flags(recipe, model, seed, region_dropout)]  # Table 2's command
        _train(["--data", str(bench), "--regions", str(regions), "--out", str(runs / run), "--cache", cache, *flags,
                *extra], work / f"{run}.log")

    if not jobs:
        return {"training": {"runs": 0, "trained_now": 0, "jobs": jobs_side_by_side, "wall_s": 0.0, "run_s": 0.0}}
    todo = [j for j in jobs if not (runs / j[0] / "model.pt").exists()]
    t = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, jobs_side_by_side)) as ex:  # AnyD (the longest) before the planner
        for f in [ex.submit(train, run, *rest) for run, _, _, *rest in sorted(todo, key=lambda j: j[3] != "anyd")]:
            f.result()
    training = {"runs": len(jobs), "trained_now": len(todo), "jobs": jobs_side_by_side,
                "wall_s": round(time.perf_counter() - t, 1)}
    out: dict = {}
    for run, name, seed, *_ in jobs:  # what each run cost, and why it stopped (the trainer's metrics.json)
        m = json.loads((runs / run / "metrics.json").read_text())
        out.setdefault(name, {"seeds": {}})["seeds"][seed] = {"epochs": m["epochs_run"], "stopped_by": m["stopped_by"],
                                                              "train_s": m["seconds"]}
    for source in ("gps", "city"):
        report = work / f"eval-{source}.json"
        specs = [f"{run}={runs / run}" for run, *_ in jobs]
        _run("evaluate", ["--data", str(bench), "--split", "test", "--cache", cache, "--region-source", source,
                          *sum((["--run", s] for s in specs), []), "--json", str(report)], work / "evaluate.log")
        models = json.loads(report.read_text())["models"]
        for run, name, seed, *_ in jobs:
            out[name]["seeds"][seed][source] = round(models[run]["ade"], 4)
    for entry in out.values():
        for source in ("gps", "city"):
            entry[source] = round(float(np.mean([s[source] for s in entry["seeds"].values()])), 4)
        entry["train_s"] = round(sum(s["train_s"] for s in entry["seeds"].values()), 1)
    training["run_s"] = round(sum(e["train_s"] for e in out.values()), 1)
    out["training"] = training
    return out


# -- the report ------------------------------------------------------------------------------------

def summary(block: dict) -> dict:
    """The variant's summary: the paper's map's ADE, the builder with the lowest AnyD ADE (with
    GPS, mean of the seeds), its ADE and purity; before ``--train`` the ADEs are null and the
    builder with the highest purity is named instead (``by_purity``)."""
    b = block["builders"]
    trained = {k: v for k, v in b.items() if v.get("ade", {}).get("gps") is not None}
    out = {"paper_ade": b.get("paper", {}).get("ade", {}).get("gps"), "best_builder": None, "best_ade": None,
           "best_purity": None, "by_speed_information": block.get("speed_information", {}).get("pick")}
    if trained:
        best = min(trained, key=lambda k: trained[k]["ade"]["gps"])
        out.update(best_builder=best, best_ade=trained[best]["ade"]["gps"], best_purity=b[best]["purity"])
        if out["paper_ade"]:
            out["best_vs_paper"] = round(out["best_ade"] / out["paper_ade"], 3)
            if block["benchmark"]["variant"] == "patchwork":
                # the targets there: the best builder's AnyD ≤ 0.9× the paper map's, purity ≥ 0.9
                out["targets"] = {"best_le_0_9_paper": out["best_vs_paper"] <= 0.9,
                                  "best_purity_ge_0_9": out["best_purity"] >= 0.9,
                                  # the builders, best or not, that meet both (the best one's lead may be the seeds')
                                  "meeting_both": [k for k, v in trained.items()
                                                   if v["ade"]["gps"] <= 0.9 * out["paper_ade"] and v["purity"] >= 0.9]}
            else:
                # where the paper's map is right: each trained builder against it, and the paper's seeds' spread
                seeds = [s["gps"] for s in b["paper"]["ade"]["seeds"].values()] if "paper" in trained else []
                out["paper_seed_range"] = [min(seeds), max(seeds)] if seeds else None
                out["vs_paper"] = {k: round(v["ade"]["gps"] / out["paper_ade"], 3) for k, v in trained.items()}
    else:
        top = max(b, key=lambda k: (b[k]["purity"], -b[k]["regions"]))
        out["by_purity"] = {"builder": top, "purity": b[top]["purity"], "regions": b[top]["regions"],
                            "note": "ADE not yet run: best_builder is chosen by AnyD's test ADE with GPS (--train)"}
    return out


def markdown(report: dict) -> str:
    lines = ["# Region maps compared (issue 36)", "",
             "Written by `python -m anyd_train.maps` (`training/anyd_train/maps.py`) from `maps.json`; the rules of the "
             "patchwork variant: [`anyd_bench/PATCHWORK.md`](../anyd_bench/PATCHWORK.md). Type purity: share of "
             "frames whose region's most common type is their own; ARI: adjusted Rand index of the regions against "
             "the true patches (hidden: the three areas), per city, mean over cities; regions: regions frames fall "
             "in, over all cities. Frames: the train, val and test splits. `oracle`: one centroid at the centre of "
             "each true patch (no builder: the ceiling of a one-centroid-per-patch map).", ""]
    for variant, block in report["variants"].items():
        bench = block["benchmark"]
        lines += [f"## {variant}", "", f"`{block['command']}`", "",
                  f"{bench['frames']} frames over {len(bench['cities'])} cities (seed {bench['seed']}), "
                  f"{block['frames_scored']} scored; traces `{block['traces']}`"
                  + (f", {bench['trace_drives']} trace-only drives per city" if bench.get("trace_drives") else "")
                  + f"; {bench['generator']}; {block['date']}.", "",
                  "| builder | regions | type purity | purity (city mean) | ARI (city mean) | speed bits/pt | build s | AnyD ADE, GPS | AnyD ADE, city only |",
                  "|---|---|---|---|---|---|---|---|---|"]
        rows = list(block["builders"].items()) + [("oracle", block["oracle"])]
        def ade_text(v):
            return "not yet run" if v is None else f"{v:.3f} m"

        for name, r in rows:
            wall = f"{r['wall_s']:.2f}" if "wall_s" in r else "—"
            ade = r.get("ade")
            ades = f"{ade_text(ade.get('gps'))} | {ade_text(ade.get('city'))}" if ade is not None else "— | —"
            bits = f"{r['speed_bits']:.3f}" if r.get("speed_bits") is not None else "—"
            lines.append(f"| `{name}` | {r['regions']} | {r['purity']:.3f} | {r['purity_city_mean']:.3f} | "
                         f"{r['ari_mean']:.3f} | {bits} | {wall} | {ades} |")
        if block.get("speed_information"):
            si = block["speed_information"]
            lines += ["", f"Speed bits/pt: held-out bits per timed trace point that knowing a point's region saves in "
                          f"coding its speed, mean over the cities (`{si['command']}`): no label, no model. Most: "
                          f"`{si['pick']}`."]
        if block.get("planner"):
            lines += ["", f"No-geo planner: {block['planner']['gps']:.3f} m."]
        made_by = defaultdict(list)
        for n, r in block["builders"].items():
            if r["ade"].get("status") == "kept":
                made_by[(r["ade"]["made_by"]["command"], r["ade"]["made_by"]["date"])].append(f"`{n}`")
        planner_kept = " (and the planner's)" if block.get("planner", {}).get("status") == "kept" else ""
        for (command, date), names in made_by.items():
            lines += ["", f"AnyD results of {', '.join(names)}{planner_kept} kept from `{command}` ({date}): "
                          "their maps score the same on every frame (`--keep-trained`)."]
        for n, r in block["builders"].items():
            if r["ade"].get("status") == "same map":
                lines += ["", f"`{n}` built the same map as `{r['ade']['same_map_as']}` (map version "
                              f"`{r['map_version']}`): its AnyD results are `{r['ade']['same_map_as']}`'s runs."]
        if block.get("oracle_types"):
            o = block["oracle_types"]
            seeds = " / ".join(f"{v['gps']:.3f} ({v['epochs']}, {v['stopped_by']})" for v in o["ade"]["seeds"].values())
            lines += ["", f"`oracle-types`, no builder: {o['what']}; {o['regions']} regions. AnyD {o['ade']['gps']:.3f} m "
                          f"with the type, {o['ade']['city']:.3f} m city only; per seed, with the type: {seeds}."]
        trained = {n: r["ade"] for n, r in block["builders"].items() if r["ade"].get("gps") is not None}
        if trained:
            tr = block["training"]
            lines += ["", (f"AnyD per seed, test ADE with GPS / city only (m), epochs and why the run stopped; "
                           f"train min: the builder's runs together. {tr['runs']} runs, {tr['jobs']} side by side: "
                           f"{tr['run_s'] / 60:.1f} min of runs, {tr['wall_s'] / 60:.1f} min of wall time in the "
                           f"last invocation ({tr['trained_now']} trained there)."), "",
                      "| builder | " + " | ".join(f"seed {s}" for s in next(iter(trained.values()))["seeds"])
                      + " | train min |"]
            width = len(next(iter(trained.values()))["seeds"])
            lines.append("|---|" + "---|" * (width + 1))
            for n, a in [*trained.items(), ("planner", block["planner"])]:
                cells = [f"{s['gps']:.3f} / {s['city']:.3f} ({s['epochs']}, {s['stopped_by']})"
                         for s in a["seeds"].values()]
                lines.append(f"| `{n}` | " + " | ".join(cells + ["—"] * (width - len(cells)))
                             + f" | {a['train_s'] / 60:.1f} |")
        lines += ["", "Per city: purity / ARI / regions", "",
                  "| city | " + " | ".join(f"`{n}`" for n, _ in rows) + " |",
                  "|---|" + "---|" * len(rows)]
        for code in next(iter(block["builders"].values()))["cities"]:
            lines.append(f"| {code} | " + " | ".join(
                f"{r['cities'][code]['purity']:.2f} / {r['cities'][code]['ari']:.2f} / {r['cities'][code]['regions']}"
                for _, r in rows) + " |")
        lines += ["", f"Commands (WORK: `{block.get('work', '--out')}`, the `--out` directory):", ""] + [
            f"- `{n}`: `{r['command']}` ({r['what']})" for n, r in block["builders"].items()]
        s = block["summary"]
        lines += ["", f"Summary: `{json.dumps(s)}`", ""]
    return "\n".join(lines).rstrip() + "\n"


def write_report(results: Path, variant: str, block: dict) -> dict:
    """Merges ``block`` into ``results/maps.json`` (other variants kept) and rewrites ``maps.md``."""
    results.mkdir(parents=True, exist_ok=True)
    path = results / "maps.json"
    report = json.loads(path.read_text()) if path.exists() else {"schema": SCHEMA, "variants": {}}
    report["variants"][variant] = block
    report["variants"] = dict(sorted(report["variants"].items(), key=lambda kv: kv[0] != "patchwork"))
    path.write_text(json.dumps(report, indent=2) + "\n")
    (results / "maps.md").write_text(markdown(report))
    return report


# -- the figure ------------------------------------------------------------------------------------

def figure(path: Path, code: str, cfg, maps: dict[str, Path], places: list[dict]) -> None:
    """One city: its true patches (coloured by type) beside each map's regions (the map's own
    lookup over a grid), each region coloured by the most common type of its frames (grey: none)
    and outlined, so that where a colour crosses a true border a region mixes types; the scored
    frames as dots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches
    import matplotlib.pyplot as plt

    from anyd_bench.cities import load_cities
    from anyd_bench.worlds import make_world

    table = load_cities()
    city = table[code]
    w = make_world(city, table, cfg.variant)
    xy = np.array([city.to_xy(p["lat"], p["lon"]) for p in places if p["city"] == code])
    if cfg.variant == "patchwork":
        half = (w.grid.half + 0.5) * w.grid.rules.block_m
        x0, x1, y0, y1 = -half, half, -half, half
    else:
        x0, y0 = xy.min(0) - 300
        x1, y1 = xy.max(0) + 300
    gx, gy = np.meshgrid(np.linspace(x0, x1, 240), np.linspace(y0, y1, 240))
    lat, lon = city.to_latlon(gx, gy)
    type_colour = {"downtown": (0.85, 0.3, 0.25), "residential": (0.95, 0.75, 0.3), "highway": (0.3, 0.5, 0.8)}
    city_places = [p for p in places if p["city"] == code]
    panels = [("true patches (colour: type)", None)]
    majority = {}
    for n, mp in maps.items():
        regions = map_regions(mp, city_places)[code]
        by_region = defaultdict(Counter)
        for g, p in zip(regions, city_places):
            by_region[g][p["type"]] += 1
        majority[mp] = {g: c.most_common(1)[0][0] for g, c in by_region.items()}
        panels.append((f"{n}: {len(by_region)} regions, purity {purity(regions, [p['type'] for p in city_places]):.2f}",
                       mp))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.6))
    for ax, (title, mp) in zip(axes, panels):
        if mp is None:
            img = np.ones(gx.shape + (3,))
            if cfg.variant == "patchwork":
                pid = np.vectorize(lambda x, y: w.place_of((x, y))[0])(gx, gy)
                for p in w.patch_info:
                    img[pid == p.index] = type_colour[p.type]
                edges = (np.diff(pid, axis=0, prepend=pid[:1]) != 0) | (np.diff(pid, axis=1, prepend=pid[:, :1]) != 0)
            else:
                edges = np.zeros(gx.shape, bool)
                for a in w.areas:
                    h = a.rules.half_size_m
                    inside = (np.abs(gx - a.centre[0]) <= h) & (np.abs(gy - a.centre[1]) <= h)
                    img[inside] = type_colour[a.rules.name]
            img[edges] = 0.15
        else:
            rm = RegionMap.load(mp)
            idx = rm.native.lookup_many(lat.ravel(), lon.ravel(), code).index.reshape(gx.shape)
            img = np.full(gx.shape + (3,), 0.8)
            for g, kind in majority[mp].items():
                img[idx == g] = type_colour[kind]
            img = 0.25 + 0.75 * img
            edges = (np.diff(idx, axis=0, prepend=idx[:1]) != 0) | (np.diff(idx, axis=1, prepend=idx[:, :1]) != 0)
            img[edges] = 0.1
        ax.imshow(img, origin="lower", extent=(x0 / 1000, x1 / 1000, y0 / 1000, y1 / 1000), interpolation="nearest")
        ax.scatter(xy[:, 0] / 1000, xy[:, 1] / 1000, s=0.3, c="k", alpha=0.35, linewidths=0)
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("km east", fontsize=7)
        ax.tick_params(labelsize=6)
    axes[0].set_ylabel("km north", fontsize=7)
    handles = [matplotlib.patches.Patch(color=c, label=k) for k, c in type_colour.items()]
    fig.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 0.0), ncol=3, fontsize=7, frameon=False)
    fig.suptitle(f"{city.name} ({code}), {cfg.variant} variant: the true patches, and each builder's regions "
                 f"coloured by their frames' most common type (dots: the scored frames)", fontsize=9)
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- the command -----------------------------------------------------------------------------------

def run(args) -> dict:
    cfg = bench_config(args.variant, args.small, args.frames, args.seed, args.trace_drives)
    if args.cities:
        cfg = replace(cfg, cities=args.cities.split(","))
    work = Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    anyd = args.anyd or default_anyd()
    if not Path(anyd).is_file():
        raise MapsError(f"the anyd binary {anyd} does not exist: build it with `cargo build -p anyd` (or set ANYD_BIN)")
    builders = args.builders.split(",") if args.builders else list(BUILDERS)
    unknown = [b for b in builders if b not in BUILDERS]
    if unknown:
        raise MapsError(f"unknown builder(s) {', '.join(unknown)}: expected {', '.join(BUILDERS)}")
    t = time.perf_counter()
    places, traces = simulate(cfg, work)
    print(f"maps: {len(places)} frames of {','.join(cfg.cities)} ({cfg.variant}) simulated in "
          f"{time.perf_counter() - t:.0f} s; traces {traces}", flush=True)
    from anyd_bench import GENERATOR_VERSION

    block = {"command": "python -m anyd_train.maps " + shlex.join(args.argv), "date": time.strftime("%Y-%m-%d"),
             "benchmark": {"generator": GENERATOR_VERSION, "variant": cfg.variant, "frames": cfg.frames,
                           "seed": cfg.seed, "cities": cfg.cities, "trace_drives": cfg.trace_drives},
             "traces": os.path.relpath(traces, ROOT) if traces.is_relative_to(ROOT) else str(traces),
             "frames_scored": len(places), "splits": list(SPLITS), "work": args.out, "builders": {}}
    if "kmeans-matched" in builders and "speed-cells" not in builders:
        raise MapsError("kmeans-matched takes its K from the speed-cells map: add speed-cells to --builders")
    builders.sort(key=lambda b: b == "kmeans-matched")  # after speed-cells
    maps = {}
    for name in builders:
        out = work / "maps" / f"{name}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        flags = None
        if name == "kmeans-matched":
            ks = [c["k"] for c in json.loads(maps["speed-cells"].read_text())["cities"]]
            flags = ["--builder", "kmeans", "--k", str(max(1, round(sum(ks) / len(ks))))]
        built = build_map(anyd, name, traces, cfg.cities, out, flags)
        maps[name] = out
        scores = score(map_regions(out, places), places)
        block["builders"][name] = {"what": BUILDERS[name][1], "command": built["command"].replace(str(work), "WORK")
                                   .replace(str(ROOT) + "/", ""), "wall_s": built["wall_s"],
                                   "map_version": RegionMap.load(out).content_hash, **scores,
                                   "ade": {"gps": None, "city": None, "seeds": {}, "status": "not yet run"}}
        print(f"maps: {name:<16} regions {scores['regions']:>4}  purity {scores['purity']:.3f}  "
              f"ARI {scores['ari_mean']:.3f}  build {built['wall_s']:.2f} s", flush=True)
    info = speed_information(anyd, maps, traces, cfg.cities)
    for name, bits in info["bits"].items():
        block["builders"][name]["speed_bits"] = bits
    block["speed_information"] = {"command": info["command"].replace(str(work), "WORK").replace(str(ROOT) + "/", ""),
                                  "pick": info["pick"]}
    print(f"maps: most speed information (anyd regions sweep --maps): {info['pick']}", flush=True)
    block["oracle"] = {"what": "one centroid at the centre of each true patch (no builder)",
                       **score(oracle_regions(places, patch_centres(cfg)), places)}
    twins = same_maps(block["builders"])
    for name, twin in twins.items():
        if twin is not None:
            print(f"maps: {name}'s map is {twin}'s ({block['builders'][name]['map_version']}): its AnyD results are "
                  f"{twin}'s", flush=True)
    if args.train_oracle and not args.train:
        raise MapsError("--train-oracle trains: it needs --train (and --bench)")
    if args.keep_trained and not args.train:
        raise MapsError("--keep-trained keeps results beside the ones trained now: it needs --train (and --bench)")
    kept = kept_training(Path(args.results), block) if args.keep_trained else {}
    if args.train:
        if not args.bench:
            raise MapsError("--train needs --bench: the rendered benchmark of the same arguments "
                            f"(python -m anyd_bench.generate --out DIR --frames {cfg.frames} --seed {cfg.seed} "
                            f"--videos-per-city 0 --variant {cfg.variant}"
                            + (f" --cities {','.join(cfg.cities)}" if args.small or args.cities else "") + ")")
        check_bench(Path(args.bench), cfg, places)
        recipe = SMALL if args.small else RECIPE
        if args.epochs:
            recipe = replace(recipe, epochs=args.epochs)
        to_train = args.train_builders.split(",") if args.train_builders else list(maps)
        unbuilt = [b for b in to_train if b not in maps]
        if unbuilt:
            raise MapsError(f"--train-builders names {', '.join(unbuilt)}, not among the maps built: {', '.join(maps)}")
        # a map identical to one trained (or kept) here conditions AnyD identically: its twin's runs are its own
        to_train = [b for b in to_train if twins.get(b) is None
                    or (twins[b] not in to_train and twins[b] not in kept.get("builders", {}))]
        ade = train_and_evaluate(Path(args.bench), {b: maps[b] for b in to_train}, work, recipe,
                                 [int(s) for s in args.seeds.split(",")],
                                 shlex.split(args.train_extra), args.cache, jobs_side_by_side=args.jobs,
                                 planner="planner" not in kept)
        block["training"] = ade.pop("training")
        block["planner"] = ade.pop("planner", None) or {**kept["planner"], "status": "kept"}
        for name, entry in ade.items():
            block["builders"][name]["ade"] = {**entry, "status": "trained",
                                              "recipe": [str(a) for a in supervised_flags(recipe, "anyd", "SEED",
                                                                                          recipe.region_dropout)]}
        if args.train_oracle:
            copy, regions = oracle_types_bench(anyd, Path(args.bench), places, work / "oracle-types")
            ade = train_and_evaluate(copy, {"oracle-types": regions}, work, recipe, [int(s) for s in args.seeds.split(",")],
                                     shlex.split(args.train_extra), args.cache, jobs_side_by_side=args.jobs,
                                     planner=False)
            training = ade.pop("training")
            block["oracle_types"] = {
                "what": "each frame's true type as its region, 3 per city (in a copy of the benchmark whose GPS "
                        "positions are the types' stand-in points): the ceiling of any map here",
                "regions": sum(len(c.regions) for c in RegionMap.load(regions).cities.values()), "purity": 1.0,
                "ade": {**ade["oracle-types"], "status": "trained", "training": training}}
    for name, entry in kept.get("builders", {}).items():
        if block["builders"][name]["ade"].get("status") != "trained":
            block["builders"][name]["ade"] = entry
    for name, twin in twins.items():
        if twin is not None and block["builders"][name]["ade"].get("gps") is None \
                and block["builders"][twin]["ade"].get("gps") is not None:
            block["builders"][name]["ade"] = {**block["builders"][twin]["ade"], "status": "same map", "same_map_as": twin}
    if kept.get("oracle_types") and "oracle_types" not in block:
        block["oracle_types"] = kept["oracle_types"]
    block["summary"] = summary(block)
    if args.figure:
        figure(Path(args.figure), args.figure_city or cfg.cities[0], cfg, maps, places)
    if args.results:
        write_report(Path(args.results), cfg.variant, block)
    return block


def same_maps(builders: dict) -> dict:
    """Each builder's twin: the first builder before it whose map has the same version (the same
    content, so AnyD trained on it is the same run), or ``None``."""
    first: dict = {}
    out = {}
    for name, entry in builders.items():
        out[name] = first.get(entry["map_version"])
        first.setdefault(entry["map_version"], name)
    return out


def kept_training(results: Path, block: dict) -> dict:
    """``--keep-trained``: the AnyD results of ``results/maps.json``'s block of the same variant
    that this invocation can keep: the block's benchmark must be this one, and a builder's results
    are kept where its map scores exactly as the map built now (the same regions for every frame:
    the same map), and the map's version matches where both record one. Returns ``{"builders":
    {name: ade}, "planner", "oracle_types"}`` (only what is there); each kept ``ade`` names the
    command that trained it (``made_by``)."""
    path = results / "maps.json"
    if not str(results) or not path.is_file():
        raise MapsError(f"--keep-trained: {path} does not exist (nothing to keep)")
    old = json.loads(path.read_text())["variants"].get(block["benchmark"]["variant"])
    if old is None or old["benchmark"] != block["benchmark"] or old["frames_scored"] != block["frames_scored"]:
        raise MapsError(f"--keep-trained: {path} holds no block of this benchmark "
                        f"({json.dumps(block['benchmark'])}): nothing can be kept")
    same = ("regions", "purity", "purity_city_mean", "ari_mean", "cities")
    source = {"command": old["command"], "date": old["date"]}
    out: dict = {"builders": {}}
    for name, entry in old["builders"].items():
        new = block["builders"].get(name)
        if new is None or entry.get("ade", {}).get("status") not in ("trained", "kept"):
            continue
        if any(new[k] != entry[k] for k in same) or entry.get("map_version", new["map_version"]) != new["map_version"]:
            print(f"maps: --keep-trained: {name}'s map is not the one its results were trained on: not kept", flush=True)
            continue
        ade = {**entry["ade"], "status": "kept"}
        ade.setdefault("made_by", source)
        out["builders"][name] = ade
    for key in ("planner", "oracle_types"):
        if old.get(key):
            out[key] = old[key]
    print(f"maps: --keep-trained: keeping {', '.join(out['builders']) or 'no builder'}'s results"
          + (", the planner's" if "planner" in out else "") + f" from {path}", flush=True)
    return out


def check_bench(bench: Path, cfg, places: list[dict]) -> None:
    """Refuse a benchmark that is not the one simulated: other variant, seed, frames or frames' places."""
    ds_path = bench / "dataset.json"
    if not ds_path.is_file():
        raise MapsError(f"--bench {bench}: no dataset.json (generate the benchmark first)")
    ds = json.loads(ds_path.read_text())
    for key in ("variant", "seed", "frames", "cities"):
        if ds.get(key) != getattr(cfg, key):
            raise MapsError(f"--bench {bench}: its {key} is {ds.get(key)!r}, the maps' is {getattr(cfg, key)!r}")
    first = json.loads((bench / "train" / "manifest.jsonl").open().readline())
    want = next(p for p in places if p["split"] == "train")
    if (first["id"], first["lat"], first["lon"]) != (want["id"], want["lat"], want["lon"]):
        raise MapsError(f"--bench {bench}: its first train frame is not the simulation's")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m anyd_train.maps", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variant", default="patchwork", choices=("patchwork", "hidden"),
                   help="benchmark variant (default patchwork)")
    p.add_argument("--small", action="store_true", help="the test suite's size: 600 frames of PIT,SGP,MTV (recipe.SMALL)")
    p.add_argument("--frames", type=int, help="frames of the benchmark (default: the recipe's, 30000; 600 with --small)")
    p.add_argument("--cities", help="comma-separated city codes (default: the recipe's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trace-drives", type=int, help="trace-only drives per city (default 150, 20 with --small; "
                                                    "patchwork only)")
    p.add_argument("--builders", help=f"comma-separated (default: all: {','.join(BUILDERS)})")
    p.add_argument("--anyd", help="the anyd binary (default $ANYD_BIN, else target/release/anyd, else target/debug/anyd)")
    p.add_argument("--out", default=".anyd/maps", help="work directory: traces, maps, runs (default .anyd/maps)")
    p.add_argument("--results", default="training/results", help="where maps.json and maps.md go ('' for nowhere)")
    p.add_argument("--figure", help="also draw one city's true patches beside each builder's regions into this PNG")
    p.add_argument("--figure-city", help="the figure's city (default: the first)")
    p.add_argument("--train", action="store_true", help="also train AnyD per map and seed and the planner, and "
                                                        "evaluate them (hours at full size)")
    p.add_argument("--bench", help="with --train: the rendered benchmark of the same arguments")
    p.add_argument("--train-builders", help="with --train: train on these builders' maps only (comma-separated; "
                                            "default: every built one); the others are scored and left untrained. "
                                            "Runs trained before are reused (a run with its model.pt is not retrained)")
    p.add_argument("--train-oracle", action="store_true",
                   help="with --train, patchwork: also train AnyD on each frame's true type as its region (the "
                        "ceiling of any map: does knowing the type exactly pay at all?)")
    p.add_argument("--keep-trained", action="store_true",
                   help="with --train: keep the AnyD results (and the planner's) already in --results' maps.json for "
                        "the builders not trained now, where their map is the one built now (it scores the same on "
                        "every frame); without it, builders not trained now report 'not yet run'")
    p.add_argument("--seeds", default=",".join(map(str, RECIPE.seeds)), help="AnyD seeds per map (default 0,1,2)")
    p.add_argument("--epochs", type=int, help="override the recipe's epochs (a smoke run)")
    p.add_argument("--train-extra", default="", help="extra anyd_train.train flags, e.g. '--max-train 64'")
    p.add_argument("--cache", default=".anyd/cache", help="the trainer's image cache ('' for none)")
    p.add_argument("--jobs", type=int, default=2, help="training runs side by side, one thread each (default 2)")
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    args.argv = argv
    try:
        run(args)
    except MapsError as err:
        print(f"maps: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
