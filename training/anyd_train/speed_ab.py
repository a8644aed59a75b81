"""Side-by-side timings of the engine's speed switches (``engine.Speed``), on the same data in one
process: each variant gets its own model (the same initialisation) and engine, and the rounds
alternate the variants' order (A B C, C B A, …), so that a load that comes and goes on the machine
falls on every variant alike. What it reports is each variant's time *relative to the first*,
round by round and their median: on a loaded machine absolute seconds mean little, ratios from
interleaved rounds do.

    python -m anyd_train.speed_ab                                   # train steps: fp32, bf16, channels_last, both
    python -m anyd_train.speed_ab --variant fp32= --variant compile=compile --variant bf16+compile=bf16,compile
    python -m anyd_train.speed_ab --what eval --variant b256=eval_batch:256 --variant b64=eval_batch:64
    python -m anyd_train.speed_ab --what layout                     # two 1-thread runs vs one 2-thread run

A variant is ``NAME=SWITCHES``: comma-separated ``bf16``, ``bf16_eval``, ``channels_last``, ``compile``,
``eval_batch:N``, ``threads:N`` (empty: the default ``Speed``). ``--what steps`` times ``--steps``
training steps (``Engine.train_step``, the batches of ``anyd_train.train``), ``eval`` one
validation pass (``Engine.validate``), ``layout`` the two ways of using two cores for two runs:
two processes of one thread each side by side (what ``run_all.sh`` and the SSL loop do) against
one process of two threads doing both runs' steps in turn. A ``compile`` variant's first call
(the compilation) is timed on its own and left out of the rounds. The benchmark is the one
``anyd_train.profile_epoch`` generates (``--frames``, under ``--work``) unless ``--data``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from .data import load_split
from .engine import SWITCHES, Engine, Part, Schedule, Speed, batch_tensors, seed_everything
from .losses import LossConfig
from .model import ModelConfig, build_model, city_mix_matrix
from .profile_epoch import ROOT, benchmark
from .recipe import DEFAULT as RECIPE
from .regions import RegionMap

DEFAULT_VARIANTS = ("fp32=", "bf16=bf16", "channels_last=channels_last", "bf16+channels_last=bf16,channels_last")


def parse_variant(spec: str) -> tuple[str, Speed, int | None]:
    """``NAME=SWITCHES`` → (name, Speed, threads or None).

    >>> parse_variant("b=bf16,eval_batch:128")
    ('b', Speed(bf16=True, bf16_eval=False, channels_last=False, compile=False, eval_batch=128), None)
    >>> parse_variant("t2=threads:2")[2]
    2
    """
    name, sep, rest = spec.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--variant {spec!r}: NAME=SWITCHES")
    speed, threads = Speed(), None
    for sw in filter(None, rest.split(",")):
        key, _, val = sw.partition(":")
        if key in SWITCHES and not val:
            speed = replace(speed, **{key: True})
        elif key == "eval_batch" and val.isdigit():
            speed = replace(speed, eval_batch=int(val))
        elif key == "threads" and val.isdigit():
            threads = int(val)
        else:
            raise argparse.ArgumentTypeError(f"--variant {spec!r}: unknown switch {sw!r}")
    return name, speed, threads


def ratios(times: dict[str, list[float]]) -> dict[str, dict]:
    """Each variant's per-round time over the first variant's in the same round, and the median.

    >>> r = ratios({"a": [2.0, 4.0, 2.0], "b": [1.0, 3.0, 1.5]})
    >>> r["b"]["ratios"], r["b"]["median_ratio"]
    ([0.5, 0.75, 0.75], 0.75)
    """
    base = next(iter(times.values()))
    return {k: {"seconds": [round(x, 4) for x in v], "ratios": [round(a / b, 4) for a, b in zip(v, base)],
                "median_ratio": round(statistics.median(a / b for a, b in zip(v, base)), 4)} for k, v in times.items()}


def _engine(a, speed: Speed, train, val, rmap) -> Engine:
    seed_everything(0)
    # anyd_train.train's model (its defaults): the region residual, the shift, the nested tie
    cfg = ModelConfig(kind=a.model, n_regions=len(rmap), input_size=(48, 80), geo_residual="region", geo_shift=True,
                      city_tie=bool(rmap.city_levels()), city_tie_kind="nested")
    model = build_model(cfg, torch.from_numpy(train.waypoints.mean(0)),
                        city_mix_matrix(rmap, len(rmap), "nested") if cfg.city_tie else None)
    return Engine(model, lr=RECIPE.lr, momentum=RECIPE.momentum, weight_decay=RECIPE.weight_decay,
                  geo_lr_scale=RECIPE.geo_lr_scale, embedding_lr_scale=RECIPE.embedding_lr_scale, clip=RECIPE.clip,
                  schedule=Schedule(RECIPE.lr, 10_000, 100), loss_cfg=LossConfig(), val_split=val, speed=speed)


def _steps(engine: Engine, train, n: int, seed: int) -> float:
    """``n`` training steps on the batches of ``seed`` (the same for every variant of a round)."""
    rng = np.random.default_rng(seed)
    batches = [np.sort(rng.choice(len(train), RECIPE.batch, replace=False)) for _ in range(n)]
    engine.model.train()
    t = time.perf_counter()
    for idx in batches:
        engine.train_step([Part(*batch_tensors(train, idx))], {})
    return time.perf_counter() - t


def _layout_worker(a) -> int:
    """``--what layout``'s child: ``--steps`` steps after a warm-up, timed after a line on stdin."""
    torch.set_num_threads(a.worker_threads)
    train, val, rmap = _splits(a)
    engine = _engine(a, Speed(), train, val, rmap)
    _steps(engine, train, 3, 99)
    print("ready", flush=True)
    sys.stdin.readline()
    print(_steps(engine, train, a.steps, 0), flush=True)
    return 0


def _layout(a) -> dict:
    """Two runs on two cores: two 1-thread processes side by side vs one 2-thread process doing
    both runs' steps (2 × ``--steps``); the wall time of the timed part, round by round."""
    def launch(threads: int, steps: int):
        cmd = [sys.executable, "-m", "anyd_train.speed_ab", "--layout-worker", "--worker-threads", str(threads),
               "--steps", str(steps), "--model", a.model, "--regions", a.regions, "--work", a.work,
               *(["--data", a.data] if a.data else ["--frames", str(a.frames)])]
        return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT / "training")

    def timed(procs) -> float:
        for p in procs:
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError("a layout worker failed")
        t = time.perf_counter()
        for p in procs:
            p.stdin.write("\n")
            p.stdin.flush()
        for p in procs:
            p.stdout.readline()
            p.wait()
        return time.perf_counter() - t

    times = {"2 processes x 1 thread": [], "1 process x 2 threads": []}
    for r in range(a.rounds):
        order = list(times) if r % 2 == 0 else list(reversed(times))
        for v in order:
            procs = [launch(1, a.steps), launch(1, a.steps)] if v.startswith("2") else [launch(2, 2 * a.steps)]
            times[v].append(timed(procs))
        print(f"round {r + 1}: " + ", ".join(f"{k} {v[-1]:.2f}s" for k, v in times.items()), file=sys.stderr)
    return ratios(times)


def _splits(a):
    data = Path(a.data) if a.data else benchmark(Path(a.work) / f"bench-{a.frames}", a.frames)
    rmap = RegionMap.load(a.regions)
    cache = Path(a.work) / "cache"
    return (load_split(data, "train", rmap, (48, 80), cache), load_split(data, "val", rmap, (48, 80), cache), rmap)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.speed_ab", description=__doc__.split("\n\n")[0])
    p.add_argument("--what", choices=("steps", "eval", "layout"), default="steps")
    p.add_argument("--variant", action="append", help="NAME=SWITCHES (repeatable; the first is the reference) "
                   f"[default: {' '.join(DEFAULT_VARIANTS)}]")
    p.add_argument("--model", default="anyd")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--steps", type=int, default=20, help="training steps per round and variant")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads (a variant's threads:N overrides)")
    p.add_argument("--data")
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--regions", default=str(ROOT / "data" / "regions.json"))
    p.add_argument("--work", default=str(ROOT / ".anyd" / "profile"))
    p.add_argument("--json", help="also write the result here")
    p.add_argument("--layout-worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--worker-threads", type=int, default=1, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.layout_worker:
        return _layout_worker(a)
    if a.what == "layout":
        result = {"what": "layout", "steps": a.steps, "model": a.model, "variants": _layout(a)}
    else:
        torch.set_num_threads(a.threads)
        train, val, rmap = _splits(a)
        variants = [parse_variant(v) for v in (a.variant or DEFAULT_VARIANTS)]
        engines, compile_s = {}, {}
        for name, speed, _ in variants:
            engines[name] = _engine(a, speed, train, val, rmap)
            if speed.compile:  # the first calls compile (train mode; eval mode for --what eval): timed apart
                t = time.perf_counter()
                _steps(engines[name], train, 2, 99) if a.what == "steps" else engines[name].validate()
                compile_s[name] = round(time.perf_counter() - t, 1)
        times: dict[str, list[float]] = {name: [] for name, _, _ in variants}
        for r in range(a.rounds):
            for name, _, threads in (variants if r % 2 == 0 else list(reversed(variants))):
                torch.set_num_threads(threads or a.threads)
                if a.what == "steps":
                    times[name].append(_steps(engines[name], train, a.steps, r))
                else:
                    t = time.perf_counter()
                    engines[name].validate()
                    times[name].append(time.perf_counter() - t)
            print(f"round {r + 1}: " + ", ".join(f"{k} {v[-1]:.3f}s" for k, v in times.items()), file=sys.stderr)
        result = {"what": a.what, "model": a.model, "steps": a.steps if a.what == "steps" else None,
                  "train_frames": len(train), "val_frames": len(val), "threads": a.threads, "rounds": a.rounds,
                  "compile_s": compile_s, "variants": ratios(times)}
    for name, v in result["variants"].items():
        print(f"{name:<28} median {v['median_ratio']:.3f}× the first  (rounds: "
              + ", ".join(f"{x:.2f}" for x in v["ratios"]) + ")")
    for name, s in result.get("compile_s", {}).items():
        print(f"{name}: first call (compilation) {s} s")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
