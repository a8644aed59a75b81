"""The semi-supervised loop of AnyD, end to end: supervised models (CL) pseudo-label an unlabelled
pool of city-tagged videos, the confident labels join the training set, and the retrained models
are compared with CL on the test split.

    python -m anyd_train.ssl                      # the default size, outputs under .anyd/ssl
    python -m anyd_train.ssl --small --out DIR    # the test suite's size (minutes)
    training/ssl.sh                               # the same, with the checkout's environment
    python -m anyd_train.ssl --conditions fleet-web   # the paper's setting: labelled fleets, a wider web
                                                      # (anyd_bench/CONDITIONS.md), under .anyd/ssl-fleet-web

``--conditions same`` (the default) is the same-distribution setting: every split and the pool from
one distribution; ``fleet-web`` draws the labelled splits from three fleets' narrow slices and the
pool and the test split from the wide world (the generator's flag, passed through to the
benchmark and the pool).

Steps (each writes files the next one reads; ``<out>/steps/<step>.json`` records a hash of its
inputs, its outputs' hash and its wall time, and a step whose inputs are unchanged is skipped, so
a run killed at any point and started again resumes; the machinery is ``anyd_train.steps``, which
runs Table 2 too, ``anyd_train.table2``):

1. ``bench``: the labelled benchmark (``anyd_bench.generate``; the same call as ``run_all.sh``);
   ``pool``: city-tagged clips without GPS (``anyd_bench.pool``), ``--pool-factor`` × the train split,
   and the same clips with their GPS (``manifest-gps.jsonl``): the two pools of ``--pools``;
2. ``regions``: the region map, ``anyd regions build`` (the embedded traces: ``data/regions.json``);
3. ``cl-s<S>``: three supervised AnyD seeds on the train split (``anyd_train.train``, the recipe of
   ``run_all.sh``: ``anyd_train.recipe``, whose sizes, rates and budgets are every default of this
   loop too; a CL step's stamp holds its resolved arguments, so a changed recipe re-runs it and what
   depends on it), then ``export``: the ONNX ensemble;
4. ``calibrate``: ``anyd pseudolabel run --calibrate`` on the validation frames *without their GPS*
   (the pool has none), target ADE = ``--target-ratio`` × the ADE of all their labels; the threshold
   is written into the ensemble's ``ensemble.toml`` (``[calibration]``), where it becomes
   ``anyd pseudolabel run``'s default filter; ``pseudolabel``: the pool, with that default filter;
   with the GPS pool, ``calibrate-gps`` (the validation frames *with* their GPS, the same target
   ratio; the threshold is passed as ``--max-variance``) and ``pseudolabel-gps``;
5. ``ft-<model>-s<S>``: every CL seed retrained on top of itself by each student of ``--students``
   (``DEFAULT_STUDENTS``: ``paper`` and ``round2``):
   ``paper`` (the paper's recipe: ``--steps`` at ``--lr``) on labelled + kept pseudo-labels
   (``ssl-filtered``), labelled + all pseudo-labels (``ssl-unfiltered``), and labelled only
   (``cl-continued``, the control for the extra steps); ``full`` (the noisy student: the CL run's
   budget, ``--full-epochs`` at ``--full-lr`` with warm-up, cosine, patience and the best validation
   epoch, every input augmented) as ``full-ssl-filtered``, ``full-ssl-unfiltered`` and the control
   ``full-cl-continued`` (not in the default, which trains only its control, for ``round2``); the
   GPS pool's models end in ``-gps`` (``FULL_GPS_VARIANTS`` for ``full``);
   ``full-added`` (not in the default; the city-tagged pool only): the full student with the
   control's batches untouched and ``natural_added`` pseudo-labelled frames added to each, the
   kept labels' share of labelled ∪ kept (``full-added-ssl-filtered``, and
   ``full-added-ssl-unfiltered`` with as many frames, unfiltered); its control is ``full-cl-continued``;
   ``round2`` (in the default; the city-tagged pool only): the noisy student's second round, the
   full-added recipe taught by the control: ``export-round2`` makes the three ``full-cl-continued``
   seeds an ensemble, ``calibrate-round2`` and ``pseudolabel-round2`` label the pool with it as
   ``calibrate`` and ``pseudolabel`` do with CL's, and each CL seed is retrained on its labels
   (``round2-ssl-filtered`` the kept ones, ``round2-ssl-unfiltered`` all); the control is again
   ``full-cl-continued``;
   and ``ft-<student>-cl-matched-s<S>`` for every student but ``paper``: the compute-matched control
   (``ssl_names.MATCHED``), CL continued on labelled frames only with the full student's recipe for
   as many epochs as the teacher's retraining and the student's SSL-filtered model ran together (so
   CL's steps plus its own are the steps of the SSL-filtered model and its teacher); ``paper``'s is
   its own control, ``cl-continued``;
6. ``evaluate-teachers``: each teacher's ensemble (CL's seeds, and ``full-cl-continued``'s for
   ``round2``) on the test split, with GPS and with the city only;
   ``evaluate``: the test split (with GPS and with the city only); with ``fleet-web``, ``slices``:
   the test split by condition (``anyd_train.condition_slices``); ``report``: ``<results>/ssl.json``,
   ``ssl.md`` and PNG plots. The report's main table is the best student's (lower mean validation
   ADE of its ``ssl-filtered`` on the city-tagged pool: a rule on labelled data, fixed before any
   result), the other students and the GPS pool beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from anyd_train import ssl_report
from anyd_train.recipe import DEFAULT as RECIPE
from anyd_train.recipe import SIZES, Recipe
from anyd_train.steps import (ROOT, Steps, StepError, generator_version, run_pipeline, same_benchmark, sha256_file,
                              sha256_tree, shown, supervised_flags, weights_sha)
from anyd_train.ssl_names import (  # noqa: F401 - the loop's names, also read as ssl.<NAME> (the README)
    DEFAULT_STUDENTS, FULL_GPS_VARIANTS, MATCHED, POOLS, PSEUDO_DIRS, STUDENTS, TEACHER, TEACHER_SUFFIX, VARIANTS,
    model_name, plan, run_names, teachers)

ADDED_BATCH = RECIPE.batch
"""``full-added``'s labelled frames per batch, passed as ``--batch`` (the control's: finetune's default)."""


def natural_added(batch: int, kept_frames: int, labelled_frames: int) -> int:
    """``full-added``'s and ``round2``'s pseudo-labelled frames per batch of ``batch`` labelled ones:
    the batch then holds labelled and kept frames in the proportion of their counts, as a draw from
    labelled ∪ kept would (at least one, and at most ``batch``: a step then costs at most twice the
    control's, a bound set before any run of ``round2``).

    >>> natural_added(64, 4243, 17315), natural_added(64, 50000, 17315)
    (16, 64)
    """
    if labelled_frames <= 0:
        raise SslError("natural_added: the labelled split has no frames")
    return min(batch, max(1, round(batch * kept_frames / labelled_frames)))


SslError = StepError
"""A step failed; the message names the step and its command."""


class Loop(Steps):
    """The run: its settings, its directory and the record of finished steps (``anyd_train.steps``)."""

    prefix = "ssl"

    def __init__(self, args: argparse.Namespace):
        super().__init__(args.out, jobs=args.jobs)
        self.a = args
        self.anyd = Path(args.anyd).resolve() if args.anyd else None
        tmp = self.out / "settings.json.tmp"  # how this run was asked for (ssl_report reads it)
        tmp.write_text(json.dumps(vars(args), indent=2, sort_keys=True) + "\n")
        tmp.replace(self.out / "settings.json")

    # -- the steps ---------------------------------------------------------------------------
    def bench(self) -> dict:
        return super().bench(self.out / "bench", SIZES[self.a.size], self.a.seed, self.a.variant, self.a.conditions)

    def pool(self, bench_rec: dict) -> dict:
        size = SIZES[self.a.size]
        ds = json.loads((self.out / "bench" / "dataset.json").read_text())
        n_train = sum(ds["counts"]["train"].values())
        frames = round(size.pool_factor * n_train)
        pool = self.out / "pool"
        cmd = [self.py, "-m", "anyd_bench.pool", "--out", pool, "--frames", frames, "--seed", self.a.seed,
               "--seconds", size.clip_seconds, "--variant", self.a.variant, "--cities", ",".join(ds["cities"])]
        if self.a.conditions != "same":
            cmd += ["--conditions", self.a.conditions]

        def body():
            shutil.rmtree(pool, ignore_errors=True)
            self.run("pool", cmd, cwd=ROOT / "training", log_file=self.out / "pool.log")

        return self.step("pool", {"cmd": [str(c) for c in cmd[1:]], "generator": _generator_version()}, body,
                         lambda: {"pool.json": sha256_file(pool / "pool.json")})

    def regions(self) -> dict:
        out = self.out / "regions.json"
        data = ROOT / "data"
        inputs = {"traces": sha256_tree(sorted((data / "traces").rglob("*.gpx")) + [data / "cities.toml"]),
                  "anyd": sha256_file(self.anyd)}
        return self.step("regions", inputs, lambda: self.run("regions", [self.anyd, "regions", "build", "--out", out]),
                         lambda: {"regions.json": sha256_file(out)})

    def cl(self, seed: int, bench_rec: dict, regions_rec: dict) -> dict:
        """CL seed ``seed``: the recipe's supervised AnyD run, the command of Table 2's ``anyd-s<seed>``
        (``--reuse-runs`` adopts those when trained on the same data)."""
        run = self.out / "runs" / f"cl-s{seed}"
        flags = supervised_flags(SIZES[self.a.size], "anyd", seed, self.a.region_dropout)
        cmd = [self.py, "-m", "anyd_train.train", "--data", self.out / "bench", "--regions", self.out / "regions.json",
               "--out", run, "--cache", self.out / "cache", *flags]
        reuse = [Path(self.a.reuse_runs) / f"anyd-s{seed}"] if self.a.reuse_runs else []
        return self.supervised(f"cl-s{seed}", run, cmd, self.out / "bench", self.out / "regions.json", bench_rec,
                               regions_rec, reuse)

    def export(self, cl_recs: list[dict], regions_rec: dict, teacher: str = "cl") -> dict:
        """The teacher's seeds as an ONNX ensemble: ``models/`` (CL, step ``export``) or
        ``models-round2/`` (``full-cl-continued``, step ``export-round2``)."""
        suffix = TEACHER_SUFFIX[teacher]
        models = self.out / f"models{suffix}"
        cmd = [self.py, "-m", "anyd_train.export", "--regions", self.out / "regions.json", "--out-dir", models]
        for s in self.a.seeds:
            cmd += ["--ckpt", self.out / "runs" / f"{TEACHER[teacher]}-s{s}"]

        def body():
            shutil.rmtree(models, ignore_errors=True)
            self.run(f"export{suffix}", cmd, log_file=self.out / f"export{suffix}.log")

        inputs = {"cl": [r["outputs"] for r in cl_recs], "regions": regions_rec["outputs"]}  # CL's stamp as it was
        if teacher != "cl":
            inputs["teacher"] = TEACHER[teacher]
        return self.step(f"export{suffix}", inputs, body, lambda: {"ensemble": sha256_tree(sorted(models.glob("*.onnx")))})

    def pseudolabel_cmd(self, out: Path, manifest: Path, *filter_flags, models: str = "models") -> list:
        return [self.anyd, "pseudolabel", "run", "--out", out, "--model", self.out / models,
                "--regions", self.out / "regions.json", "--manifest", manifest, "--progress", "log", *filter_flags]

    def calibrate(self, export_rec: dict, bench_rec: dict, teacher: str = "cl") -> dict:
        """The validation frames without GPS → target ADE → calibrated threshold → the teacher's
        ensemble.toml (``calib/`` for CL, ``calib-round2/`` for the second teacher)."""
        suffix = TEACHER_SUFFIX[teacher]
        d, models = self.out / f"calib{suffix}", f"models{suffix}"

        def body():
            self._calibrate_in(d, f"calibrate{suffix}", gps=False, models=models)
            self.run(f"calibrate{suffix}", [self.py, "-m", "anyd_train.export", "--calibration",
                                            d / "calibrated" / "summary.json",
                                            "--ensemble-toml", self.out / models / "ensemble.toml",
                                            "--calibration-source",
                                            f"validation split of {_shown(self.out / 'bench')}, without GPS"],
                     log_file=d / "run.log")

        return self.step(f"calibrate{suffix}", {"export": export_rec["outputs"], "bench": bench_rec["outputs"],
                                                "ratio": self.a.target_ratio}, body,
                         lambda: {"ensemble.toml": sha256_file(self.out / models / "ensemble.toml")})

    def calibrate_gps(self, export_rec: dict, bench_rec: dict) -> dict:
        """The GPS pool's threshold: the validation frames *with* their GPS (the GPS pool's condition),
        the same target ratio; kept in ``calib-gps/`` (the ensemble's default stays the city pool's)."""
        d = self.out / "calib-gps"

        def body():
            self._calibrate_in(d, "calibrate-gps", gps=True)

        return self.step("calibrate-gps", {"export": export_rec["outputs"], "bench": bench_rec["outputs"],
                                           "ratio": self.a.target_ratio}, body,
                         lambda: {"summary.json": sha256_file(d / "calibrated" / "summary.json")})

    def _calibrate_in(self, d: Path, name: str, gps: bool, models: str = "models") -> float:
        """Calibrate the ensemble in ``models`` on the validation split, in ``d``, for step ``name``."""
        val = self.out / "bench" / "val"
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
        with (val / "manifest.jsonl").open() as src, (d / "manifest.jsonl").open("w") as dst:
            for line in src:
                if line.strip():
                    rec = json.loads(line)
                    if not gps:
                        rec.pop("lat", None)
                        rec.pop("lon", None)
                    rec["path"] = os.path.relpath(val / rec["path"], d)
                    dst.write(json.dumps(rec) + "\n")
        self.run(name, self.pseudolabel_cmd(d / "all", d / "manifest.jsonl", "--keep", "1", models=models),
                 log_file=d / "run.log")
        report = self.pseudolabel_eval(d / "all", val / "labels.jsonl")
        (d / "all-eval.json").write_text(json.dumps(report, indent=2) + "\n")
        target = round(self.a.target_ratio * report["all_labels"]["ade"], 4)
        self.run(name, self.pseudolabel_cmd(d / "calibrated", d / "manifest.jsonl",
                                            "--calibrate", val / "labels.jsonl", "--target-ade", target, models=models),
                 log_file=d / "run.log")
        summary = json.loads((d / "calibrated" / "summary.json").read_text())
        if summary.get("threshold") is None:
            raise SslError(f"step {name}: no threshold reaches the target ADE {target} m on {val}"
                           + (" with GPS" if gps else ""))
        return target

    def pseudolabel_eval(self, run_dir: Path, truth: Path) -> dict:
        proc = subprocess.run([str(self.anyd), "pseudolabel", "eval", "--labels", str(truth), str(run_dir), "--json"],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise SslError(f"anyd pseudolabel eval {run_dir}: {proc.stderr.strip()}")
        return json.loads(proc.stdout)

    def pseudolabel(self, calib_rec: dict, pool_rec: dict, teacher: str = "cl") -> dict:
        """The city-tagged pool with the teacher's calibrated default filter: ``pseudo/`` (CL) or
        ``pseudo-round2/``; ``<dir>-eval.json`` against the held-back truth."""
        suffix = TEACHER_SUFFIX[teacher]
        d = self.out / f"pseudo{suffix}"

        def body():
            if self.stamp_path(f"pseudolabel{suffix}").is_file():  # labelled by another teacher: start over
                shutil.rmtree(d, ignore_errors=True)  # (without a stamp, a killed run resumes its chunks)
            self.run(f"pseudolabel{suffix}", self.pseudolabel_cmd(d, self.out / "pool" / "manifest.jsonl",
                                                                  models=f"models{suffix}"),
                     log_file=self.out / f"pseudo{suffix}.log")
            (self.out / f"pseudo{suffix}-eval.json").write_text(
                json.dumps(self.pseudolabel_eval(d, self.out / "pool" / "truth.jsonl"), indent=2) + "\n")

        return self.step(f"pseudolabel{suffix}", {"calibrate": calib_rec["outputs"], "pool": pool_rec["outputs"]}, body,
                         lambda: {f: sha256_file(d / f) for f in ("labels.jsonl", "rejected.jsonl", "failed.jsonl")})

    def pseudolabel_gps(self, calib_rec: dict, pool_rec: dict) -> dict:
        """The same clips with their GPS (``manifest-gps.jsonl``), the GPS calibration's threshold."""
        d = self.out / "pseudo-gps"

        def body():
            shutil.rmtree(d, ignore_errors=True)
            threshold = json.loads((self.out / "calib-gps" / "calibrated" / "summary.json").read_text())["threshold"]
            self.run("pseudolabel-gps", self.pseudolabel_cmd(d, self.out / "pool" / "manifest-gps.jsonl",
                                                             "--max-variance", repr(float(threshold))),
                     log_file=self.out / "pseudo-gps.log")
            (self.out / "pseudo-gps-eval.json").write_text(
                json.dumps(self.pseudolabel_eval(d, self.out / "pool" / "truth.jsonl"), indent=2) + "\n")

        return self.step("pseudolabel-gps", {"calibrate": calib_rec["outputs"], "pool": pool_rec["outputs"]}, body,
                         lambda: {f: sha256_file(d / f) for f in ("labels.jsonl", "rejected.jsonl", "failed.jsonl")})

    def finetune(self, student: str, pool: str | None, variant: str, seed: int, cl_rec: dict,
                 pl_recs: dict) -> dict:
        """One retrained model (``model_name``): the paper's recipe or the full budget, on top of CL."""
        name = model_name(student, pool, variant)
        run = self.out / "runs" / f"{name}-s{seed}"
        if student == "paper":  # the loop's first recipe: these flags (and so the stamps) as they were
            flags = ["--steps", self.a.steps, "--lr", self.a.lr, "--seed", seed, "--threads", 1]
        else:
            flags = ["--epochs", self.a.full_epochs, "--patience", self.a.full_patience, "--flat", self.a.full_flat,
                     "--min-epochs", SIZES[self.a.size].min_epochs,
                     "--lr", self.a.full_lr, "--augment", "--seed", seed, "--threads", 1]
        labels = "round2" if student == "round2" else pool  # the key of pl_recs and PSEUDO_DIRS
        if variant != "cl-continued":
            share = (["--batch", ADDED_BATCH, "--pseudo-added", self.added_per_batch(PSEUDO_DIRS[labels])]
                     if student in ("full-added", "round2") else ["--pseudo-share", self.a.pseudo_share])
            flags += [*share, "--labels", "kept" if variant == "ssl-filtered" else "all"]
        cmd = [self.py, "-m", "anyd_train.finetune", "--init", self.out / "runs" / f"cl-s{seed}", "--data",
               self.out / "bench", "--regions", self.out / "regions.json", "--out", run, "--cache", self.out / "cache",
               *flags]
        if variant != "cl-continued":
            cmd += ["--pseudo", self.out / PSEUDO_DIRS[labels], "--pool", self.out / "pool"]
        inputs = {"cl": cl_rec["outputs"], "pseudo": pl_recs[labels]["outputs"] if variant != "cl-continued" else None,
                  "flags": [str(f) for f in flags]}
        return self._retrain(name, seed, run, cmd, inputs, resumable=student != "paper")

    def _retrain(self, name: str, seed: int, run: Path, cmd: list, inputs: dict, resumable: bool) -> dict:
        """Step ``ft-<name>-s<seed>``: a finetune command; a full-budget run killed mid-way resumes from
        its resume.pt, on the same inputs only."""
        def body():
            if resumable:
                marker = run / "loop-inputs.json"
                key = json.dumps(inputs, sort_keys=True)
                if not marker.is_file() or marker.read_text() != key:
                    shutil.rmtree(run, ignore_errors=True)
                run.mkdir(parents=True, exist_ok=True)
                marker.write_text(key)
            self.run(name, cmd, log_file=run.with_suffix(".log"))

        return self.step(f"ft-{name}-s{seed}", inputs, body, lambda: {"weights": weights_sha(run / "model.pt")})

    def matched_epochs(self, student: str, seed: int) -> dict[str, int]:
        """The epochs (of the CL run's length, one optimiser step each batch) that went into
        ``student``'s SSL-filtered seed ``seed`` beyond CL, each run once: the teacher's retraining
        (none when CL taught it) and the student's own (``ssl_names.MATCHED``)."""
        parts = {}
        teacher = TEACHER.get(student, "cl")
        for name in ([teacher] if teacher != "cl" else []) + [model_name(student, "city", "ssl-filtered")]:
            ft = json.loads((self.out / "runs" / f"{name}-s{seed}" / "metrics.json").read_text())
            parts[name] = int(ft["epochs_run"])
        return parts

    def matched(self, student: str, seed: int, cl_rec: dict, by_run: dict[str, dict]) -> dict:
        """``student``'s compute-matched control for seed ``seed``: CL seed ``seed`` continued on the
        labelled frames alone, with the full student's recipe (augmented, warm-up, cosine, the best
        validation epoch kept), for as many epochs as ``matched_epochs`` adds up, run to the end (no
        patience, no flat stop): CL's steps plus these are the steps of the SSL-filtered model and its
        teacher together. (A step is one batch; the students' batches also hold pseudo-labelled frames.)"""
        name = model_name(student, None, MATCHED)
        run = self.out / "runs" / f"{name}-s{seed}"
        parts = self.matched_epochs(student, seed)
        flags = ["--epochs", sum(parts.values()), "--patience", 0, "--flat", 0, "--lr", self.a.full_lr, "--augment",
                 "--seed", seed, "--threads", 1]
        cmd = [self.py, "-m", "anyd_train.finetune", "--init", self.out / "runs" / f"cl-s{seed}", "--data",
               self.out / "bench", "--regions", self.out / "regions.json", "--out", run, "--cache", self.out / "cache",
               *flags]
        inputs = {"cl": cl_rec["outputs"], "matched_to": {n: by_run[f"{n}-s{seed}"]["outputs"] for n in parts},
                  "flags": [str(f) for f in flags]}
        return self._retrain(name, seed, run, cmd, inputs, resumable=True)

    def evaluate_teachers(self, by_run: dict[str, dict]) -> dict:
        """Each teacher's ensemble (its seeds' mean prediction) on the test split, with GPS and with
        the city only: ``eval-teacher-<teacher>-{gps,city}.json``, what a student has to beat."""
        names = teachers(self.a.students)
        outs = {(t, src): self.out / f"eval-teacher-{t}-{src}.json" for t in names for src in ("gps", "city")}

        def body():
            for (t, src), out in outs.items():
                members = ",".join(str(self.out / "runs" / f"{t}-s{s}") for s in self.a.seeds)
                self.run("evaluate-teachers", [self.py, "-m", "anyd_train.evaluate", "--data", self.out / "bench",
                                               "--split", "test", "--cache", self.out / "cache", "--region-source", src,
                                               "--ensemble", members, "--json", out],
                         log_file=self.out / "evaluate-teachers.log")

        inputs = {t: [by_run[f"{t}-s{s}"]["outputs"] for s in self.a.seeds] for t in names}
        return self.step("evaluate-teachers", inputs, body, lambda: {p.name: sha256_file(p) for p in outs.values()})

    def added_per_batch(self, pseudo: str = "pseudo") -> int:
        """``natural_added`` for this run: the frames with a kept label (``<pseudo>/labels.jsonl``)
        against the labelled train split."""
        from .data import read_jsonl

        kept = {r["id"] for r in read_jsonl(self.out / pseudo / "labels.jsonl")}
        labelled = len(read_jsonl(self.out / "bench" / "train" / "manifest.jsonl"))
        return natural_added(ADDED_BATCH, len(kept), labelled)

    def evaluate(self, recs: list[dict]) -> dict:
        """The test split with GPS (each frame's neighbourhood) and with the city only."""
        outs = {src: self.out / f"eval-test-{src}.json" for src in ("gps", "city")}
        runs = [a for name in self.run_names() for a in ("--run", f"{name}={self.out / 'runs' / name}")]

        def body():
            for src, out in outs.items():
                self.run("evaluate", [self.py, "-m", "anyd_train.evaluate", "--data", self.out / "bench", "--split",
                                      "test", "--cache", self.out / "cache", "--region-source", src, "--json", out, *runs],
                         log_file=self.out / "evaluate.log")

        return self.step("evaluate", {"runs": [r["outputs"] for r in recs]}, body,
                         lambda: {p.name: sha256_file(p) for p in outs.values()})

    def slices(self, eval_rec: dict) -> dict:
        """The test split by condition (``fleet-web`` only): every model's ADE per light, weather,
        camera mount and traffic bin."""
        out = self.out / "slices-test.json"
        runs = [a for name in self.run_names() for a in ("--run", f"{name}={self.out / 'runs' / name}")]
        return self.step("slices", {"evaluate": eval_rec["outputs"]},
                         lambda: self.run("slices", [self.py, "-m", "anyd_train.condition_slices", "--data",
                                                     self.out / "bench", "--split", "test", "--cache", self.out / "cache",
                                                     "--json", out, *runs], log_file=self.out / "slices.log"),
                         lambda: {out.name: sha256_file(out)})

    def run_names(self) -> list[str]:
        return run_names(self.a)

    # -- the whole loop ----------------------------------------------------------------------
    def all(self) -> dict:
        t0 = time.time()
        if self.anyd is None or not self.anyd.is_file():
            raise SslError(f"the anyd binary {self.anyd} does not exist: build it with `cargo build --release -p anyd` "
                           "or pass --anyd")
        bench_rec = self.bench()
        regions_rec = self.regions()
        seeds = list(self.a.seeds)
        # two queues of one thread each: the first two seeds, then the third beside the pool
        first = self.parallel(*[lambda s=s: self.cl(s, bench_rec, regions_rec) for s in seeds[:2]])
        rest = self.parallel(*[lambda s=s: self.cl(s, bench_rec, regions_rec) for s in seeds[2:]],
                             lambda: self.pool(bench_rec))
        cl_recs, pool_rec = first + rest[:-1], rest[-1]
        export_rec = self.export(cl_recs, regions_rec)
        calib_rec = self.calibrate(export_rec, bench_rec)
        pl_recs = {"city": self.pseudolabel(calib_rec, pool_rec)}
        if "gps" in self.a.pools:
            pl_recs["gps"] = self.pseudolabel_gps(self.calibrate_gps(export_rec, bench_rec), pool_rec)
        models = plan(self.a.students, self.a.pools)
        # round2's SSL models wait for their teacher, the control's three seeds
        taught = [m for m in models if m[0] == "round2" and m[2] != "cl-continued"]
        # the teacher's seeds first: the short paper runs then fill the queue beside its last seed
        first = sorted((m for m in models if m not in taught),
                       key=lambda m: not (taught and model_name(*m) == TEACHER["round2"]))
        first = [(m, s, c) for m in first for s, c in zip(seeds, cl_recs)]
        ft_recs = self.parallel(*[lambda m=m, s=s, c=c: self.finetune(*m, s, c, pl_recs) for m, s, c in first])
        by_run = {f"cl-s{s}": rec for s, rec in zip(seeds, cl_recs)}
        by_run.update({f"{model_name(*m)}-s{s}": rec for (m, s, _), rec in zip(first, ft_recs)})
        if taught:
            teacher_recs = [by_run[f"{TEACHER['round2']}-s{s}"] for s in seeds]
            export2 = self.export(teacher_recs, regions_rec, teacher="round2")
            pl_recs["round2"] = self.pseudolabel(self.calibrate(export2, bench_rec, teacher="round2"), pool_rec,
                                                 teacher="round2")
            jobs = [(m, s, c) for m in taught for s, c in zip(seeds, cl_recs)]
            filtered = ("round2", "city", "ssl-filtered")

            def then_matched(m, s, c):
                # a seed's compute-matched control needs only that seed's student (its length), so it
                # starts as soon as the student is done, not after every student (one queue stays busy)
                rec = self.finetune(*m, s, c, pl_recs)
                by_run[f"{model_name(*m)}-s{s}"] = rec
                return rec, (self.matched("round2", s, c, by_run) if m == filtered else None)

            # the filtered seeds (each with its control after it) first: the longest chains
            order = sorted(range(len(jobs)), key=lambda i: jobs[i][0] != filtered)
            done = dict(zip(order, self.parallel(*[lambda i=i: then_matched(*jobs[i]) for i in order])))
            ft_recs += [done[i][0] for i in range(len(jobs))]
            matched_recs = [done[i][1] for i in range(len(jobs)) if jobs[i][0] == filtered]
        else:
            matched_recs = []
        # the other students' compute-matched controls: their length is the teacher's and the student's
        # epochs as run
        matched = [st for st in self.a.students if st not in ("paper", "round2")]
        matched_recs = self.parallel(*[lambda st=st, s=s, c=c: self.matched(st, s, c, by_run)
                                       for st in matched for s, c in zip(seeds, cl_recs)]) + matched_recs
        ft_recs += matched_recs
        self.evaluate_teachers(by_run)
        eval_rec = self.evaluate(cl_recs + ft_recs)
        if self.a.conditions != "same":
            self.slices(eval_rec)
        report = ssl_report.build(self.out, self.a, self.run_names())
        ssl_report.write(report, Path(self.a.results))
        self.log(f"report: {self.a.results}/ssl.json, ssl.md; this invocation took {time.time() - t0:.0f} s, "
                 f"the whole run's wall time (all invocations) is {report['wall_time']['total_s']:.0f} s")
        return report


def _same_benchmark(path: Path, size: Recipe, a) -> bool:
    """Whether ``dataset.json`` describes the benchmark this run asks for (``steps.same_benchmark``)."""
    return same_benchmark(path, size, a.seed, a.variant, a.conditions)


_generator_version = generator_version
_shown = shown


def default_anyd() -> str | None:
    for p in (ROOT / "target" / "release" / "anyd", ROOT / "target" / "debug" / "anyd"):
        if p.is_file():
            return str(p)
    return None


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m anyd_train.ssl", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    d, sm = SIZES["default"], SIZES["small"]  # the recipe's two sizes: the defaults below are theirs
    p.add_argument("--out", help="run directory (created; an existing one resumes) [default: .anyd/ssl; "
                                 ".anyd/ssl-fleet-web with --conditions fleet-web]")
    p.add_argument("--results", help="where ssl.json, ssl.md and the plots go [default: <out>/results; "
                                     "training/results for the committed run]")
    p.add_argument("--small", action="store_true",
                   help=f"the test suite's size: cities {sm.cities}, {sm.frames} frames, {sm.epochs} epochs, minutes")
    p.add_argument("--seed", type=int, default=0, help="benchmark and pool seed")
    p.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")],
                   help=f"the CL seeds (the ensemble's members) [default: {','.join(map(str, d.seeds))}]")
    p.add_argument("--variant", default="hidden", help="benchmark variant (anyd_bench.generate --variant)")
    p.add_argument("--conditions", default="same", choices=("same", "fleet-web"),
                   help="same (default): the same-distribution setting; fleet-web: labelled splits from three "
                        "fleets' narrow slices, pool and test from the wide world (anyd_bench.generate --conditions, "
                        "training/anyd_bench/CONDITIONS.md)")
    p.add_argument("--pools", type=lambda s: s.split(","), default=list(POOLS),
                   help="pools to pseudo-label and train on: city (clips without GPS; required), gps (the same clips "
                        f"with GPS) [default: {','.join(POOLS)}]")
    p.add_argument("--students", type=lambda s: s.split(","), default=list(DEFAULT_STUDENTS),
                   help=f"paper ({d.steps} steps at lr {d.ft_lr}), full (the noisy student: CL's budget, augmented, "
                        "half of each batch pseudo-labelled), full-added (the same, pseudo-labelled frames added to the "
                        "control's batches at the kept labels' natural share; city pool only), round2 (full-added's "
                        "recipe on the labels of the full control's three seeds as the teacher; city pool only) "
                        f"[default: {','.join(DEFAULT_STUDENTS)}]")
    p.add_argument("--full-epochs", type=int,
                   help=f"the full student's epochs (CL's length) [default: CL's, {d.epochs}; {sm.epochs} with --small]")
    p.add_argument("--full-patience", type=int,
                   help=f"the full student's patience [default: CL's, {d.patience}; {sm.patience} with --small]")
    p.add_argument("--full-lr", type=float, help=f"the full student's peak learning rate [default: CL's, {d.lr}]")
    p.add_argument("--full-flat", type=float,
                   help=f"the full student's flat stop (engine.stop_reason) [default: CL's, {d.flat}]")
    p.add_argument("--region-dropout", type=float, help=f"CL's region dropout [default: {d.region_dropout}]")
    p.add_argument("--target-ratio", type=float,
                   help=f"calibration target: this × the ADE of all validation labels [default: {d.target_ratio}]")
    p.add_argument("--steps", type=int, help=f"retraining steps [default: {d.steps}; {sm.steps} with --small]")
    p.add_argument("--lr", type=float, help=f"retraining peak learning rate [default: the paper's, {d.ft_lr}]")
    p.add_argument("--pseudo-share", type=float,
                   help=f"share of pseudo-labelled frames in a batch [default: {d.pseudo_share}]")
    p.add_argument("--reuse-runs", help="a runs directory (run_all.sh's .anyd/runs) whose anyd-s<S> runs are reused "
                                        "as CL when trained by the same command on the same data")
    p.add_argument("--jobs", type=int, default=2, help="steps run side by side (one thread each)")
    p.add_argument("--anyd", default=default_anyd(), help="the anyd binary [default: target/release/anyd, else debug]")
    a = p.parse_args(argv)
    a.size = "small" if a.small else "default"
    size = SIZES[a.size]
    for arg, field in (("steps", "steps"), ("full_epochs", "epochs"), ("full_patience", "patience"), ("full_lr", "lr"),
                       ("full_flat", "flat"),
                       ("region_dropout", "region_dropout"), ("target_ratio", "target_ratio"), ("lr", "ft_lr"),
                       ("pseudo_share", "pseudo_share")):
        if getattr(a, arg) is None:
            setattr(a, arg, getattr(size, field))
    a.seeds = a.seeds if a.seeds is not None else list(size.seeds)
    if len(a.seeds) < 2:
        p.error("--seeds needs at least two seeds (the ensemble's variance)")
    if "city" not in a.pools or not set(a.pools) <= set(POOLS):
        p.error(f"--pools: a comma-separated subset of {','.join(POOLS)} with city in it, got {','.join(a.pools)}")
    if not a.students or not set(a.students) <= set(STUDENTS):
        p.error(f"--students: a comma-separated subset of {','.join(STUDENTS)}, got {','.join(a.students)}")
    if a.full_epochs < 1 or a.full_patience < 0:
        p.error("--full-epochs must be >= 1 and --full-patience >= 0")
    a.pools = [x for x in POOLS if x in a.pools]
    a.students = [x for x in STUDENTS if x in a.students]
    a.out = a.out or str(ROOT / ".anyd" / ("ssl" if a.conditions == "same" else f"ssl-{a.conditions}"))
    a.results = a.results or str(Path(a.out) / "results")
    argv = list(sys.argv[1:] if argv is None else argv)
    for i, v in enumerate(argv):  # the binary's path is the machine's, not the run's
        if v == "--anyd" and i + 1 < len(argv):
            argv[i + 1] = "ANYD"
    a.command = " ".join(["python -m anyd_train.ssl", *argv])
    return a


def main(argv=None) -> int:
    return run_pipeline(Loop, parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
