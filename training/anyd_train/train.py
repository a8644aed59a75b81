"""Train one model (AnyD or a baseline) on a benchmark directory.

    python -m anyd_train.train --data .anyd/bench --regions data/regions.json \\
        --model anyd --seed 0 --out .anyd/runs/anyd-s0

Writes ``<out>/model.pt`` (checkpoint: config, weights, region vocabulary and map hash, seed,
training-data hash, validation metrics), ``<out>/metrics.json`` and ``<out>/log.jsonl``.
SGD with Nesterov momentum, linear warm-up then cosine decay; the epoch with the best balanced
validation ADE is kept; ``--patience`` stops a run whose validation ADE has not improved by 1 % for
that many epochs, ``--flat`` one whose curve moved less than that fraction over the last three
(``engine.stop_reason``), and ``metrics.json`` records which (``stopped_by``: ``patience``,
``flat`` or ``epoch_cap``).
Everything random derives from ``--seed``, so a rerun reproduces the run. The defaults are the
recipe (``anyd_train.recipe``: Table 2's, ``run_all.sh``'s and the SSL loop's CL runs); the epoch
loop is ``anyd_train.engine``'s, which ``finetune`` shares.

**Region dropout** (``--region-dropout``): on that fraction of training frames the region input is
the frame's city-level id (the city code in the map's vocabulary) instead of its neighbourhood, so
the model also learns what to do when only the city is known (a frame without GPS).

**Resumption**: after every epoch the whole state (weights, optimiser, random generators, best
epoch, log) is written atomically to ``<out>/resume.pt``; a run started again with the same
arguments continues from there, and gives the same result as an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from .data import DataError, load_split
from .engine import (Engine, Part, Profile, Schedule, add_speed_args, atomic_save, batch_tensors, drop_regions, phase,
                     seed_everything, speed_of, warmup_steps)
from .losses import LossConfig
from .mobilenet import MobileNetWeightsError, imagenet_weights_path
from .model import BACKBONES, CITY_TIES, GEO_RESIDUALS, KINDS, ModelConfig, build_model, city_mix_matrix, count_parameters
from .recipe import DEFAULT as RECIPE
from .regions import RegionMap, RegionMapError


def _lr_scale(value: str) -> float | None:
    """``--embedding-lr-scale``: a factor, or ``module`` (None: the embedding at its module's rate)."""
    return None if value == "module" else float(value)


class _ShowDefaults(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows the defaults (most are the recipe's, written nowhere here), where there is one."""

    def _get_help_string(self, action):
        return action.help if action.default is None or action.default is False else super()._get_help_string(action)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m anyd_train.train", description=__doc__.split("\n\n")[0],
                                formatter_class=_ShowDefaults)
    p.add_argument("--data", required=True, help="benchmark directory with train/ and val/ splits")
    p.add_argument("--regions", required=True, help="region map (regions.json) giving each frame's region index")
    p.add_argument("--model", choices=KINDS, default="anyd")
    p.add_argument("--backbone", choices=BACKBONES, default=ModelConfig.backbone,
                   help="φ: the small CNN, or MobileNetV2 features[:14] (ImageNet weights) + 1×1 conv to C")
    p.add_argument("--no-pretrained", action="store_true", help="mobilenet_v2 from random weights instead of ImageNet's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument("--epochs", type=int, default=RECIPE.epochs, help="at most this many epochs")
    p.add_argument("--batch", type=int, default=RECIPE.batch, help="frames per step")
    p.add_argument("--lr", type=float, default=RECIPE.lr, help="peak learning rate (warm-up, then cosine to 0)")
    p.add_argument("--momentum", type=float, default=RECIPE.momentum, help="Nesterov momentum")
    p.add_argument("--geo-lr-scale", type=float, default=RECIPE.geo_lr_scale, help="learning-rate factor of the geo transformer")
    p.add_argument("--embedding-lr-scale", type=_lr_scale, default=RECIPE.embedding_lr_scale,
                   help="learning-rate factor of the region embedding E and the shift β ('module': that of its module, "
                        "the default before the recipe)")
    p.add_argument("--clip", type=float, default=RECIPE.clip, help="gradient-norm clip, per parameter group")
    p.add_argument("--weight-decay", type=float, default=RECIPE.weight_decay, help="SGD's weight decay")
    p.add_argument("--input-size", type=int, nargs=2, default=(48, 80), metavar=("H", "W"),
                   help="model input (frames are resized on load; the benchmark renders 96×160, so half)")
    p.add_argument("--gate-init-std", type=float, default=ModelConfig.gate_init_std,
                   help="std of the geo transformer's readout weights at init (the gate starts at 1 ± this)")
    p.add_argument("--geo-residual", choices=GEO_RESIDUALS, default="region",
                   help="the geo transformer's residual stream: 'region' (z_g + Attn, the default) or 'image' "
                        "(z_I + Attn, anyd ≤ 0.3)")
    p.add_argument("--no-geo-shift", action="store_true",
                   help="gate only (anyd ≤ 0.3): no additive per-channel shift from the geo transformer")
    p.add_argument("--city-tie", choices=(*CITY_TIES, "none"), default="nested",
                   help="ties between a city's embedding rows: 'mix' (the city-level row = its own + the trace-weighted "
                        "mean of its neighbourhoods'), 'nested' (each region's row = its own + its city's), "
                        "'none' (free rows, anyd ≤ 0.3)")
    p.add_argument("--channels", type=int, default=ModelConfig.channels, help="C, channels of the backbone features")
    p.add_argument("--max-train", type=int, default=0, help="use at most this many training frames (0: all); "
                   "the subset is fixed (seed 0) so every model and seed sees the same frames")
    p.add_argument("--supervise", choices=("all", "command"), default="all")
    p.add_argument("--lambda-cmd", type=float, default=LossConfig.lambda_cmd)
    p.add_argument("--lambda-geo", type=float, default=LossConfig.lambda_geo)
    p.add_argument("--region-dropout", type=float, default=RECIPE.region_dropout,
                   help="fraction of training frames whose region input is their city-level id (0: none); "
                        "needs a map with city-level ids")
    p.add_argument("--patience", type=int, default=RECIPE.patience,
                   help="stop after this many epochs without a 1%% better validation ADE (0: run every epoch)")
    p.add_argument("--flat", type=float, default=RECIPE.flat,
                   help="stop once validation ADE moved less than this fraction over the last three epochs (0: never)")
    p.add_argument("--min-epochs", type=int, default=RECIPE.min_epochs,
                   help="no stop by --patience or --flat before this many epochs (the cosine's first half)")
    add_speed_args(p, RECIPE)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cache", default=".anyd/cache", help="where decoded images are cached ('' for none)")
    return p.parse_args(argv)


def train(args: argparse.Namespace, profile: Profile | None = None) -> dict:
    """Train the run ``args`` asks for (``parse_args``); ``profile`` times the engine's phases."""
    torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    out = Path(args.out)
    region_map = RegionMap.load(args.regions)
    if args.backbone == "mobilenet_v2" and not args.no_pretrained:
        imagenet_weights_path()  # a missing weights package fails before minutes of data loading
    size = tuple(args.input_size)
    cache = args.cache or None
    t0 = time.time()
    with phase(profile, "load"):
        train_split = load_split(args.data, "train", region_map, size, cache)
        val_split = load_split(args.data, "val", region_map, size, cache)
    print(f"loaded {len(train_split)} train / {len(val_split)} val frames in {time.time() - t0:.0f}s", file=sys.stderr)

    if not 0.0 <= args.region_dropout <= 1.0:
        raise DataError(f"--region-dropout must be in [0, 1], got {args.region_dropout}")
    if args.region_dropout > 0 and (train_split.city_level < 0).any():
        raise RegionMapError(f"--region-dropout {args.region_dropout}: region map {args.regions} has no city-level "
                             "ids (built before anyd 0.2); rebuild it with `anyd regions build`, or train with "
                             "--region-dropout 0")
    train_idx = np.arange(len(train_split))
    if args.max_train and args.max_train < len(train_idx):
        train_idx = np.sort(np.random.default_rng(0).permutation(len(train_idx))[: args.max_train])

    cfg = ModelConfig(kind=args.model, n_regions=len(region_map), input_size=size, channels=args.channels, backbone=args.backbone,
                      gate_init_std=args.gate_init_std, geo_residual=args.geo_residual, geo_shift=not args.no_geo_shift,
                      city_tie=args.city_tie != "none" and bool(region_map.city_levels()),
                      city_tie_kind=args.city_tie if args.city_tie != "none" else "mix")
    mean_wp = torch.from_numpy(train_split.waypoints[train_idx].mean(0))
    city_mix = city_mix_matrix(region_map, len(region_map), cfg.city_tie_kind) if cfg.city_tie else None
    model = build_model(cfg, mean_wp, city_mix)
    if cfg.backbone == "mobilenet_v2" and not args.no_pretrained:
        model.backbone.load_imagenet_weights()
    loss_cfg = LossConfig(lambda_cmd=args.lambda_cmd, lambda_geo=args.lambda_geo, supervise=args.supervise)
    steps_per_epoch = max(1, len(train_idx) // args.batch)
    total = steps_per_epoch * args.epochs
    engine = Engine(model, lr=args.lr, momentum=args.momentum, weight_decay=args.weight_decay,
                    geo_lr_scale=args.geo_lr_scale, embedding_lr_scale=args.embedding_lr_scale, clip=args.clip,
                    schedule=Schedule(args.lr, total, warmup_steps(steps_per_epoch, total)), loss_cfg=loss_cfg,
                    val_split=val_split, profile=profile, speed=speed_of(args))

    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    drop_rng = np.random.default_rng([args.seed, 1])  # its own stream: the data order is the same with or without dropout

    def batches(epoch: int):
        """An epoch: a permutation of the training frames in batches of ``--batch`` (the rest left out)."""
        perm = rng.permutation(train_idx)
        for s in range(steps_per_epoch):
            idx = np.sort(perm[s * args.batch : (s + 1) * args.batch])
            region = drop_regions(train_split, idx, args.region_dropout, drop_rng) if args.region_dropout else None
            yield [Part(*batch_tensors(train_split, idx, region))]

    run_args = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items() if k not in ("threads",)}
    print(f"{cfg.architecture}: {count_parameters(model)} parameters, {steps_per_epoch} steps/epoch × {args.epochs}", file=sys.stderr)
    best, records = engine.fit(args.epochs, steps_per_epoch, batches, patience=args.patience, flat=args.flat,
                               min_epochs=args.min_epochs, out=out,
                               identity={"args": run_args, "train_data_sha256": train_split.sha256},
                               rngs={"rng": rng, "drop_rng": drop_rng})

    val, _, state, best_epoch = best
    ckpt = {
        "config": cfg.to_dict(),
        "state_dict": state,
        "vocabulary": region_map.vocabulary,
        "region_map_hash": region_map.content_hash,
        "seed": args.seed,
        "train_data_sha256": train_split.sha256,
        "train_frames": int(len(train_idx)),
        "epoch": best_epoch,
        "epochs_run": len(records),
        "stopped_by": engine.stopped_by,
        "steps": steps_per_epoch * len(records),
        "val": val,
        "loss": asdict(loss_cfg),
        "args": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
        "seconds": round(time.time() - t0, 1),
        "train_seconds": round(sum(r["seconds"] for r in records), 1),
    }
    atomic_save(ckpt, out / "model.pt")
    (out / "metrics.json").write_text(json.dumps({k: ckpt[k] for k in ("seed", "epoch", "epochs_run", "stopped_by", "steps",
                                                                        "val", "train_frames",
                                                                        "seconds", "train_seconds", "train_data_sha256")}, indent=2))
    (out / "resume.pt").unlink(missing_ok=True)
    print(f"saved {out / 'model.pt'} (best epoch {best_epoch}: val ADE {val['ade']:.3f} FDE {val['fde']:.3f}, {ckpt['seconds']}s)", file=sys.stderr)
    return ckpt


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        train(args)
    except (DataError, RegionMapError, MobileNetWeightsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
