"""The names of the semi-supervised loop: its students, pools, variants and teachers, and the run
names they make. ``anyd_train.ssl`` (which trains the runs) and ``anyd_train.ssl_report`` (which
reads them) both import them from here, so neither imports the other for a name.
"""

from __future__ import annotations

VARIANTS = ("ssl-filtered", "ssl-unfiltered", "cl-continued")
"""The retrained models: kept pseudo-labels, all pseudo-labels, none (more supervised steps only)."""
POOLS = ("city", "gps")
"""The pools: city-tagged clips without GPS (``city``: each frame on its city-level id, the paper's
web video) and the same clips with their GPS (``gps``: each frame on its neighbourhood)."""
STUDENTS = ("paper", "full", "full-added", "round2")
"""``paper``: the paper's 500 steps at lr 1e-3; ``full``: the noisy student, the CL run's budget, half
of each batch pseudo-labelled; ``full-added``: the same budget, each of the control's batches with
pseudo-labelled frames added (``natural_added``); ``round2``: ``full-added``'s recipe on the labels
of a second teacher, the ensemble of the three ``full-cl-continued`` seeds (``TEACHER``)."""
TEACHER = {"cl": "cl", "round2": "full-cl-continued"}
"""The run whose seeds pseudo-label the pool for a student: CL for every student but ``round2``."""
TEACHER_SUFFIX = {"cl": "", "round2": "-round2"}
"""What a teacher's step names and directories end with: ``export``, ``models/``… for CL;
``export-round2``, ``models-round2/``… for the second teacher."""
PSEUDO_DIRS = {"city": "pseudo", "gps": "pseudo-gps", "round2": f"pseudo{TEACHER_SUFFIX['round2']}"}
"""Where each set of pseudo-labels is (``anyd pseudolabel run --out``): CL's on the two pools, and
the second teacher's on the city-tagged pool."""
DEFAULT_STUDENTS = ("paper", "round2")
"""The loop's students unless ``--students`` says otherwise: the paper's recipe and the second round
(with its control, ``full-cl-continued``), the student with the lowest validation ADE in the committed
reports; ``full`` and ``full-added`` cost as much again and stay reachable by name."""
STUDENTS_BEFORE_THE_FLAG = ("paper",)
"""The students of a loop run from before ``--students`` (its ``settings.json`` names none): the
paper's alone. Not a default: ``ssl_report`` reads it only for such a run."""
FULL_GPS_VARIANTS = ("ssl-filtered",)
"""The full student on the GPS pool: filtered only (each full run costs a CL run)."""
MATCHED = "cl-matched"
"""The compute-matched control: labelled frames only, as many optimiser steps as went into the
student's SSL-filtered model and its labels, each counted once (CL's, the teacher's beyond CL, the
student's own), so that a gain is not the pseudo-labels' when it is more steps'. For ``paper``
(taught by CL, retrained on top of it) that is its own control, ``cl-continued``: CL plus the same
steps; for the others a run of its own (``<student>-cl-matched``, ``anyd_train.ssl``)."""


def model_name(student: str, pool: str | None, variant: str) -> str:
    """A retrained model's run name without its seed: the paper student on the city-tagged pool
    keeps the loop's first names (``ssl-filtered``…), the GPS pool adds ``-gps``, the full student
    ``full-``; the control (``cl-continued``) has no pool.

    >>> model_name("paper", "city", "ssl-filtered"), model_name("full", "gps", "ssl-filtered")
    ('ssl-filtered', 'full-ssl-filtered-gps')
    >>> model_name("full", None, "cl-continued"), model_name("full-added", "city", "ssl-filtered")
    ('full-cl-continued', 'full-added-ssl-filtered')

    ``full-added``'s control is ``full``'s: the same command, trained once; so is ``round2``'s. The
    compute-matched control (``MATCHED``) is the paper student's own control, else its own run.

    >>> model_name("full-added", None, "cl-continued"), model_name("round2", None, "cl-continued")
    ('full-cl-continued', 'full-cl-continued')
    >>> model_name("paper", None, "cl-matched"), model_name("round2", None, "cl-matched")
    ('cl-continued', 'round2-cl-matched')
    """
    if variant == "cl-continued":
        return variant if student == "paper" else "full-cl-continued"
    if variant == MATCHED:
        return "cl-continued" if student == "paper" else f"{student}-{MATCHED}"
    base = variant if pool == "city" else f"{variant}-{pool}"
    return base if student == "paper" else f"{student}-{base}"


def plan(students, pools) -> list[tuple[str, str | None, str]]:
    """The retrained models as ``(student, pool, variant)``, the paper student first (short runs).

    >>> [model_name(*m) for m in plan(["paper", "full"], ["city", "gps"])]  # doctest: +NORMALIZE_WHITESPACE
    ['ssl-filtered', 'ssl-unfiltered', 'cl-continued', 'ssl-filtered-gps', 'ssl-unfiltered-gps',
     'full-ssl-filtered', 'full-ssl-unfiltered', 'full-cl-continued', 'full-ssl-filtered-gps']
    >>> [model_name(*m) for m in plan(["full", "full-added"], ["city"])]  # the shared control once
    ['full-ssl-filtered', 'full-ssl-unfiltered', 'full-cl-continued', 'full-added-ssl-filtered', 'full-added-ssl-unfiltered']
    >>> [model_name(*m) for m in plan(["round2"], ["city", "gps"])]  # the control is also the teacher
    ['round2-ssl-filtered', 'round2-ssl-unfiltered', 'full-cl-continued']
    """
    out, names = [], set()
    for st in STUDENTS:
        if st not in students:
            continue
        for pool in POOLS:
            if pool not in pools or (st in ("full-added", "round2") and pool != "city"):
                continue
            variants = VARIANTS if pool == "city" else (("ssl-filtered", "ssl-unfiltered") if st == "paper"
                                                         else FULL_GPS_VARIANTS)
            for v in variants:
                m = (st, None if v == "cl-continued" else pool, v)
                if model_name(*m) not in names:
                    names.add(model_name(*m))
                    out.append(m)
    return out


def matched_runs(students) -> list[str]:
    """The compute-matched controls the loop trains (``MATCHED``), in ``STUDENTS`` order.

    >>> matched_runs(["paper", "round2"])
    ['round2-cl-matched']
    """
    return [model_name(st, None, MATCHED) for st in STUDENTS if st in students and st != "paper"]


def teachers(students) -> list[str]:
    """The runs whose seeds taught the students (their ensembles' test ADE is reported).

    >>> teachers(["paper", "round2"]), teachers(["full"])
    (['cl', 'full-cl-continued'], ['cl'])
    """
    out = []
    for st in STUDENTS:
        t = TEACHER.get(st, "cl")
        if st in students and t not in out:
            out.append(t)
    return out


def run_names(a) -> list[str]:
    """Every run the loop trains, CL first, in the order of ``plan``, the compute-matched controls last."""
    names = ("cl", *(model_name(*m) for m in plan(a.students, a.pools)), *matched_runs(a.students))
    return [f"{n}-s{s}" for n in names for s in a.seeds]
