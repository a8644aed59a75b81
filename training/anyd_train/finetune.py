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
of the pseudo-labels from that of more steps.

Writes ``<out>/model.pt`` (the format of ``anyd_train.train``, evaluated by ``anyd_train.evaluate
--run``) and ``<out>/metrics.json``. Everything random derives from ``--seed``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from . import COMMANDS, N_WAYPOINTS, metrics
from .data import DataError, load_split
from .losses import LossConfig, total_loss
from .regions import RegionMap, RegionMapError
from .train import atomic_save, batch_tensors, drop_regions, load_checkpoint, param_groups, predict, seed_everything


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


def decode_clip(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Every frame of a clip as uint8 [F,3,H,W] at the model's input size (ffmpeg's exact RGB, as
    ``anyd pseudolabel`` decodes it, then PIL's bilinear resize, as the training frames)."""
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise DataError("ffmpeg not found on PATH: install it (scripts/setup.sh)")
    probe = subprocess.run([ffmpeg.replace("ffmpeg", "ffprobe"), "-v", "error", "-select_streams", "v:0",
                            "-show_entries", "stream=width,height", "-of", "csv=p=0", str(path)],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        raise DataError(f"clip {path} cannot be read: {probe.stderr.strip()}")
    w, h = (int(v) for v in probe.stdout.strip().split(",")[:2])
    raw = subprocess.run([ffmpeg, "-v", "error", "-nostdin", "-i", str(path), "-sws_flags",
                          "bitexact+accurate_rnd+full_chroma_int", "-pix_fmt", "rgb24", "-f", "rawvideo", "-"],
                         capture_output=True)
    if raw.returncode != 0:
        raise DataError(f"clip {path} cannot be decoded: {raw.stderr.decode(errors='replace').strip()}")
    frames = np.frombuffer(raw.stdout, np.uint8).reshape(-1, h, w, 3)
    out = np.empty((len(frames), 3, *size), np.uint8)
    for i, fr in enumerate(frames):
        im = Image.fromarray(fr)
        if im.size != (size[1], size[0]):
            im = im.resize((size[1], size[0]), Image.BILINEAR)
        out[i] = np.asarray(im).transpose(2, 0, 1)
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


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m anyd_train.finetune", description=__doc__.split("\n\n")[0])
    p.add_argument("--init", required=True, help="run directory (or model.pt) to start from")
    p.add_argument("--data", required=True, help="benchmark directory with train/ and val/")
    p.add_argument("--regions", required=True, help="the region map the --init model was trained with")
    p.add_argument("--pseudo", help="an `anyd pseudolabel run` --out directory (none: labelled frames only)")
    p.add_argument("--pool", help="the clips the pseudo-labels are of (manifest.jsonl + *.mp4)")
    p.add_argument("--labels", choices=("kept", "all"), default="kept",
                   help="which pseudo-labels: the filter's kept ones, or all (the unfiltered control)")
    p.add_argument("--pseudo-share", type=float, default=0.5, help="fraction of each batch that is pseudo-labelled")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (cosine decay to 0 over --steps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cache", default=".anyd/cache", help="where decoded images are cached ('' for none)")
    return p.parse_args(argv)


def finetune(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    if not 0.0 <= args.pseudo_share < 1.0:
        raise DataError(f"--pseudo-share must be in [0, 1), got {args.pseudo_share}")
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
    if args.pseudo and args.pseudo_share > 0:
        if not args.pool:
            raise DataError("--pseudo needs --pool (the clips the labels are of)")
        pseudo = load_pseudo(args.pseudo, args.pool, args.labels, size, cache)
        if len(pseudo) == 0:
            raise DataError(f"{args.pseudo}: no {args.labels} pseudo-labels to train on")
    n_pseudo = round(args.batch * args.pseudo_share) if pseudo is not None else 0
    n_lab = args.batch - n_pseudo
    print(f"finetune {args.init} → {args.out}: {len(train_split)} labelled frames"
          + (f", {len(pseudo)} pseudo-labelled frames ({int(pseudo.mask.sum())} labels, {args.labels})" if pseudo else "")
          + f"; {args.steps} steps of {n_lab}+{n_pseudo}", file=sys.stderr)

    loss_cfg = LossConfig(**{k: v for k, v in init["loss"].items() if k in LossConfig.__dataclass_fields__})
    if loss_cfg.supervise != "all":
        raise DataError("pseudo-labels give all three branches: the --init model must be trained with supervise=all")
    targs = init["args"]
    groups, scale = param_groups(model, targs["geo_lr_scale"], targs.get("embedding_lr_scale"))
    opt = torch.optim.SGD([{"params": ps, "scale": scale.get(g, 1.0)} for g, ps in groups.items()],
                          lr=args.lr, momentum=targs["momentum"], nesterov=True, weight_decay=targs["weight_decay"])
    rate = float(targs.get("region_dropout") or 0.0)
    rng = np.random.default_rng([args.seed, 2])
    val0 = metrics.summary(predict(model, val_split), val_split.waypoints, val_split.command, val_split.cities)
    model.train()
    sums: dict[str, float] = {}
    te = time.time()
    for step in range(args.steps):
        lr = args.lr * 0.5 * (1 + math.cos(math.pi * step / args.steps))
        for g in opt.param_groups:
            g["lr"] = lr * g["scale"]
        idx = np.sort(rng.choice(len(train_split), n_lab, replace=False))
        region = drop_regions(train_split, idx, rate, rng)  # the region dropout the model was trained with
        image, speed, region_t, command, truth = batch_tensors(train_split, idx, region)
        mask = torch.ones(n_lab, len(COMMANDS))
        if n_pseudo:
            pidx = np.sort(rng.choice(len(pseudo), n_pseudo, replace=len(pseudo) < n_pseudo))
            parts = zip((image, speed, region_t, command, truth), batch_tensors(pseudo, pidx))
            image, speed, region_t, command, truth = (torch.cat(pair) for pair in parts)
            mask = torch.cat([mask, torch.from_numpy(pseudo.mask[pidx])])
        loss, parts = total_loss(model(image, speed, region_t), truth, command, region_t, loss_cfg, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        for ps in groups.values():
            torch.nn.utils.clip_grad_norm_(ps, targs["clip"])
        opt.step()
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
    seconds = round(time.time() - te, 1)
    val = metrics.summary(predict(model, val_split), val_split.waypoints, val_split.command, val_split.cities)
    print(f"val ADE {val0['ade']:.3f} → {val['ade']:.3f} in {seconds}s", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = dict(init)
    ckpt.update({
        "state_dict": {k: v.clone() for k, v in model.state_dict().items()},
        "val": val,
        "finetune": {
            "init": str(args.init), "init_val": val0, "steps": args.steps, "batch": args.batch, "lr": args.lr,
            "pseudo": args.pseudo if pseudo is not None else None, "labels": args.labels if pseudo is not None else None,
            "pseudo_share": n_pseudo / args.batch, "pseudo_frames": len(pseudo) if pseudo is not None else 0,
            "pseudo_labels": int(pseudo.mask.sum()) if pseudo is not None else 0,
            "pseudo_sha256": pseudo.sha256 if pseudo is not None else None, "seed": args.seed,
            "train": {k: v / args.steps for k, v in sums.items()}, "seconds": seconds,
        },
        "seconds": round(time.time() - t0, 1),
    })
    atomic_save(ckpt, out / "model.pt")
    (out / "metrics.json").write_text(json.dumps({"val": val, **ckpt["finetune"]}, indent=2))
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
