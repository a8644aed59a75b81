"""The training engine: the epoch loop of ``anyd_train.train`` and ``anyd_train.finetune``, and the
library of a run (its batches, parameter groups, checkpoints and predictions) that the evaluation,
export and analysis modules import.

A run is a model, SGD with Nesterov momentum over one parameter group per module (each clipped to
its own norm, each at its own learning-rate factor), a ``Schedule`` and a source of batches; the
two commands differ only in their arguments and in how they build a batch. ``Engine.fit`` runs the
epochs: the optimiser steps, the augmentation hook, the validation ADE after every epoch, the best
epoch kept, ``patience``, and after every epoch the whole state written atomically to
``<out>/resume.pt``, so a killed run started again continues there and ends with the same weights
as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from . import metrics
from .data import DataError, Split
from .losses import LossConfig, total_loss
from .model import DrivingModel, ModelConfig, build_model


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
    learning-rate factor."""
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
    """A run's model (eval mode) and its checkpoint dict; ``path`` is the run directory or its model.pt."""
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


def warmup_steps(steps_per_epoch: int, total: int) -> int:
    """The linear warm-up: half an epoch, at most a tenth of the run, at least one step."""
    return max(1, min(steps_per_epoch // 2, total // 10))


@dataclass(frozen=True)
class Schedule:
    """The learning rate of each step: ``peak`` × (step + 1) / ``warmup`` over the warm-up, then a
    cosine from ``peak`` to 0 at ``total``; ``warmup`` 0 is the cosine alone (the paper's retraining).

    >>> s = Schedule(peak=1.0, total=10, warmup=2)
    >>> [round(s(i), 3) for i in (0, 1, 2, 6, 10)]
    [0.5, 1.0, 1.0, 0.5, 0.0]
    """

    peak: float
    total: int
    warmup: int = 0

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return self.peak * (step + 1) / self.warmup
        return self.peak * 0.5 * (1 + math.cos(math.pi * (step - self.warmup) / max(1, self.total - self.warmup)))


@dataclass
class Part:
    """Frames of one batch that the augmentation hook perturbs together, from ``aug_rng``: a batch
    is one part, or several whose draws must not interleave (``finetune --pseudo-added`` keeps the
    control's labelled frames and their augmentation apart from the added pseudo-labelled ones).
    ``mask`` [N,3]: 1 where a branch's label is a target (None: every branch, the plain mean)."""

    image: torch.Tensor
    speed: torch.Tensor
    region: torch.Tensor
    command: torch.Tensor
    truth: torch.Tensor
    mask: torch.Tensor | None = None
    aug_rng: np.random.Generator | None = None

    def cat(self, other: Part) -> Part:
        """``self`` then ``other`` as one part, augmented from ``self``'s stream."""
        both = [torch.cat(pair) for pair in zip(self._tensors(), other._tensors())]
        mask = None if self.mask is None else torch.cat([self.mask, other.mask])
        return Part(*both, mask, self.aug_rng)

    def _tensors(self):
        return self.image, self.speed, self.region, self.command, self.truth


Batches = Callable[[int], Iterator[list[Part]]]
"""A run's batch source: called at the start of each epoch (its index), it yields one batch (a
list of parts) per step."""


class Profile:
    """Wall time per phase of the engine's work, for ``anyd_train.profile_epoch``: ``load`` (the
    splits: decoding, or the cache), ``batch`` (drawing frames and building tensors), ``augment``,
    ``forward`` (the model), ``loss``, ``backward``, ``step`` (clipping and SGD), ``evaluate``, and
    ``epoch`` (all of an epoch's work). ``epochs``: the totals after each epoch."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.epochs: list[dict[str, float]] = []

    @contextlib.contextmanager
    def phase(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t
            self.calls[name] += 1
            if name == "epoch":  # so that an epoch can be told from the first one's warm-up
                self.epochs.append(dict(self.seconds))


def phase(profile: Profile | None, name: str):
    """``profile.phase(name)``, or nothing without a profile."""
    return profile.phase(name) if profile is not None else contextlib.nullcontext()


class Engine:
    """One run's optimisation: ``model`` trained by SGD (one group per module, ``param_groups``) on
    ``schedule``, each group clipped to ``clip``, validated on ``val_split``; ``augment(image, rng)``
    perturbs every part of every training batch when given."""

    def __init__(self, model: DrivingModel, *, lr: float, momentum: float, weight_decay: float, geo_lr_scale: float,
                 embedding_lr_scale: float | None, clip: float, schedule: Schedule, loss_cfg: LossConfig,
                 val_split: Split, augment: Callable[[torch.Tensor, np.random.Generator], torch.Tensor] | None = None,
                 profile: Profile | None = None):
        self.model, self.schedule, self.clip, self.loss_cfg = model, schedule, clip, loss_cfg
        self.val_split, self.augment, self.profile = val_split, augment, profile
        # One parameter group per top-level module (backbone, geo, embedding, planner). The geo
        # transformer's output gates every channel of F, so at the planner's step size it jolts the
        # whole network: it gets a smaller learning rate, and each group is clipped on its own so its
        # large gradients do not shrink everyone else's steps (both measured: bc 10.5 vs 11.2 after
        # 120 steps on the benchmark). The region embedding has its own group: inside the geo
        # transformer its gradient passes through the near-identity readout, so it is tiny at the start.
        self.groups, scale = param_groups(model, geo_lr_scale, embedding_lr_scale)
        self.opt = torch.optim.SGD([{"params": ps, "name": g, "scale": scale.get(g, 1.0)} for g, ps in self.groups.items()],
                                   lr=lr, momentum=momentum, nesterov=True, weight_decay=weight_decay)
        self.step_count = 0

    def train_step(self, parts: list[Part], sums: dict[str, float]) -> None:
        """One optimiser step on the batch ``parts``; adds the loss's parts to ``sums``."""
        for g in self.opt.param_groups:
            g["lr"] = self.schedule(self.step_count) * g["scale"]
        if self.augment is not None:
            with phase(self.profile, "augment"):
                images = [self.augment(p.image, p.aug_rng) for p in parts]
        else:
            images = [p.image for p in parts]
        if len(parts) == 1:
            p = parts[0]
            image, speed, region, command, truth, mask = images[0], p.speed, p.region, p.command, p.truth, p.mask
        else:
            image = torch.cat(images)
            speed, region, command, truth = (torch.cat(t) for t in zip(*(p._tensors()[1:] for p in parts)))
            mask = None if parts[0].mask is None else torch.cat([p.mask for p in parts])
        with phase(self.profile, "forward"):
            out = self.model(image, speed, region)
        with phase(self.profile, "loss"):
            loss, loss_parts = total_loss(out, truth, command, region, self.loss_cfg, mask)
        with phase(self.profile, "backward"):
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
        with phase(self.profile, "step"):
            for ps in self.groups.values():
                torch.nn.utils.clip_grad_norm_(ps, self.clip)
            self.opt.step()
        self.step_count += 1
        for k, v in loss_parts.items():
            sums[k] = sums.get(k, 0.0) + v

    def train_steps(self, n: int, batches: Batches) -> dict[str, float]:
        """``n`` steps outside any epoch (``finetune --steps``); returns the summed loss parts."""
        self.model.train()
        sums: dict[str, float] = {}
        it = batches(0)
        for _ in range(n):
            with phase(self.profile, "batch"):
                parts = next(it)
            self.train_step(parts, sums)
        return sums

    def validate(self) -> dict:
        """``metrics.summary`` of the model on the validation split."""
        with phase(self.profile, "evaluate"):
            v = self.val_split
            return metrics.summary(predict(self.model, v), v.waypoints, v.command, v.cities)

    def fit(self, epochs: int, steps_per_epoch: int, batches: Batches, *, patience: int, out: Path, identity: dict,
            rngs: dict[str, np.random.Generator]) -> tuple[tuple, list[dict]]:
        """Epochs of ``steps_per_epoch`` steps from ``batches``, resumable in ``out``.

        ``identity``: what makes a resume file this run's (its arguments, its data's hashes), stored
        in it and compared on resumption; ``rngs``: the run's random streams by name, restored with it.
        Writes ``<out>/log.jsonl`` (one record per epoch) and ``<out>/resume.pt`` after every epoch.
        Returns ``best`` = (validation metrics, epoch of the last 1 % improvement, weights, epoch) and
        the epoch records."""
        resume_path = out / "resume.pt"
        best, start, records = None, 0, []
        if resume_path.is_file():
            state = torch.load(resume_path, map_location="cpu", weights_only=False)
            if any(state.get(k) != v for k, v in identity.items()) or not set(rngs) <= set(state):
                raise DataError(f"{resume_path} is from another run (other arguments or data): remove {out} or "
                                "choose another --out")
            self.model.load_state_dict(state["model"])
            self.opt.load_state_dict(state["optimizer"])
            for name, rng in rngs.items():
                rng.bit_generator.state = state[name]
            torch.set_rng_state(state["torch_rng"])
            best, start, records = state["best"], state["epoch"], state["records"]
            print(f"resuming {out} after epoch {start}", file=sys.stderr)
        self.step_count = start * steps_per_epoch
        with (out / "log.jsonl").open("w") as log:
            for rec in records:
                log.write(json.dumps(rec) + "\n")
            log.flush()
            for epoch in range(start, epochs):
                if patience and best is not None and epoch - best[1] >= patience:
                    print(f"validation ADE has not improved by 1% for {patience} epochs: stopping after epoch {epoch}",
                          file=sys.stderr)
                    break
                self.model.train()
                sums: dict[str, float] = {}
                te = time.time()
                with phase(self.profile, "epoch"):
                    it = batches(epoch)
                    for _ in range(steps_per_epoch):
                        with phase(self.profile, "batch"):
                            parts = next(it)
                        self.train_step(parts, sums)
                    val = self.validate()
                train_parts = {k: v / steps_per_epoch for k, v in sums.items()}
                rec = {"epoch": epoch + 1, "seconds": round(time.time() - te, 1), "train": train_parts,
                       "val_ade": val["ade"], "val_fde": val["fde"]}
                log.write(json.dumps(rec) + "\n")
                log.flush()
                records.append(rec)
                print(f"epoch {epoch + 1}/{epochs}: loss {train_parts['loss']:.3f} (bc {train_parts['bc']:.3f}) "
                      f"val ADE {val['ade']:.3f} FDE {val['fde']:.3f} [{rec['seconds']}s]", file=sys.stderr)
                if best is None or val["ade"] < best[0]["ade"]:
                    # the best epoch, but "plateau" is counted from the last 1% improvement
                    improved = best is None or val["ade"] < 0.99 * best[0]["ade"]
                    best = (val, epoch + 1 if improved else best[1],
                            {k: v.clone() for k, v in self.model.state_dict().items()}, epoch + 1)
                atomic_save({**identity, "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                             **{name: rng.bit_generator.state for name, rng in rngs.items()},
                             "torch_rng": torch.get_rng_state(), "best": best, "step": self.step_count,
                             "epoch": epoch + 1, "records": records}, resume_path)
        return best, records
