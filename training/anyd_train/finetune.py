"""Retrain a model on top of its checkpoint for a fixed number of steps, on the labelled train
split and, optionally, pseudo-labelled video frames: the semi-supervised step of AnyD §4 (the
paper: lr 1e-3 for 500 iterations on top of the supervised model).

    python -m anyd_train.finetune --init .anyd/ssl/runs/cl-s0 --data .anyd/ssl/bench \\
        --regions .anyd/ssl/regions.json --pseudo .anyd/ssl/pseudo --pool .anyd/ssl/pool \\
        --labels kept --out .anyd/ssl/runs/ssl-filtered-s0

``--pseudo`` is an ``anyd pseudolabel run`` output directory: ``labels.jsonl`` (kept) and, with
``--labels all``, ``rejected.jsonl`` too. Its records are grouped by frame: a frame's three branches
are its targets, and a branch whose label the filter rejected is masked out of the loss. The
frames' pixels are decoded from the clips under ``--pool`` (the ids are ``<video>#<frame>``), and
each frame's region input is the one the pseudo-labeller used (``region_index``: the city-level id
for clips without GPS). Each batch holds ``--pseudo-share`` of pseudo-labelled frames, so the
schedule is the same however many labels the filter kept. Without ``--pseudo`` (or with share 0)
this continues supervised training under the same schedule: the control that separates the gain
of the pseudo-labels from that of more steps. With ``--pseudo-added K`` instead, every batch is the
control's own (the same labelled frames, region dropout and augmentation, drawn from the same
streams) with K pseudo-labelled frames added: the pseudo-labels are then the only difference.

**The full budget** (``--epochs N``, the noisy-student recipe): instead of ``--steps``, N epochs of
the CL run's length (its train split / ``--batch`` steps each), a linear warm-up over half an epoch
then cosine to 0, the validation ADE after every epoch, the best epoch kept and ``--patience``: the
epoch loop of ``anyd_train.train``, both ``anyd_train.engine``'s; with ``--augment`` every input of a batch, labelled
and pseudo-labelled, is perturbed (``augment``: colour jitter, sensor noise, small shifts and zooms,
none of which moves a BEV waypoint). A killed full-budget run started again with the same arguments
resumes after its last epoch (``<out>/resume.pt``), to the same weights.

Writes ``<out>/model.pt`` (the format of ``anyd_train.train``, evaluated by ``anyd_train.evaluate
--run``), ``<out>/metrics.json`` and, with ``--epochs``, ``<out>/log.jsonl``. Everything random
derives from ``--seed``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import COMMANDS, N_WAYPOINTS, metrics  # noqa: F401 - metrics: tests patch finetune.metrics.summary
from .data import DataError, load_split
from .engine import (Engine, Part, Schedule, add_speed_args, atomic_save, batch_tensors, drop_regions, load_checkpoint,
                     seed_everything, speed_of, warmup_steps)
from .losses import LossConfig
from .recipe import DEFAULT as RECIPE
from .regions import RegionMap, RegionMapError
from .video_frames import decode_clip  # the pseudo-labelled frames' pixels, as anyd made them


@dataclass
class PseudoSet:
    """Pseudo-labelled frames, aligned arrays as ``data.Split`` plus ``mask`` [N,3] float32 (1 = the
    branch's label is a target)."""

    ids: list[str]
    cities: list[str]
    images: np.ndarray
    command: np.ndarray
    speed: np.ndarray
    region: np.ndarray
    waypoints: np.ndarray
    mask: np.ndarray
    sha256: str

    def __len__(self) -> int:
        return len(self.ids)


def read_labels(pseudo_dir: str | Path, which: str) -> list[dict]:
    """The run's label records: ``kept`` (labels.jsonl) or ``all`` (labels.jsonl + rejected.jsonl)."""
    if which not in ("kept", "all"):
        raise DataError(f"--labels must be 'kept' or 'all', got {which!r}")
    d = Path(pseudo_dir)
    files = [d / "labels.jsonl"] + ([d / "rejected.jsonl"] if which == "all" else [])
    out = []
    for f in files:
        if not f.is_file():
            raise DataError(f"{f} does not exist: is {d} the --out of a finished `anyd pseudolabel run`?")
        with f.open() as fh:
            for n, line in enumerate(fh, 1):
                if line.strip():
                    try:
                        out.append(json.loads(line))
                    except json.JSONDecodeError as err:
                        raise DataError(f"{f}:{n}: not valid JSON: {err}") from None
    return out


def load_pseudo(pseudo_dir: str | Path, pool_dir: str | Path, which: str, size: tuple[int, int],
                cache_dir: str | Path | None = None) -> PseudoSet:
    """Group a run's label records by frame (in the run's order) and decode their pixels."""
    records = read_labels(pseudo_dir, which)
    records.sort(key=lambda r: (r["seq"], COMMANDS.index(r["command"])))
    order: dict[str, int] = {}
    ids, cities, speeds, regions, wps, masks, cmds = [], [], [], [], [], [], []
    for r in records:
        fid = r["id"]
        if fid not in order:
            order[fid] = len(ids)
            ids.append(fid)
            cities.append(r["city"])
            speeds.append(float(r["speed"]))
            regions.append(int(r["region_index"]))
            wps.append(np.zeros((len(COMMANDS), N_WAYPOINTS, 2), np.float32))
            masks.append(np.zeros(len(COMMANDS), np.float32))
            cmds.append(COMMANDS.index(r["command"]))
        i, b = order[fid], COMMANDS.index(r["command"])
        if masks[i][b]:
            raise DataError(f"{pseudo_dir}: frame {fid!r} has two labels for the {r['command']!r} branch")
        wps[i][b] = np.asarray(r["waypoints"], np.float32)
        masks[i][b] = 1.0
    digest = hashlib.sha256(json.dumps([ids, [m.tolist() for m in masks]]).encode())
    for w in wps:
        digest.update(w.tobytes())
    sha = digest.hexdigest()

    pool = Path(pool_dir)
    by_video: dict[str, list[tuple[int, int]]] = {}
    for n, fid in enumerate(ids):
        video, sep, index = fid.rpartition("#")
        if not sep or not index.isdigit():
            raise DataError(f"{pseudo_dir}: frame id {fid!r} is not a video frame (<video>#<index>)")
        by_video.setdefault(video, []).append((n, int(index)))
    cache = Path(cache_dir) / f"pseudo-{sha[:16]}-{size[0]}x{size[1]}.npy" if cache_dir else None
    if cache is not None and cache.is_file():
        images = np.load(cache)
    else:
        paths = {m["video"]: pool / m["path"] for m in read_jsonl_videos(pool / "manifest.jsonl")}
        images = np.empty((len(ids), 3, *size), np.uint8)
        for video, items in by_video.items():
            if video not in paths:
                raise DataError(f"{pseudo_dir}: video {video!r} is not in {pool / 'manifest.jsonl'}")
            frames = decode_clip(paths[video], size)
            for n, index in items:
                if index >= len(frames):
                    raise DataError(f"{paths[video]} has {len(frames)} frames, the labels name frame {index}")
                images[n] = frames[index]
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, images)
            tmp.replace(cache)
    return PseudoSet(ids, cities, images, np.asarray(cmds, np.int64), np.asarray(speeds, np.float32),
                     np.asarray(regions, np.int64), np.stack(wps) if wps else np.zeros((0, 3, N_WAYPOINTS, 2), np.float32),
                     np.stack(masks) if masks else np.zeros((0, 3), np.float32), sha)


def read_jsonl_videos(path: Path) -> list[dict]:
    if not path.is_file():
        raise DataError(f"{path} does not exist")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


AUGMENT = {"brightness": (0.7, 1.3), "contrast": (0.7, 1.3), "saturation": (0.7, 1.3), "channel_gain": (0.92, 1.08),
           "noise_std": (0.0, 0.03), "shift_px": (3.0, 2.0), "zoom": (1.0, 1.1)}
"""The input augmentation of ``--augment`` (per frame; the model's 48×80 input): brightness, contrast
and saturation factors, a per-channel gain (a colour cast), Gaussian noise (std in [0, 1] units),
a shift of up to ±3 px across and ±2 px up/down and a zoom of up to 10 % (the image edges
repeated). A shift is a small change of the mount's yaw or pitch, a zoom one of its field of view:
the car's path in its own frame is the same, so the waypoints stay the labels. No flip (it would
mirror the path and the side of the road)."""


def augment(image: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """``AUGMENT`` applied to a batch [N,3,H,W] in [0, 1], every frame its own draw from ``rng``.

    >>> x = torch.rand(4, 3, 48, 80)
    >>> y = augment(x, np.random.default_rng(0))
    >>> tuple(y.shape), bool(y.min() >= 0 and y.max() <= 1), bool((y - x).abs().mean() > 0.01)
    ((4, 3, 48, 80), True, True)
    """
    n, _, h, w = image.shape
    a = AUGMENT

    def u(key, size=(n,)):
        lo, hi = a[key]
        return torch.from_numpy(rng.uniform(lo, hi, size).astype(np.float32))

    bright, contrast, sat = u("brightness"), u("contrast"), u("saturation")
    gain = u("channel_gain", (n, 3))
    noise_std = u("noise_std")
    zoom = u("zoom")
    sx, sy = a["shift_px"]
    tx = torch.from_numpy(rng.uniform(-sx, sx, n).astype(np.float32)) * 2.0 / w
    ty = torch.from_numpy(rng.uniform(-sy, sy, n).astype(np.float32)) * 2.0 / h
    noise = torch.from_numpy(rng.standard_normal((n, 3, h, w)).astype(np.float32))
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = 1.0 / zoom
    theta[:, 1, 1] = 1.0 / zoom
    theta[:, 0, 2] = tx
    theta[:, 1, 2] = ty
    grid = torch.nn.functional.affine_grid(theta, list(image.shape), align_corners=False)
    x = torch.nn.functional.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)
    x = x * bright[:, None, None, None]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = mean + (x - mean) * contrast[:, None, None, None]
    grey = x.mean(dim=1, keepdim=True)
    x = grey + (x - grey) * sat[:, None, None, None]
    x = x * gain[:, :, None, None] + noise * noise_std[:, None, None, None]
    return x.clamp_(0.0, 1.0)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m anyd_train.finetune", description=__doc__.split("\n\n")[0])
    p.add_argument("--init", required=True, help="run directory (or model.pt) to start from")
    p.add_argument("--data", required=True, help="benchmark directory with train/ and val/")
    p.add_argument("--regions", required=True, help="the region map the --init model was trained with")
    p.add_argument("--pseudo", help="an `anyd pseudolabel run` --out directory (none: labelled frames only)")
    p.add_argument("--pool", help="the clips the pseudo-labels are of (manifest.jsonl + *.mp4)")
    p.add_argument("--labels", choices=("kept", "all"), default="kept",
                   help="which pseudo-labels: the filter's kept ones, or all (the unfiltered control)")
    p.add_argument("--pseudo-share", type=float,
                   help=f"fraction of each batch of --batch frames that is pseudo-labelled [default: {RECIPE.pseudo_share}]")
    p.add_argument("--pseudo-added", type=int, default=0, metavar="K",
                   help="instead of --pseudo-share: K pseudo-labelled frames added to every batch of --batch labelled "
                        "ones, which are then the control's own batches (0: --pseudo-share)")
    p.add_argument("--steps", type=int, default=RECIPE.steps, help="fixed-step recipe: this many steps (the paper's 500)")
    p.add_argument("--epochs", type=int, default=0,
                   help="full budget instead of --steps: this many epochs of the CL run's length, warm-up and "
                        "cosine, best validation epoch kept (0: the fixed-step recipe)")
    p.add_argument("--patience", type=int, default=0,
                   help="with --epochs: stop after this many epochs without a 1%% better validation ADE (0: never)")
    p.add_argument("--flat", type=float, default=0.0,
                   help="with --epochs: stop once validation ADE moved less than this fraction over the last three "
                        "epochs (0: never; the SSL loop passes the recipe's)")
    p.add_argument("--min-epochs", type=int, default=0,
                   help="with --epochs: no stop by --patience or --flat before this many epochs (the SSL loop passes "
                        "the recipe's)")
    add_speed_args(p, RECIPE)
    p.add_argument("--augment", action="store_true",
                   help="perturb every input (colour, noise, small shifts and zooms: AUGMENT), the noisy student")
    p.add_argument("--batch", type=int, default=RECIPE.batch, help="labelled frames per step; an epoch is the train "
                   "split / this (the CL run's, at the recipe's batch)")
    p.add_argument("--lr", type=float, default=RECIPE.ft_lr,
                   help="peak learning rate (cosine decay to 0 over --steps; the paper's 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cache", default=".anyd/cache", help="where decoded images are cached ('' for none)")
    return p.parse_args(argv)


def finetune(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    if args.pseudo_added and args.pseudo_share is not None:
        raise DataError("--pseudo-share and --pseudo-added exclude each other: give one")
    if args.pseudo_added < 0:
        raise DataError(f"--pseudo-added must be >= 0, got {args.pseudo_added}")
    share = RECIPE.pseudo_share if args.pseudo_share is None else args.pseudo_share
    if not 0.0 <= share < 1.0:
        raise DataError(f"--pseudo-share must be in [0, 1), got {share}")
    if args.steps < 1 or args.batch < 2:
        raise DataError(f"--steps must be >= 1 and --batch >= 2, got {args.steps} and {args.batch}")
    t0 = time.time()
    model, init = load_checkpoint(args.init)
    region_map = RegionMap.load(args.regions)
    region_map.check_vocabulary(init["vocabulary"], f"checkpoint {args.init}")
    size = tuple(model.cfg.input_size)
    cache = args.cache or None
    train_split = load_split(args.data, "train", region_map, size, cache)
    val_split = load_split(args.data, "val", region_map, size, cache)
    pseudo = None
    if args.pseudo and (share > 0 or args.pseudo_added):
        if not args.pool:
            raise DataError("--pseudo needs --pool (the clips the labels are of)")
        pseudo = load_pseudo(args.pseudo, args.pool, args.labels, size, cache)
        if len(pseudo) == 0:
            raise DataError(f"{args.pseudo}: no {args.labels} pseudo-labels to train on")
    added = bool(args.pseudo_added) and pseudo is not None
    if pseudo is None:
        n_lab, n_pseudo = args.batch, 0
    elif added:  # on top of the control's batch
        n_lab, n_pseudo = args.batch, args.pseudo_added
    else:  # a share of the batch
        n_pseudo = round(args.batch * share)
        n_lab = args.batch - n_pseudo
    if args.epochs < 0 or args.patience < 0:
        raise DataError(f"--epochs and --patience must be >= 0, got {args.epochs} and {args.patience}")
    steps_per_epoch = max(1, len(train_split) // args.batch)  # the CL run's epoch
    total = steps_per_epoch * args.epochs if args.epochs else args.steps
    print(f"finetune {args.init} → {args.out}: {len(train_split)} labelled frames"
          + (f", {len(pseudo)} pseudo-labelled frames ({int(pseudo.mask.sum())} labels, {args.labels})" if pseudo else "")
          + (f"; {args.epochs} epochs × {steps_per_epoch} steps" if args.epochs else f"; {args.steps} steps")
          + f" of {n_lab}+{n_pseudo}" + (", augmented" if args.augment else ""), file=sys.stderr)

    loss_cfg = LossConfig(**{k: v for k, v in init["loss"].items() if k in LossConfig.__dataclass_fields__})
    if loss_cfg.supervise != "all":
        raise DataError("pseudo-labels give all three branches: the --init model must be trained with supervise=all")
    targs = init["args"]  # the CL run's optimiser: its momentum, weight decay, groups and clip
    schedule = Schedule(args.lr, total, warmup_steps(steps_per_epoch, total) if args.epochs else 0)
    engine = Engine(model, lr=args.lr, momentum=targs["momentum"], weight_decay=targs["weight_decay"],
                    geo_lr_scale=targs["geo_lr_scale"], embedding_lr_scale=targs.get("embedding_lr_scale"),
                    clip=targs["clip"], schedule=schedule, loss_cfg=loss_cfg, val_split=val_split,
                    augment=augment if args.augment else None, speed=speed_of(args))
    rate = float(targs.get("region_dropout") or 0.0)
    rng = np.random.default_rng([args.seed, 2])
    aug_rng = np.random.default_rng([args.seed, 3])  # its own stream: the batches are the same with or without
    # --pseudo-added draws and perturbs the pseudo-labelled frames from streams of their own, so the
    # labelled part of every batch (its frames, their region dropout and augmentation) is the control's
    pseudo_rng = np.random.default_rng([args.seed, 4]) if added else rng
    pseudo_aug_rng = np.random.default_rng([args.seed, 5]) if added else aug_rng

    def batches(epoch: int):
        """Every step its own draw: ``n_lab`` labelled frames (with the CL run's region dropout) and
        ``n_pseudo`` pseudo-labelled ones; added frames are a part of their own, a share is one part."""
        while True:
            idx = np.sort(rng.choice(len(train_split), n_lab, replace=False))
            region = drop_regions(train_split, idx, rate, rng)  # the region dropout the model was trained with
            lab = Part(*batch_tensors(train_split, idx, region), torch.ones(n_lab, len(COMMANDS)), aug_rng)
            if not n_pseudo:
                yield [lab]
                continue
            pidx = np.sort(pseudo_rng.choice(len(pseudo), n_pseudo, replace=len(pseudo) < n_pseudo))
            extra = Part(*batch_tensors(pseudo, pidx), torch.from_numpy(pseudo.mask[pidx]), pseudo_aug_rng)
            yield [lab, extra] if added else [lab.cat(extra)]

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    val0 = engine.validate()
    te = time.time()
    records: list[dict] = []
    best_epoch = None
    if not args.epochs:
        sums = engine.train_steps(args.steps, batches)
        train_mean = {k: v / args.steps for k, v in sums.items()}
        val = engine.validate()
    else:
        run_args = {k: v for k, v in vars(args).items() if k not in ("threads",)}
        rngs = {"rng": rng, "aug_rng": aug_rng}
        if added:  # their streams are their own: a resumed run restores them too
            rngs.update(pseudo_rng=pseudo_rng, pseudo_aug_rng=pseudo_aug_rng)
        best, records = engine.fit(args.epochs, steps_per_epoch, batches, patience=args.patience, flat=args.flat,
                                   min_epochs=args.min_epochs, out=out,
                                   identity={"args": run_args,
                                             "data": [train_split.sha256, pseudo.sha256 if pseudo else None]},
                                   rngs=rngs)
        val, _, state, best_epoch = best
        model.load_state_dict(state)
        n_ep = max(1, len(records))
        train_mean = {k: sum(r["train"].get(k, 0.0) for r in records) / n_ep for k in records[-1]["train"]}
    seconds = round(time.time() - te, 1) if not records else round(sum(r["seconds"] for r in records), 1)
    print(f"val ADE {val0['ade']:.3f} → {val['ade']:.3f} in {seconds}s", file=sys.stderr)
    curve = [r["val_ade"] for r in records]
    ckpt = dict(init)
    ckpt.update({
        "state_dict": {k: v.clone() for k, v in model.state_dict().items()},
        "val": val,
        "finetune": {
            "init": str(args.init), "init_val": val0, "steps": args.steps if not args.epochs else steps_per_epoch * len(records),
            "epochs": args.epochs, "epochs_run": len(records), "best_epoch": best_epoch, "val_curve": curve,
            "stopped_by": engine.stopped_by if args.epochs else None, "flat": args.flat,
            # the plateau test of the README: the last epoch changed the validation ADE by under 1 %
            "last_epoch_change": (curve[-1] / curve[-2] - 1.0) if len(curve) >= 2 else None,
            "patience": args.patience, "augment": AUGMENT if args.augment else None,
            "batch": args.batch, "lr": args.lr,
            "pseudo": args.pseudo if pseudo is not None else None, "labels": args.labels if pseudo is not None else None,
            "pseudo_share": n_pseudo / (n_lab + n_pseudo), "pseudo_added": n_pseudo if added else 0,
            "labelled_per_step": n_lab, "pseudo_frames": len(pseudo) if pseudo is not None else 0,
            "pseudo_labels": int(pseudo.mask.sum()) if pseudo is not None else 0,
            "pseudo_sha256": pseudo.sha256 if pseudo is not None else None, "seed": args.seed,
            "train": train_mean, "seconds": seconds,
        },
        "seconds": round(time.time() - t0, 1),
    })
    atomic_save(ckpt, out / "model.pt")
    (out / "metrics.json").write_text(json.dumps({"val": val, **ckpt["finetune"]}, indent=2))
    (out / "resume.pt").unlink(missing_ok=True)
    return ckpt


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        finetune(args)
    except (DataError, RegionMapError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
