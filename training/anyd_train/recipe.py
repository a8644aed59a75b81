"""The training recipe, in one place: the benchmark's size, the supervised runs' budget and optimiser,
the semi-supervised loop's pool and retraining.

Read by ``anyd_train.train`` (its defaults), ``anyd_train.finetune`` (its defaults: the paper's
retraining), ``training/run_all.sh`` (through ``python -m anyd_train.recipe --shell``) and the SSL
loop (``anyd_train.ssl``: ``SIZES``, its CL runs' flags and its own defaults). No other file holds
these numbers, so the Table 2 runs, the loop's CL and a plain ``python -m anyd_train.train`` cannot
drift apart. A changed value re-runs what it affects: ``run_all.sh`` and the loop pass these values
on their command lines, and the loop's stamps hash the CL runs' resolved arguments.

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
    epochs: int = 20
    patience: int = 3
    """stop after this many epochs without a 1 % better validation ADE (0: never)"""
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

    # how fast, not what (engine.Speed; A/B-measured by anyd_train.speed_ab, see its table)
    bf16: bool = False
    channels_last: bool = False
    compile: bool = False
    eval_batch: int = 64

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
SMALL = replace(DEFAULT, frames=600, cities="PIT,SGP,MTV", epochs=3, patience=0, pool_factor=1.5, clip_seconds=10.0,
                steps=10)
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
