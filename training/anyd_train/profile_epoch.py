"""Where a training epoch's time goes: decoding the frames, building the batches, the forward pass
(model, loss), the backward pass, the optimiser step, the validation pass, and what
``finetune --augment`` would add.

    python -m anyd_train.profile_epoch                  # a 3000-frame benchmark (generated once, ≈ 1 min)
    python -m anyd_train.profile_epoch --frames 600     # the SSL loop's --small size
    python -m anyd_train.profile_epoch --data .anyd/bench --regions data/regions.json --max-train 6000

Trains with ``anyd_train.train``'s engine and defaults (the recipe), one thread unless ``--threads``,
and prints each phase's seconds per epoch and share of the epoch, the first epoch (warm-up: first
calls, allocations) left out. Wall time, so a loaded machine inflates every phase: compare runs
made side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from .data import load_split
from .engine import Profile, batch_tensors
from .finetune import augment
from .recipe import SIZES
from .regions import RegionMap
from .train import parse_args as train_args
from .train import train

ROOT = Path(__file__).resolve().parents[2]
PHASES = ("batch", "forward", "loss", "backward", "step", "evaluate")


def benchmark(out: Path, frames: int) -> Path:
    """A benchmark of ``frames`` frames in ``out`` (generated unless already there): the SSL loop's
    ``--small`` cities at its size or below, else every city."""
    small = SIZES["small"]
    if not (out / "dataset.json").is_file():
        cmd = [sys.executable, "-m", "anyd_bench.generate", "--out", str(out.resolve()), "--frames", str(frames),
               "--seed", "0", "--videos-per-city", "0", "--overwrite"]
        cmd += ["--cities", small.cities] if frames <= small.frames else []
        env = dict(os.environ, PYTHONPATH=str(ROOT / "training") + os.pathsep + os.environ.get("PYTHONPATH", ""))
        subprocess.run(cmd, cwd=ROOT / "training", env=env, check=True, stdout=subprocess.DEVNULL)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.profile_epoch", description=__doc__.split("\n\n")[0],
                                epilog="Other arguments go to anyd_train.train (e.g. --model planner, --batch 128).")
    p.add_argument("--data", help="benchmark directory [default: one of --frames frames, generated under --work]")
    p.add_argument("--frames", type=int, default=3000, help="the generated benchmark's frames")
    p.add_argument("--regions", default=str(ROOT / "data" / "regions.json"))
    p.add_argument("--work", default=str(ROOT / ".anyd" / "profile"), help="the generated benchmark and the cache")
    p.add_argument("--epochs", type=int, default=3, help="epochs to train (the first is not counted)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="also write the split here")
    a, rest = p.parse_known_args(argv)
    work = Path(a.work)
    data = Path(a.data) if a.data else benchmark(work / f"bench-{a.frames}", a.frames)
    cache = work / "cache"
    torch.set_num_threads(a.threads)

    with tempfile.TemporaryDirectory() as run:
        args = train_args(["--data", str(data), "--regions", a.regions, "--out", run, "--cache", str(cache),
                           "--epochs", str(a.epochs), "--patience", "0", "--threads", str(a.threads), *rest])
        # decoding, once: what a run without the cache pays before its first epoch
        rmap = RegionMap.load(a.regions)
        t = time.perf_counter()
        splits = [load_split(data, s, rmap, tuple(args.input_size), None) for s in ("train", "val")]
        decode = time.perf_counter() - t
        load_split(data, "train", rmap, tuple(args.input_size), cache)  # fill the cache
        load_split(data, "val", rmap, tuple(args.input_size), cache)
        prof = Profile()
        ckpt = train(args, profile=prof)
    
    train_split = splits[0]
    steps = max(1, min(len(train_split), args.max_train or len(train_split)) // args.batch)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(steps):
        image = batch_tensors(train_split, np.sort(rng.choice(len(train_split), args.batch, replace=False)))[0]
        augment(image, rng)
    aug = time.perf_counter() - t

    marks = prof.epochs
    first, last = (marks[0], marks[-1]) if len(marks) > 1 else ({}, marks[-1])  # one epoch: counted, warm-up and all
    n = max(1, len(marks) - 1)
    per = {k: (last.get(k, 0.0) - first.get(k, 0.0)) / n for k in (*PHASES, "epoch")}
    epoch = per.pop("epoch")
    per["other"] = max(0.0, epoch - sum(per.values()))
    print(f"{ckpt['config']['kind']}, {len(train_split)} train / {len(splits[1])} val frames, batch {args.batch}, "
          f"{steps} steps/epoch, {a.threads} thread(s), mean of {n} epoch(s) after the first: {epoch:.2f} s/epoch "
          f"(the first: {marks[0]['epoch']:.2f} s)")
    print(f"{'phase':<36}{'s/epoch':>9}{'share':>8}")
    what = {"batch": "batch (draw frames, uint8 → float)", "forward": "forward (model)", "loss": "forward (loss)",
            "backward": "backward", "step": "optimiser (clip per group, SGD)", "evaluate": "evaluation (val split)",
            "other": "other (schedule, loss sums)"}
    for k, v in per.items():
        print(f"{what[k]:<36}{v:>9.3f}{v / epoch:>8.1%}")
    print(f"{'once per run: decode the frames':<36}{decode:>9.3f}   (PNG → {args.input_size[0]}×{args.input_size[1]}, "
          f"train + val; the cache then loads in {prof.seconds['load']:.3f} s)")
    print(f"{'finetune --augment would add':<36}{aug:>9.3f}{aug / epoch:>8.1%}")
    if a.json:
        Path(a.json).write_text(json.dumps({"epoch_s": epoch, "phases_s": per, "decode_once_s": decode,
                                            "cached_load_s": prof.seconds["load"], "augment_s": aug, "steps": steps,
                                            "threads": a.threads, "epochs_counted": n, "first_epoch_s": marks[0]["epoch"],
                                            "train_frames": len(train_split), "val_frames": len(splits[1]),
                                            "model": ckpt["config"]["kind"], "batch": args.batch},
                                           indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
