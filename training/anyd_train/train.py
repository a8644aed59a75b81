"""Train one model (AnyD or a baseline) on a benchmark directory.

    python -m anyd_train.train --data .anyd/bench --regions data/regions.json \\
        --model anyd --seed 0 --out .anyd/runs/anyd-s0

Writes ``<out>/model.pt`` (checkpoint: config, weights, region vocabulary and map hash, seed,
training-data hash, validation metrics), ``<out>/metrics.json`` and ``<out>/log.jsonl``.
SGD with Nesterov momentum, linear warm-up then cosine decay; the epoch with the best balanced
validation ADE is kept, and ``--patience`` stops a run whose validation ADE has plateaued.
Everything random derives from ``--seed``, so a rerun reproduces the run.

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
import math
import os
import random
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from . import metrics
from .data import DataError, Split, load_split
from .losses import LossConfig, total_loss
from .mobilenet import MobileNetWeightsError, imagenet_weights_path
from .model import BACKBONES, CITY_TIES, GEO_RESIDUALS, KINDS, DrivingModel, ModelConfig, build_model, city_mix_matrix, count_parameters
from .regions import RegionMap, RegionMapError


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def batch_tensors(split: Split, idx: np.ndarray, region: np.ndarray | None = None):
    """Tensors of frames ``idx``; ``region`` replaces the split's region inputs when given."""
    return (
        torch.from_numpy(split.images[idx]).float().div_(255.0),
        torch.from_numpy(split.speed[idx]),
        torch.from_numpy(split.region[idx] if region is None else region),
        torch.from_numpy(split.command[idx]),
        torch.from_numpy(split.waypoints[idx]),
    )


def drop_regions(split: Split, idx: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """The batch's region inputs with a ``rate`` fraction replaced by the frame's city-level id.

    >>> from types import SimpleNamespace
    >>> sp = SimpleNamespace(region=np.array([0, 1, 2, 3]), city_level=np.array([9, 9, 8, 8]))
    >>> drop_regions(sp, np.arange(4), 1.0, np.random.default_rng(0)).tolist()
    [9, 9, 8, 8]
    >>> drop_regions(sp, np.arange(4), 0.0, np.random.default_rng(0)).tolist()
    [0, 1, 2, 3]
    """
    region = split.region[idx].copy()
    if rate > 0:
        drop = rng.random(len(idx)) < rate
        region[drop] = split.city_level[idx][drop]
    return region


def param_groups(model: DrivingModel, geo_lr_scale: float, embedding_lr_scale: float | None):
    """The parameters per top-level module (the region embedding on its own) and each group's
    learning-rate factor; ``finetune`` retrains with the same groups."""
    groups: dict[str, list] = {}
    for name, param in model.named_parameters():
        group = next((g for g in ("geo.embedding", "geo.shift") if name.startswith(g + ".")), name.split(".")[0])
        groups.setdefault(group, []).append(param)
    # geo.shift (β = W·e, additive like concat's embedding) trains at the planner's rate.
    scale = {"geo": geo_lr_scale, "geo.embedding": geo_lr_scale}
    if embedding_lr_scale is not None:
        scale["geo.embedding"] = scale["embedding"] = embedding_lr_scale
    return groups, scale


def atomic_save(obj, path: Path) -> None:
    """torch.save through a temporary file in the same directory: a kill leaves the old file whole."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


@torch.no_grad()
def predict(model: DrivingModel, split: Split, batch: int = 256) -> np.ndarray:
    """[N,3,5,2] waypoints for every frame of ``split`` (eval mode)."""
    model.eval()
    out = []
    for s in range(0, len(split), batch):
        idx = np.arange(s, min(s + batch, len(split)))
        image, speed, region, _, _ = batch_tensors(split, idx)
        out.append(model(image, speed, region).waypoints.numpy())
    return np.concatenate(out)


def load_checkpoint(path: str | Path) -> tuple[DrivingModel, dict]:
    path = Path(path)
    if path.is_dir():
        path = path / "model.pt"
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = build_model(ModelConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model, ckpt


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m anyd_train.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="benchmark directory with train/ and val/ splits")
    p.add_argument("--regions", required=True, help="region map (regions.json) giving each frame's region index")
    p.add_argument("--model", choices=KINDS, default="anyd")
    p.add_argument("--backbone", choices=BACKBONES, default=ModelConfig.backbone,
                   help="φ: the small CNN, or MobileNetV2 features[:14] (ImageNet weights) + 1×1 conv to C")
    p.add_argument("--no-pretrained", action="store_true", help="mobilenet_v2 from random weights instead of ImageNet's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=0.02)
    p.add_argument("--momentum", type=float, default=0.9)
    p.add_argument("--geo-lr-scale", type=float, default=0.1, help="learning-rate factor of the geo transformer")
    p.add_argument("--embedding-lr-scale", type=float, default=None,
                   help="learning-rate factor of the region embedding E (default: that of its module)")
    p.add_argument("--clip", type=float, default=10.0, help="gradient-norm clip, per parameter group")
    p.add_argument("--weight-decay", type=float, default=1e-4)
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
    p.add_argument("--region-dropout", type=float, default=0.0,
                   help="fraction of training frames whose region input is their city-level id (0: none); "
                        "needs a map with city-level ids")
    p.add_argument("--patience", type=int, default=0,
                   help="stop after this many epochs without a 1%% better validation ADE (0: run every epoch)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cache", default=".anyd/cache", help="where decoded images are cached ('' for none)")
    return p.parse_args(argv)


def train(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    out = Path(args.out)
    region_map = RegionMap.load(args.regions)
    if args.backbone == "mobilenet_v2" and not args.no_pretrained:
        imagenet_weights_path()  # a missing weights package fails before minutes of data loading
    size = tuple(args.input_size)
    cache = args.cache or None
    t0 = time.time()
    train_split = load_split(args.data, "train", region_map, size, cache)
    val_split = load_split(args.data, "val", region_map, size, cache)
    print(f"loaded {len(train_split)} train / {len(val_split)} val frames in {time.time() - t0:.0f}s", file=sys.stderr)

    if not 0.0 <= args.region_dropout <= 1.0:
        raise DataError(f"--region-dropout must be in [0, 1], got {args.region_dropout}")
    if args.region_dropout > 0 and (train_split.city_level < 0).any():
        raise RegionMapError(f"--region-dropout {args.region_dropout}: region map {args.regions} has no city-level "
                             "ids (built before anyd 0.2); rebuild it with `anyd regions build`")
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
    # One parameter group per top-level module (backbone, geo, embedding, planner). The geo
    # transformer's output gates every channel of F, so at the planner's step size it jolts the
    # whole network: it gets a smaller learning rate, and each group is clipped on its own so its
    # large gradients do not shrink everyone else's steps (both measured: bc 10.5 vs 11.2 after
    # 120 steps on the benchmark).
    # The region embedding gets its own group (``--embedding-lr-scale``): inside the geo transformer
    # its gradient passes through the near-identity readout, so it is tiny at the start.
    groups, scale = param_groups(model, args.geo_lr_scale, args.embedding_lr_scale)
    opt = torch.optim.SGD([{"params": ps, "name": g, "scale": scale.get(g, 1.0)} for g, ps in groups.items()],
                          lr=args.lr, momentum=args.momentum, nesterov=True, weight_decay=args.weight_decay)
    steps_per_epoch = max(1, len(train_idx) // args.batch)
    total = steps_per_epoch * args.epochs
    warmup = max(1, min(steps_per_epoch // 2, total // 10))

    def lr_at(step: int) -> float:
        if step < warmup:
            return args.lr * (step + 1) / warmup
        return args.lr * 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, total - warmup)))

    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    drop_rng = np.random.default_rng([args.seed, 1])  # its own stream: the data order is the same with or without dropout
    best = None
    step = 0
    start_epoch = 0
    records: list[dict] = []
    resume_path = out / "resume.pt"
    run_args = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items() if k not in ("threads",)}
    if resume_path.is_file():
        state = torch.load(resume_path, map_location="cpu", weights_only=False)
        if state["args"] != run_args or state["train_data_sha256"] != train_split.sha256:
            raise DataError(f"{resume_path} is from another run (other arguments or training data): "
                            f"remove {out} or choose another --out")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["rng"]
        drop_rng.bit_generator.state = state["drop_rng"]
        torch.set_rng_state(state["torch_rng"])
        best, step, start_epoch, records = state["best"], state["step"], state["epoch"], state["records"]
        print(f"resuming {out} after epoch {start_epoch}", file=sys.stderr)
    log = (out / "log.jsonl").open("w")
    for rec in records:
        log.write(json.dumps(rec) + "\n")
    log.flush()
    print(f"{cfg.architecture}: {count_parameters(model)} parameters, {steps_per_epoch} steps/epoch × {args.epochs}", file=sys.stderr)
    for epoch in range(start_epoch, args.epochs):
        if args.patience and best is not None and epoch - best[1] >= args.patience:
            print(f"validation ADE has not improved by 1% for {args.patience} epochs: stopping after epoch {epoch}",
                  file=sys.stderr)
            break
        model.train()
        perm = rng.permutation(train_idx)
        sums: dict[str, float] = {}
        te = time.time()
        for s in range(steps_per_epoch):
            idx = np.sort(perm[s * args.batch : (s + 1) * args.batch])
            region = drop_regions(train_split, idx, args.region_dropout, drop_rng) if args.region_dropout else None
            image, speed, region, command, truth = batch_tensors(train_split, idx, region)
            for g in opt.param_groups:
                g["lr"] = lr_at(step) * g["scale"]
            loss, parts = total_loss(model(image, speed, region), truth, command, region, loss_cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            for ps in groups.values():
                torch.nn.utils.clip_grad_norm_(ps, args.clip)
            opt.step()
            step += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
        train_parts = {k: v / steps_per_epoch for k, v in sums.items()}
        val = metrics.summary(predict(model, val_split), val_split.waypoints, val_split.command, val_split.cities)
        rec = {"epoch": epoch + 1, "seconds": round(time.time() - te, 1), "train": train_parts, "val_ade": val["ade"], "val_fde": val["fde"]}
        log.write(json.dumps(rec) + "\n")
        log.flush()
        records.append(rec)
        print(f"epoch {epoch + 1}/{args.epochs}: loss {train_parts['loss']:.3f} (bc {train_parts['bc']:.3f}) "
              f"val ADE {val['ade']:.3f} FDE {val['fde']:.3f} [{rec['seconds']}s]", file=sys.stderr)
        if best is None or val["ade"] < best[0]["ade"]:
            # the best epoch, but "plateau" is counted from the last 1% improvement
            improved = best is None or val["ade"] < 0.99 * best[0]["ade"]
            best = (val, epoch + 1 if improved else best[1], {k: v.clone() for k, v in model.state_dict().items()},
                    epoch + 1)
        atomic_save({"args": run_args, "train_data_sha256": train_split.sha256, "model": model.state_dict(),
                     "optimizer": opt.state_dict(), "rng": rng.bit_generator.state,
                     "drop_rng": drop_rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                     "best": best, "step": step, "epoch": epoch + 1, "records": records}, resume_path)
    log.close()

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
        "val": val,
        "loss": asdict(loss_cfg),
        "args": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
        "seconds": round(time.time() - t0, 1),
        "train_seconds": round(sum(r["seconds"] for r in records), 1),
    }
    atomic_save(ckpt, out / "model.pt")
    (out / "metrics.json").write_text(json.dumps({k: ckpt[k] for k in ("seed", "epoch", "epochs_run", "val", "train_frames",
                                                                        "seconds", "train_seconds", "train_data_sha256")}, indent=2))
    resume_path.unlink(missing_ok=True)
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
