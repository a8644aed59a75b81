"""The training recipe, in one place: the benchmark's size, the supervised runs' budget and optimiser,
the semi-supervised loop's pool and retraining.

Read by ``anyd_train.train`` (its defaults), ``anyd_train.finetune`` (its defaults: the paper's
retraining), the Table 2 pipeline (``anyd_train.table2``, which ``training/run_all.sh`` runs) and the
SSL loop (``anyd_train.ssl``: ``SIZES``, its CL runs' flags and its own defaults). No other file
holds these numbers, so the Table 2 runs, the loop's CL and a plain ``python -m anyd_train.train``
cannot drift apart. A changed value re-runs what it affects: both pipelines' training steps are
stamped with the arguments ``anyd_train.train`` resolves their commands to (``anyd_train.steps``).

    python -m anyd_train.recipe            # the recipe as JSON (both sizes)
    python -m anyd_train.recipe --shell    # RECIPE_<FIELD>=<value> lines of the default size, for bash
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class Recipe:
    """One size of the pipeline. The supervised fields are ``anyd_train.train``'s arguments of the
    same name (the default size's values are its defaults); the full student of the SSL loop trains
    with CL's ``epochs``, ``patience`` and ``lr``."""

    # the benchmark (anyd_bench.generate)
    frames: int = 30_000
    cities: str | None = None
    """comma-separated city codes; None: every city of the generator"""

    # supervised training: Table 2's models and the SSL loop's CL (anyd_train.train)
    epochs: int = 45
    """the cap; the cosine schedule spans it. Chosen so that the runs stop by ``patience`` or ``flat``
    before it, estimated from the committed 20-epoch runs (``results/table2.json``,
    ``summary.convergence``: every run at the cap, validation ADE −1.35 to −3.26 % over its last three
    epochs, −2.33 % on average; the 16-epoch round of 2026-12-17: −1.6 to −3.3 % over its last two).
    Under a cosine to 0 the tail's fall tracks the learning rate left at its start, ∝ (3/E)²; the
    16→20-epoch rounds fell off a little slower, ∝ E^-1.8. At 45 epochs that puts the worst run's
    last three epochs at −0.65 to −0.76 %, under patience's 1 % (at 40: −0.83 to −0.94 %, too close),
    and the average one at −0.47 to −0.54 %, the flat mark; the worst would be flat (< 0.5 %) by itself
    only at 50–55 epochs. 2.25× the epochs of 20: see the README's Commands for the time."""
    patience: int = 3
    """stop after this many epochs without a 1 % improvement on the last epoch that made one (0: never)"""
    min_epochs: int = 23
    """no stop by ``patience`` or ``flat`` before this many epochs: the cosine's first half (its rate
    above half the peak), where validation ADE moves 5–15 % from one epoch to the next by the
    optimiser's noise. Without it (the run_all.sh run of 2026-12-24, ``results/history.md``) AnyD
    seeds 0 and 2 stopped by patience at epochs 20 and 18 at validation ADE 0.506 and 0.508, while
    seed 1, whose curve had no three-epoch lull, ran to epoch 41 and reached 0.334"""
    flat: float = 0.005
    """stop once validation ADE moved less than this fraction over the last three epochs (0: never):
    with ``patience``, the issue's definition of a converged run (``engine.stop_reason``)"""
    region_dropout: float = 0.4
    """fraction of training frames on their city-level id (the planner ignores the region: 0)"""
    embedding_lr_scale: float = 1.0
    """the region embedding E and β at the planner's rate: AnyD's additive β path reads E directly, as concat does"""
    lr: float = 0.02
    batch: int = 64
    momentum: float = 0.9
    weight_decay: float = 1e-4
    geo_lr_scale: float = 0.1
    """the geo transformer's gate multiplies every channel: at the full rate it slowed everything else"""
    clip: float = 10.0
    """gradient-norm clip, per parameter group"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """every Table 2 model's seeds (``anyd_train.table2``) and the SSL loop's CL seeds (its teacher ensemble)"""

    # how fast (engine.Speed), each A/B-measured by anyd_train.speed_ab on the loaded 2-core machine
    # (medians of interleaved rounds, 20 training steps each, one thread, a 3000-frame benchmark)
    bf16: bool = True
    """BF16 autocast of the training forward pass: 0.53× the step time of FP32 for AnyD, 0.60× for the
    planner, 0.51× for concat. Validation ADE, FP32 against BF16, same seeds (``--small``, 3 epochs:
    AnyD 4.857 / 4.871 / 4.850 against 4.857 / 4.871 / 4.850; a 3000-frame benchmark, 12 epochs: AnyD
    1.072 / 0.901 / 0.920 against 1.022 / 0.920 / 0.864, concat 1.024 / 0.985 against 1.044 / 0.944,
    the planner 1.074 / 1.018 against 1.079 / 1.024): within the seeds' spread, no sign either way"""
    bf16_eval: bool = True
    """BF16 autocast of the per-epoch validation as well (``engine.Speed.bf16_eval``; the test evaluations
    stay FP32): 0.44× the validation's time (AnyD, the 3312 validation frames of the full benchmark,
    1.66 → 0.73 s), ≈ 8 % of an epoch. On the same weights (a 6-epoch AnyD run, seed 0) validation
    ADE 0.66466 against FP32's 0.66574 (−0.16 %; test 0.63609 against 0.63662), the waypoints 5 mm
    apart on average (at most 0.21 m): a sixth of the 1 % that patience asks of an epoch, and the
    same for every epoch of a run, so the stopping rule sees the same curve"""
    channels_last: bool = True
    """NHWC lets oneDNN's BF16 convolutions skip the layout copies of their backward pass. Measured
    first (before the geo transformer's head-major layout) at 0.94× alone and 0.57× with BF16 against
    BF16's 0.53×, within the rounds' noise; then, with it, by ``anyd_train.profile_epoch`` on the full
    train split (AnyD, one thread, alternating invocations, ``results/history.md`` 2026-12-25): 12.36
    and 11.08 s an epoch against 15.30 and 13.64 s without, 0.81×; adopted. It holds the parameters
    only: the image batches stay NCHW (the first convolution reorders them), because normalising an
    NHWC batch against [1,3,1,1] statistics took 3.8 ms of a 48 ms step (``torch.profiler``) and the
    NCHW batch 0.93–0.97× the step time of the NHWC one (8 interleaved rounds in one process, twice)"""
    compile: bool = False
    """0.81–0.85× alone, but with BF16 0.47–0.56× against BF16's 0.51–0.53× (two rounds of rounds:
    nothing beyond the noise), after 23–88 s of compiling in every run's process (a warm or a cold
    inductor cache); works offline (inductor's C++ backend, g++). Not adopted"""
    eval_batch: int = 64
    """``engine.EVAL_BATCH`` (0.52× the validation time of batch 256, the same numbers)"""

    # the semi-supervised loop (anyd_train.ssl, anyd_train.finetune)
    pool_factor: float = 3.0
    """the pool's frames, × the train split"""
    clip_seconds: float = 60.0
    target_ratio: float = 0.5
    """calibration target: this × the ADE of all validation labels"""
    steps: int = 500
    """the paper's retraining: this many steps at ``ft_lr`` on top of the supervised model"""
    ft_lr: float = 1e-3
    pseudo_share: float = 0.5
    """share of pseudo-labelled frames in a retraining batch"""


DEFAULT = Recipe()
SMALL = replace(DEFAULT, frames=600, cities="PIT,SGP,MTV", epochs=3, patience=0, min_epochs=0, pool_factor=1.5,
                clip_seconds=10.0, steps=10)
"""The test suite's size (``python -m anyd_train.ssl --small``): 3 cities, minutes."""
SIZES = {"default": DEFAULT, "small": SMALL}


def shell(recipe: Recipe = DEFAULT) -> str:
    """``RECIPE_<FIELD>=<value>`` lines for ``eval`` in bash (None: empty; tuples comma-separated).

    >>> print(shell(SMALL).splitlines()[1])
    RECIPE_CITIES=PIT,SGP,MTV
    """
    def value(v) -> str:
        if v is None:
            return ""
        return ",".join(map(str, v)) if isinstance(v, tuple) else str(v)

    return "\n".join(f"RECIPE_{k.upper()}={shlex.quote(value(v))}" for k, v in asdict(recipe).items())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.recipe", description=__doc__.split("\n\n")[0])
    p.add_argument("--shell", action="store_true", help="RECIPE_<FIELD>=<value> lines for bash's eval")
    p.add_argument("--size", choices=tuple(SIZES), default="default")
    a = p.parse_args(argv)
    print(shell(SIZES[a.size]) if a.shell else json.dumps({k: asdict(v) for k, v in SIZES.items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
