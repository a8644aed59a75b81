"""The training engine: the epoch loop of ``anyd_train.train`` and ``anyd_train.finetune``, and the
library of a run (its batches, parameter groups, checkpoints and predictions) that the evaluation,
export and analysis modules import.

A run is a model, SGD with Nesterov momentum over one parameter group per module (each clipped to
its own norm, each at its own learning-rate factor), a ``Schedule`` and a source of batches; the
two commands differ only in their arguments and in how they build a batch. ``Engine.fit`` runs the
epochs: the optimiser steps, the augmentation hook, the validation ADE after every epoch, the best
epoch kept, the stopping rule (``stop_reason``: patience, or a flat validation curve, or the epoch
cap), and after every epoch the whole state written atomically to ``<out>/resume.pt``, so a killed
run started again continues there and ends with the same weights as an uninterrupted one.

**Speed** (``Speed``; every switch measured side by side by ``anyd_train.speed_ab``): the
evaluation batch, BF16 autocast of the training forward pass and of the per-epoch validation (the
cores have AVX-512 BF16; the waypoint heads stay FP32, ``model.Fp32Linear``), ``channels_last`` and
``torch.compile``. The
recipe (``anyd_train.recipe``) turns on the ones that kept a run's validation ADE within the
seeds' noise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, fields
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


EVAL_BATCH = 64
"""Frames per forward pass of ``predict`` (it was 256). Measured by ``anyd_train.speed_ab --what eval``
(AnyD, the 456 validation frames of a 3000-frame benchmark, one thread, 8 interleaved rounds on the
loaded 2-core machine, medians of the per-round ratios): batch 64 takes 0.52× the time of 256 (128:
0.55×, 32: 0.55×; 512 and 1024 took 1.29× and 1.34× in a first round): a smaller batch's activations
stay in the cache. Each frame's prediction is its own (eval-mode batch norm), so the numbers are
the same up to float rounding."""


@torch.no_grad()
def predict(model: DrivingModel, split: Split, batch: int = EVAL_BATCH, bf16: bool = False) -> np.ndarray:
    """[N,3,5,2] waypoints for every frame of ``split`` (eval mode; FP32, or under BF16 autocast
    with ``bf16``: ``Speed.bf16_eval``). The images go in as NCHW whatever the parameters' layout:
    an NHWC model's first convolution reorders them (``Speed.channels_last``)."""
    model.eval()
    out = []
    for s in range(0, len(split), batch):
        idx = np.arange(s, min(s + batch, len(split)))
        image, speed, region, _, _ = batch_tensors(split, idx)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out.append(model(image, speed, region).waypoints.float().numpy())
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


def improved(ade: float, reference: float | None) -> bool:
    """Whether ``ade`` is a 1 % improvement on ``reference`` (the ADE of the last such epoch)."""
    return reference is None or ade < 0.99 * reference


def stop_reason(curve: list[float], last_improved: int, *, patience: int, flat: float, epochs: int,
                min_epochs: int = 0) -> str | None:
    """Why a run whose validation ADE after each epoch so far is ``curve`` stops now, or None.

    ``patience``: ``patience`` epochs have passed since ``last_improved``, the last epoch that was a
    1 % improvement on the one before it that was (0: never). ``flat``: the curve moved less than
    this fraction over the last three epochs (``|v[-1] / v[-4] - 1|``, the report's
    ``last_3_epochs_change``), and its last value is within that fraction of the best, so that an
    epoch back at the level of a spike three epochs before is not taken for a plateau (0: never).
    ``epoch_cap``: ``epochs`` have run. Neither ``patience`` nor ``flat`` stops a run before
    ``min_epochs`` epochs (the recipe's: the cosine's first half, where the rate is high and the curve
    moves by optimiser noise, not by convergence).

    >>> stop_reason([1.0, 0.9, 0.8], 3, patience=3, flat=0.005, epochs=20) is None
    True
    >>> stop_reason([1.0, 0.8, 0.799, 0.798, 0.797], 2, patience=3, flat=0.005, epochs=20)
    'patience'
    >>> stop_reason([1.0, 0.8, 0.799, 0.798, 0.797], 2, patience=0, flat=0.005, epochs=20)
    'flat'
    >>> stop_reason([0.8, 0.9, 0.7, 0.801], 3, patience=0, flat=0.005, epochs=20) is None  # a spike, not flat
    True
    >>> stop_reason([1.0, 0.9, 0.8], 3, patience=3, flat=0.005, epochs=3)
    'epoch_cap'
    >>> stop_reason([1.0, 0.8, 0.799, 0.798, 0.797], 2, patience=3, flat=0.005, epochs=20, min_epochs=6) is None
    True
    """
    if len(curve) >= min_epochs:
        if patience and len(curve) - last_improved >= patience:
            return "patience"
        if flat and len(curve) >= 4 and abs(curve[-1] / curve[-4] - 1) < flat and curve[-1] <= (1 + flat) * min(curve):
            return "flat"
    if len(curve) >= epochs:
        return "epoch_cap"
    return None


STOP_MESSAGES = {"patience": "validation ADE has not improved by 1% for {patience} epochs",
                 "flat": "validation ADE moved less than {flat:.1%} over the last three epochs (flat)",
                 "epoch_cap": "the epoch cap ({epochs}) is reached"}


@dataclass(frozen=True)
class Speed:
    """How the engine computes, not what it trains (each switch A/B-measured by ``anyd_train.speed_ab``).

    ``bf16``: the training forward pass under ``torch.autocast("cpu", torch.bfloat16)`` (the loss, the
    backward's accumulation and the optimiser stay FP32; the waypoint heads too, ``model.Fp32Linear``);
    ``bf16_eval``: the per-epoch validation too (what the stopping rule and the best epoch see; the
    test evaluations, ``anyd_train.evaluate``, stay FP32); ``channels_last``: the model's parameters
    in NHWC, so its convolutions run NHWC (the image batches stay NCHW: their normalisation is one
    pass there, and the first convolution reorders them); ``compile``: ``torch.compile`` of the
    training forward pass (inductor's C++ backend: g++, offline); ``eval_batch``: ``predict``'s batch."""

    bf16: bool = False
    bf16_eval: bool = False
    channels_last: bool = False
    compile: bool = False
    eval_batch: int = EVAL_BATCH


def add_speed_args(p: argparse.ArgumentParser, recipe) -> None:
    """``Speed``'s switches on a command line (``train``, ``finetune``), ``recipe``'s values by default."""
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=recipe.bf16,
                   help="BF16 autocast of the training forward pass (AVX-512 BF16 cores)")
    p.add_argument("--bf16-eval", action=argparse.BooleanOptionalAction, default=recipe.bf16_eval,
                   help="BF16 autocast of the per-epoch validation too (test evaluations stay FP32)")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=recipe.channels_last,
                   help="the model's parameters in NHWC (its convolutions run NHWC)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=recipe.compile,
                   help="torch.compile the training forward pass (a minute or more of compiling first)")
    p.add_argument("--eval-batch", type=int, default=recipe.eval_batch, help="frames per forward pass of the validation")


def speed_of(args: argparse.Namespace) -> Speed:
    """``Speed`` from ``add_speed_args``' options (each field's option is its name with dashes)."""
    return Speed(**{f.name: getattr(args, f.name) for f in fields(Speed)})


SWITCHES = tuple(f.name for f in fields(Speed) if isinstance(f.default, bool))
"""``Speed``'s on/off switches by name (``anyd_train.speed_ab``'s variants)."""


FOREACH = True
"""The per-group clipping as one multi-tensor kernel per operation rather than a Python loop over
the parameters (PyTorch's default on GPUs only): the same arithmetic, a few Python calls fewer."""

FUSED_SGD = True
"""SGD's update (weight decay, momentum, Nesterov, the step) as PyTorch's fused CPU kernel, one pass
over each parameter: 0.27 ms a step against the multi-tensor kernels' 0.80 ms and the Python loop's
1.11 ms for AnyD's 653k parameters in 54 tensors, one thread. The same arithmetic up to rounding:
over 30 BF16 training steps the losses are bit-identical to the multi-tensor update's and four of the
54 tensors differ, by at most 7e-9 (``results/history.md``, 2026-12-25, the second entry)."""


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
                 profile: Profile | None = None, speed: Speed = Speed()):
        self.model, self.schedule, self.clip, self.loss_cfg = model, schedule, clip, loss_cfg
        self.val_split, self.augment, self.profile, self.speed = val_split, augment, profile, speed
        if speed.channels_last:  # the parameters' layout only: state_dict() is the same tensors, the same values
            model.to(memory_format=torch.channels_last)
        # the compiled forward shares the model's parameters; checkpoints keep saving self.model's
        # state_dict, so their keys do not change (no "_orig_mod." prefix)
        self.forward = torch.compile(model) if speed.compile else model
        # One parameter group per top-level module (backbone, geo, embedding, planner). The geo
        # transformer's output gates every channel of F, so at the planner's step size it jolts the
        # whole network: it gets a smaller learning rate, and each group is clipped on its own so its
        # large gradients do not shrink everyone else's steps (both measured: bc 10.5 vs 11.2 after
        # 120 steps on the benchmark). The region embedding has its own group: inside the geo
        # transformer its gradient passes through the near-identity readout, so it is tiny at the start.
        self.groups, scale = param_groups(model, geo_lr_scale, embedding_lr_scale)
        self.opt = torch.optim.SGD([{"params": ps, "name": g, "scale": scale.get(g, 1.0)} for g, ps in self.groups.items()],
                                   lr=lr, momentum=momentum, nesterov=True, weight_decay=weight_decay,
                                   fused=FUSED_SGD)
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
        with phase(self.profile, "forward"), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.speed.bf16):
            out = self.forward(image, speed, region)
        with phase(self.profile, "loss"):  # FP32: the waypoints are FP32 (Fp32Linear), α̂ is cast back
            if out.head_weights is not None and out.head_weights.dtype != torch.float32:
                out = out._replace(head_weights=out.head_weights.float())
            loss, loss_parts = total_loss(out, truth, command, region, self.loss_cfg, mask)
        with phase(self.profile, "backward"):
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
        with phase(self.profile, "step"):
            for ps in self.groups.values():
                torch.nn.utils.clip_grad_norm_(ps, self.clip, foreach=FOREACH)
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
            pred = predict(self.model, v, self.speed.eval_batch, self.speed.bf16_eval)
            return metrics.summary(pred, v.waypoints, v.command, v.cities)

    def fit(self, epochs: int, steps_per_epoch: int, batches: Batches, *, patience: int, out: Path, identity: dict,
            rngs: dict[str, np.random.Generator], flat: float = 0.0, min_epochs: int = 0) -> tuple[tuple, list[dict]]:
        """Epochs of ``steps_per_epoch`` steps from ``batches``, resumable in ``out``, until
        ``stop_reason`` says stop (``patience``, ``flat``, or ``epochs``, the cap; neither of the first
        two before ``min_epochs``); why is left in ``self.stopped_by``.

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
        self.stopped_by = None
        rule = dict(patience=patience, flat=flat, epochs=epochs, min_epochs=min_epochs)
        with (out / "log.jsonl").open("w") as log:
            for rec in records:
                log.write(json.dumps(rec) + "\n")
            log.flush()
            # a run killed after its last epoch's resume.pt stops where it had stopped
            if records:
                self.stopped_by = stop_reason([r["val_ade"] for r in records], best[1], **rule)
            for epoch in range(start, epochs):
                if self.stopped_by is not None:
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
                    # the best epoch; patience counts from the last epoch that improved by 1 % on the
                    # previous such epoch (not on the running best: a curve falling 0.8 % an epoch is
                    # still learning, and must not run out of patience)
                    ref = None if best is None else records[best[1] - 1]["val_ade"]
                    best = (val, epoch + 1 if improved(val["ade"], ref) else best[1],
                            {k: v.clone() for k, v in self.model.state_dict().items()}, epoch + 1)
                atomic_save({**identity, "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                             **{name: rng.bit_generator.state for name, rng in rngs.items()},
                             "torch_rng": torch.get_rng_state(), "best": best, "step": self.step_count,
                             "epoch": epoch + 1, "records": records}, resume_path)
                self.stopped_by = stop_reason([r["val_ade"] for r in records], best[1], **rule)
                if self.stopped_by is not None and self.stopped_by != "epoch_cap":
                    print(f"{STOP_MESSAGES[self.stopped_by].format(**rule)}: stopping after epoch {epoch + 1}",
                          file=sys.stderr)
        if self.stopped_by is None:  # epochs ≤ start: nothing left to run
            self.stopped_by = "epoch_cap"
        return best, records
