"""Move a trained checkpoint to a rebuilt region map whose regions are the same clusters under
other ids or another vocabulary order (e.g. the committed ``data/regions.json`` replacing the map
a model was trained with). Only the rows of the region embedding E depend on the vocabulary, so
permuting them gives exactly the same model, provided every frame lands in corresponding regions.

    python -m anyd_train.reindex --ckpt .anyd/runs/anyd-s0 --to data/regions.json \\
        --data .anyd/bench --out .anyd/runs/anyd-s0-reindexed

The correspondence is measured on the frames of ``--data`` (train, val and test manifests): each
new region takes the old region most of its frames had; the move is refused if fewer than
``--min-agreement`` of the frames agree or if two old regions would merge. Regions with no frames
(e.g. cities without data) get the mean embedding row.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict
from pathlib import Path

import torch

from .data import DataError, read_jsonl
from .model import ModelConfig
from .regions import RegionMap, RegionMapError

EMBEDDINGS = ("geo.embedding.weight", "embedding.weight")


class ReindexError(ValueError):
    pass


def correspondence(old: RegionMap, new: RegionMap, frames: list[dict], min_agreement: float) -> tuple[list[int | None], float]:
    """For each new vocabulary index, the old index it corresponds to (None: no frames)."""
    votes: dict[int, Counter] = defaultdict(Counter)
    for rec in frames:
        votes[new.region_of(rec["city"], rec.get("lat"), rec.get("lon"))][old.region_of(rec["city"], rec.get("lat"), rec.get("lon"))] += 1
    mapping: list[int | None] = [None] * len(new)
    agree = 0
    for n_idx, c in votes.items():
        o_idx, count = c.most_common(1)[0]
        mapping[n_idx] = o_idx
        agree += count
    share = agree / max(1, len(frames))
    if share < min_agreement:
        raise ReindexError(f"only {share:.2%} of {len(frames)} frames fall in corresponding regions (< {min_agreement:.2%}): "
                           f"the maps' clusters differ, retrain instead")
    used = [m for m in mapping if m is not None]
    if len(set(used)) != len(used):
        dup = [old.vocabulary[m] for m, k in Counter(used).items() if k > 1]
        raise ReindexError(f"old regions {dup} would each serve several new regions: the maps' clusters differ, retrain instead")
    return mapping, share


def reindex(ckpt_path: str | Path, new_map_path: str | Path, data: str | Path, out: str | Path, min_agreement: float = 0.995) -> dict:
    ckpt_path = Path(ckpt_path)
    ckpt = torch.load(ckpt_path / "model.pt" if ckpt_path.is_dir() else ckpt_path, map_location="cpu", weights_only=False)
    old = RegionMap.load(ckpt["args"]["regions"])
    old.check_vocabulary(ckpt["vocabulary"], f"checkpoint {ckpt_path}")
    new = RegionMap.load(new_map_path)
    frames = []
    for split in ("train", "val", "test"):
        p = Path(data) / split / "manifest.jsonl"
        if p.is_file():
            frames += read_jsonl(p)
    if not frames:
        raise DataError(f"{data}: no train/val/test manifest to measure the correspondence on")
    mapping, share = correspondence(old, new, frames, min_agreement)
    state = dict(ckpt["state_dict"])
    for key in EMBEDDINGS:
        if key in state:
            w = state[key]
            rows = [w[m] if m is not None else w.mean(0) for m in mapping]
            state[key] = torch.stack(rows)
    cfg = ModelConfig.from_dict(ckpt["config"])
    cfg.n_regions = len(new)
    ckpt.update(
        state_dict=state, config=cfg.to_dict(), vocabulary=new.vocabulary, region_map_hash=new.content_hash,
        reindexed_from={"regions": ckpt["args"]["regions"], "agreement": share},
    )
    ckpt["args"] = dict(ckpt["args"], regions=str(new_map_path))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, out / "model.pt")
    print(f"{out / 'model.pt'}: {len(new)} regions from {ckpt['reindexed_from']['regions']} "
          f"({share:.2%} of {len(frames)} frames agree; {sum(m is None for m in mapping)} regions without frames)", file=sys.stderr)
    return ckpt


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.reindex", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--to", required=True, help="the new region map")
    p.add_argument("--data", required=True, help="benchmark directory whose frames measure the correspondence")
    p.add_argument("--out", required=True)
    p.add_argument("--min-agreement", type=float, default=0.995)
    args = p.parse_args(argv)
    try:
        reindex(args.ckpt, args.to, args.data, args.out, args.min_agreement)
    except (RegionMapError, ReindexError, DataError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
