"""Table 2 end to end, as hash-stamped resumable steps (``anyd_train.steps``, the SSL loop's): the
benchmark, every model of Table 2 over the recipe's seeds, their evaluation with GPS and with the
city only, the exported ensemble and its evaluation, then ``results/table2.{json,md}`` and the
learning curves. ``training/run_all.sh`` is this command with its environment knobs as flags.

    python -m anyd_train.table2                      # the default size, outputs under .anyd/
    python -m anyd_train.table2 --small --out DIR    # the test suite's size (minutes)

Steps (``<out>/steps/<step>.json``; a step whose inputs are unchanged is skipped, so a killed run
started again resumes, and an unfinished training continues from its last epoch):

1. ``bench``: ``anyd_bench.generate`` (the SSL loop's call; reused when ``dataset.json`` matches);
   ``regions``: the committed map (``data/regions.json``), stamped by its hash;
2. ``train-<model>-s<S>``: ``anyd_train.train`` for each model of ``--models`` (planner, concat,
   AnyD) and each seed of ``--seeds`` (the recipe's three), two side by side, one thread each, the
   longest first. The command is the SSL loop's CL command (``steps.supervised_flags``); its stamp
   holds the arguments ``anyd_train.train`` resolves it to, so a changed recipe re-runs it and what
   depends on it. A finished run of the same command on the same data is adopted (``run_all.sh``'s
   runs from before its stamps, the loop's CL);
3. ``evaluate``: the test split with GPS and with the city only (``eval-test-{gps,city}.json``),
   every run and the AnyD seeds' ensemble;
4. ``export``: the AnyD seeds as the ONNX ensemble (``--models-dir``, default ``data/models``), and
   ``evaluate-onnx``: that ensemble on the test split (``eval-onnx.json``);
5. the report (not a step: rewritten each time, the same bytes when nothing ran):
   ``<results>/table2.{json,md}`` and ``learning_curves.png`` with the steps' wall time.

``--no-export`` (``SKIP_EXPORT=1``) stops after the evaluation: ``data/models/`` and the results
are left alone.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

from . import report
from .recipe import SIZES
from .steps import ROOT, Steps, StepError, run_pipeline, sha256_file, sha256_tree, supervised_flags

COST = {"anyd": 3.0, "planner": 1.6, "concat": 1.0}
"""Relative cost of an epoch (the committed runs' seconds per epoch: 34–46, 25, 15): the queue order,
longest first, so that the two queues end together."""


class Table2(Steps):
    prefix = "table2"

    def __init__(self, a: argparse.Namespace):
        super().__init__(a.out, jobs=a.jobs)
        self.a = a
        self.size = a.recipe
        self.bench_dir = Path(a.bench).resolve()
        self.runs = Path(a.runs).resolve()
        self.regions_file = Path(a.regions).resolve()

    def regions(self) -> dict:
        if not self.regions_file.is_file():
            raise StepError(f"{self.regions_file} missing: build it with "
                            f"'cargo run -q -p anyd -- regions build --out {self.regions_file}'")
        return self.step("regions", {"regions.json": sha256_file(self.regions_file)}, lambda: None,
                         lambda: {"regions.json": sha256_file(self.regions_file)})

    def names(self) -> list[tuple[str, str, int]]:
        """(run name, model, seed) of every run, in the table's order."""
        return [(f"{m}-s{s}", m, s) for m in self.a.models for s in self.a.seeds]

    def train(self, name: str, model: str, seed: int, bench_rec: dict, regions_rec: dict) -> dict:
        # the planner ignores the region: no dropout (its record says so)
        dropout = 0 if model == "planner" else self.a.region_dropout
        flags = supervised_flags(self.size, model, seed, dropout, self.a.epochs, self.a.patience)
        run = self.runs / name
        cmd = [self.py, "-m", "anyd_train.train", "--data", self.bench_dir, "--regions", self.regions_file,
               "--out", run, "--cache", self.out / "cache", *flags, *self.a.train_extra]
        reuse = [Path(r) / f"cl-s{seed}" for r in self.a.reuse_runs] if model == "anyd" else []
        return self.supervised(f"train-{name}", run, cmd, self.bench_dir, self.regions_file, bench_rec, regions_rec,
                               reuse)

    def evaluate(self, train_recs: dict[str, dict]) -> dict:
        outs = {src: self.out / f"eval-test-{src}.json" for src in ("gps", "city")}
        runs = [a for name, _, _ in self.names() for a in ("--run", f"{name}={self.runs / name}")]
        anyd = [self.runs / n for n, m, _ in self.names() if m == report.SEEDED]
        ens = ["--ensemble", ",".join(map(str, anyd))] if len(anyd) > 1 else []

        def body():
            for src, out in outs.items():
                self.run("evaluate", [self.py, "-m", "anyd_train.evaluate", "--data", self.bench_dir, "--split", "test",
                                      "--cache", self.out / "cache", "--region-source", src, *runs, *ens,
                                      "--json", out], log_file=self.out / f"eval-test-{src}.txt")

        return self.step("evaluate", {"runs": {n: r["outputs"] for n, r in train_recs.items()}}, body,
                         lambda: {p.name: sha256_file(p) for p in outs.values()})

    def export(self, train_recs: dict[str, dict], regions_rec: dict) -> dict:
        models = Path(self.a.models_dir).resolve()
        anyd = [n for n, m, _ in self.names() if m == report.SEEDED]
        cmd = [self.py, "-m", "anyd_train.export", *[a for n in anyd for a in ("--ckpt", self.runs / n)],
               "--regions", self.regions_file, "--out-dir", models]
        return self.step("export", {"runs": [train_recs[n]["outputs"] for n in anyd], "regions": regions_rec["outputs"],
                                    "out": str(models)},
                         lambda: self.run("export", cmd, log_file=self.out / "export.log"),
                         lambda: {"models": sha256_tree(sorted(models.glob("*.onnx")) + [models / "ensemble.toml"])})

    def evaluate_onnx(self, export_rec: dict, bench_rec: dict) -> dict:
        models = Path(self.a.models_dir).resolve()
        out = self.out / "eval-onnx.json"
        cmd = [self.py, "-m", "anyd_train.evaluate", "--data", self.bench_dir, "--split", "test", "--cache",
               self.out / "cache", "--ensemble", models / "ensemble.toml", "--regions", self.regions_file, "--json", out]
        return self.step("evaluate-onnx", {"export": export_rec["outputs"], "bench": bench_rec["outputs"]},
                         lambda: self.run("evaluate-onnx", cmd, log_file=self.out / "eval-onnx.txt"),
                         lambda: {out.name: sha256_file(out)})

    def report(self) -> dict:
        evals = {src: json.loads((self.out / f"eval-test-{src}.json").read_text()) for src in ("gps", "city")}
        epochs = self.a.epochs if self.a.epochs is not None else self.size.epochs
        t = report.build(self.bench_dir, self.runs, evals["gps"], evals["city"], self.a.command, epochs, self.wall_time())
        results = Path(self.a.results)
        results.mkdir(parents=True, exist_ok=True)
        (results / "table2.json").write_text(json.dumps(t, indent=2) + "\n")
        (results / "table2.md").write_text(report.markdown(t))
        report.learning_curves(t, self.runs, results / "learning_curves.png")
        return t

    def all(self) -> dict | None:
        t0 = time.time()
        bench_rec = self.bench(self.bench_dir, self.size, self.a.seed, self.a.variant, "same")
        regions_rec = self.regions()
        self.runs.mkdir(parents=True, exist_ok=True)
        order = sorted(self.names(), key=lambda n: -COST.get(n[1], 1.0))  # stable: seeds in order within a model
        recs = self.parallel(*[lambda n=n: self.train(*n, bench_rec, regions_rec) for n in order])
        train_recs = {n[0]: r for n, r in zip(order, recs)}
        self.evaluate(train_recs)
        if self.a.no_export:
            self.log(f"--no-export: {self.a.models_dir} and {self.a.results} left alone "
                     f"({time.time() - t0:.0f} s)")
            return None
        if report.SEEDED in self.a.models:
            self.evaluate_onnx(self.export(train_recs, regions_rec), bench_rec)
        t = self.report()
        self.log(f"report: {self.a.results}/table2.json, table2.md; this invocation took {time.time() - t0:.0f} s, the "
                 f"whole run's wall time (all invocations) is {t['wall_time']['total_s']:.0f} s")
        return t


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m anyd_train.table2", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    d, sm = SIZES["default"], SIZES["small"]
    p.add_argument("--out", default=str(ROOT / ".anyd"), help="the run's directory: steps/, cache/, evaluations")
    p.add_argument("--bench", help="the benchmark [default: <out>/bench]")
    p.add_argument("--runs", help="the runs [default: <out>/runs]")
    p.add_argument("--regions", default=str(ROOT / "data" / "regions.json"))
    p.add_argument("--results", default=str(ROOT / "training" / "results"), help="table2.{json,md}, learning_curves.png")
    p.add_argument("--models-dir", default=str(ROOT / "data" / "models"), help="where the AnyD ensemble is exported")
    p.add_argument("--no-export", action="store_true", help="stop after the evaluation (results and models left alone)")
    p.add_argument("--small", action="store_true",
                   help=f"the test suite's size: cities {sm.cities}, {sm.frames} frames, {sm.epochs} epochs")
    p.add_argument("--frames", type=int, help=f"the benchmark's frames [default: the recipe's, {d.frames}]")
    p.add_argument("--variant", default="hidden", help="benchmark variant (anyd_bench.generate --variant)")
    p.add_argument("--seed", type=int, default=0, help="the benchmark's seed")
    p.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")],
                   help=f"every model's seeds [default: the recipe's, {','.join(map(str, d.seeds))}]")
    p.add_argument("--models", type=lambda s: s.split(","), default=list(report.MODELS),
                   help=f"Table 2's models [default: {','.join(report.MODELS)}]")
    p.add_argument("--epochs", type=int, help=f"the epoch cap [default: the recipe's, {d.epochs}]")
    p.add_argument("--patience", type=int, help=f"[default: the recipe's, {d.patience}]")
    p.add_argument("--region-dropout", type=float, help=f"the region-aware models' [default: the recipe's, {d.region_dropout}]")
    p.add_argument("--train-extra", type=shlex.split, default=[], help="more anyd_train.train flags, one string")
    p.add_argument("--reuse-runs", action="append", default=[],
                   help="an SSL loop's runs/ directory whose cl-s<S> are adopted as anyd-s<S> when trained by the same "
                        "command on the same data (repeatable)")
    p.add_argument("--jobs", type=int, default=2, help="runs side by side (one thread each)")
    p.add_argument("--command", default="training/run_all.sh", help="the command recorded as the numbers' origin")
    a = p.parse_args(argv)
    a.size = "small" if a.small else "default"
    size = SIZES[a.size] if a.frames is None else replace(SIZES[a.size], frames=a.frames)
    a.recipe = size
    a.seeds = a.seeds if a.seeds is not None else list(size.seeds)
    a.region_dropout = size.region_dropout if a.region_dropout is None else a.region_dropout
    unknown = set(a.models) - set(report.MODELS)
    if unknown:
        p.error(f"--models: unknown {', '.join(sorted(unknown))} (Table 2's: {', '.join(report.MODELS)})")
    a.models = [m for m in report.MODELS if m in a.models]
    a.bench = a.bench or str(Path(a.out) / "bench")
    a.runs = a.runs or str(Path(a.out) / "runs")
    return a


def main(argv=None) -> int:
    return run_pipeline(Table2, parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
