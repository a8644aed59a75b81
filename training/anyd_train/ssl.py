"""The semi-supervised loop of AnyD, end to end: supervised models (CL) pseudo-label an unlabelled
pool of city-tagged videos, the confident labels join the training set, and the retrained models
are compared with CL on the test split.

    python -m anyd_train.ssl                      # the default size, outputs under .anyd/ssl
    python -m anyd_train.ssl --small --out DIR    # the test suite's size (minutes)
    training/ssl.sh                               # the same, with the checkout's environment

Steps (each writes files the next one reads; ``<out>/steps/<step>.json`` records a hash of its
inputs, its outputs' hash and its wall time, and a step whose inputs are unchanged is skipped, so
a run killed at any point and started again resumes):

1. ``bench``: the labelled benchmark (``anyd_bench.generate``; the same call as ``run_all.sh``);
   ``pool``: city-tagged clips without GPS (``anyd_bench.pool``), ``--pool-factor`` × the train split;
2. ``regions``: the region map, ``anyd regions build`` (the embedded traces: ``data/regions.json``);
3. ``cl-s<S>``: three supervised AnyD seeds on the train split (``anyd_train.train``, the recipe of
   ``run_all.sh``), then ``export``: the ONNX ensemble;
4. ``calibrate``: ``anyd pseudolabel run --calibrate`` on the validation frames *without their GPS*
   (the pool has none), target ADE = ``--target-ratio`` × the ADE of all their labels; the threshold
   is written into the ensemble's ``ensemble.toml`` (``[calibration]``), where it becomes
   ``anyd pseudolabel run``'s default filter; ``pseudolabel``: the pool, with that default filter;
5. ``ft-<variant>-s<S>``: every CL seed retrained for ``--steps`` on top of itself, on labelled +
   kept pseudo-labels (``ssl-filtered``), labelled + all pseudo-labels (``ssl-unfiltered``), and
   labelled only (``cl-continued``, the control for the extra steps), same schedule for all;
6. ``evaluate``: the test split; ``report``: ``<results>/ssl.json``, ``ssl.md`` and PNG plots.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
VARIANTS = ("ssl-filtered", "ssl-unfiltered", "cl-continued")
"""The retrained models: kept pseudo-labels, all pseudo-labels, none (more supervised steps only)."""

SIZES = {
    "default": {"frames": 30_000, "cities": None, "epochs": 16, "patience": 4, "pool_factor": 3.0,
                "clip_seconds": 60.0, "steps": 500},
    "small": {"frames": 600, "cities": "PIT,SGP,MTV", "epochs": 1, "patience": 0, "pool_factor": 1.5,
              "clip_seconds": 10.0, "steps": 10},
}


class SslError(RuntimeError):
    """A step failed; the message names the step and its command."""


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def sha256_tree(paths) -> str:
    d = hashlib.sha256()
    for p in paths:
        p = Path(p)
        d.update(str(p.name).encode() + b"\0")
        d.update(p.read_bytes() if p.is_file() else b"<missing>")
    return d.hexdigest()


class Loop:
    """The run: its settings, its directory and the record of finished steps."""

    def __init__(self, args: argparse.Namespace):
        self.a = args
        self.out = Path(args.out).resolve()
        self.py = sys.executable
        self.anyd = Path(args.anyd).resolve() if args.anyd else None
        self.steps_dir = self.out / "steps"
        self.steps_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, PYTHONPATH=str(ROOT / "training") + os.pathsep + os.environ.get("PYTHONPATH", ""))
        tmp = self.out / "settings.json.tmp"  # how this run was asked for (ssl_report reads it)
        tmp.write_text(json.dumps(vars(args), indent=2, sort_keys=True) + "\n")
        tmp.replace(self.out / "settings.json")

    # -- bookkeeping -------------------------------------------------------------------------
    def log(self, msg: str) -> None:
        print(f"ssl: {msg}", file=sys.stderr, flush=True)

    def stamp_path(self, name: str) -> Path:
        return self.steps_dir / f"{name}.json"

    def done(self, name: str, inputs: str) -> dict | None:
        p = self.stamp_path(name)
        if p.is_file():
            rec = json.loads(p.read_text())
            if rec.get("inputs") == inputs:
                return rec
        return None

    def step(self, name: str, inputs: dict, body, outputs) -> dict:
        """Run ``body()`` unless a stamp with the same inputs exists; ``outputs()`` hashes the result."""
        key = hashlib.sha256(json.dumps({"step": name, **inputs}, sort_keys=True).encode()).hexdigest()
        rec = self.done(name, key)
        if rec is not None:
            self.log(f"{name}: inputs unchanged, skipped")
            return rec
        self.log(f"{name}: running")
        t0 = time.time()
        adopted = body()
        t1 = time.time()
        rec = {"step": name, "inputs": key, "outputs": outputs(), "seconds": round(t1 - t0, 1),
               "started": round(t0, 1), "finished": round(t1, 1)}
        if adopted:  # outputs made earlier by the same command: their own time, when known
            rec["adopted"] = adopted
            rec["seconds"] = adopted.get("seconds")
        tmp = self.stamp_path(name).with_suffix(".tmp")
        tmp.write_text(json.dumps(rec, indent=2) + "\n")
        tmp.replace(self.stamp_path(name))
        self.log(f"{name}: done in {rec['seconds']} s")
        return rec

    def run(self, name: str, cmd: list, cwd: Path | None = None, log_file: Path | None = None) -> None:
        """Run ``cmd``, its output streamed to ``log_file`` (progress of long steps shows there)."""
        cmd = [str(c) for c in cmd]
        log_file = log_file or (self.out / "logs" / f"{name}.log")
        log_file.parent.mkdir(parents=True, exist_ok=True)
        with log_file.open("a") as lf:
            lf.write(f"$ {' '.join(cmd)}\n")
            lf.flush()
            proc = subprocess.run(cmd, cwd=cwd or ROOT, env=self.env, stdout=lf, stderr=subprocess.STDOUT)
        if proc.returncode != 0:
            tail = "\n".join(log_file.read_text(errors="replace").strip().splitlines()[-15:])
            raise SslError(f"step {name}: `{' '.join(cmd)}` exited with {proc.returncode} (log: {log_file}):\n{tail}")

    # -- the steps ---------------------------------------------------------------------------
    def bench(self) -> dict:
        size = SIZES[self.a.size]
        bench = self.out / "bench"
        cmd = [self.py, "-m", "anyd_bench.generate", "--out", bench, "--frames", size["frames"], "--seed", self.a.seed,
               "--videos-per-city", 0, "--variant", self.a.variant, "--overwrite"]
        if size["cities"]:
            cmd += ["--cities", size["cities"]]
        def body():
            if _same_benchmark(bench / "dataset.json", size, self.a):  # e.g. run_all.sh's, already there
                self.log(f"bench: {bench} already holds this benchmark, reused")
                return {"from": _shown(bench), "seconds": None}
            self.run("bench", cmd, cwd=ROOT / "training", log_file=self.out / "bench.log")

        return self.step("bench", {"cmd": [str(c) for c in cmd[1:]], "generator": _generator_version()}, body,
                         lambda: {"dataset.json": sha256_file(bench / "dataset.json")})

    def pool(self, bench_rec: dict) -> dict:
        size = SIZES[self.a.size]
        ds = json.loads((self.out / "bench" / "dataset.json").read_text())
        n_train = sum(ds["counts"]["train"].values())
        frames = round(size["pool_factor"] * n_train)
        pool = self.out / "pool"
        cmd = [self.py, "-m", "anyd_bench.pool", "--out", pool, "--frames", frames, "--seed", self.a.seed,
               "--seconds", size["clip_seconds"], "--variant", self.a.variant, "--cities", ",".join(ds["cities"])]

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
        size = SIZES[self.a.size]
        run = self.out / "runs" / f"cl-s{seed}"
        flags = ["--model", "anyd", "--seed", seed, "--epochs", size["epochs"], "--patience", size["patience"],
                 "--region-dropout", self.a.region_dropout, "--threads", 1]
        cmd = [self.py, "-m", "anyd_train.train", "--data", self.out / "bench", "--regions", self.out / "regions.json",
               "--out", run, "--cache", self.out / "cache", *flags]

        def body():
            if self.stamp_path(f"cl-s{seed}").is_file():  # trained on other inputs: start over
                shutil.rmtree(run, ignore_errors=True)
            # a finished run of the same command on the same data (e.g. run_all.sh's) is reused
            for cand in [run] + ([Path(self.a.reuse_runs) / f"anyd-s{seed}"] if self.a.reuse_runs else []):
                why = _same_run(cand / "model.pt", cmd[3:], self.out / "bench", self.out / "regions.json")
                if why is None:
                    if cand != run:
                        shutil.rmtree(run, ignore_errors=True)
                        shutil.copytree(cand, run)
                    self.log(f"cl-s{seed}: {cand} was trained by the same command on the same data, reused")
                    return {"from": _shown(cand), "seconds": _ckpt_seconds(run / "model.pt"),
                            "finished": round((cand / "model.pt").stat().st_mtime, 1)}
                if (cand / "model.pt").is_file():
                    self.log(f"cl-s{seed}: {cand} not reused: {why}")
            (run / "model.pt").unlink(missing_ok=True)  # resume.pt resumes a killed run
            run.mkdir(parents=True, exist_ok=True)
            self.run(f"cl-s{seed}", cmd, log_file=run.with_suffix(".log"))

        inputs = {"bench": bench_rec["outputs"], "regions": regions_rec["outputs"], "flags": [str(f) for f in flags]}
        return self.step(f"cl-s{seed}", inputs, body, lambda: {"weights": _weights_sha(run / "model.pt")})

    def export(self, cl_recs: list[dict], regions_rec: dict) -> dict:
        models = self.out / "models"
        cmd = [self.py, "-m", "anyd_train.export", "--regions", self.out / "regions.json", "--out-dir", models]
        for s in self.a.seeds:
            cmd += ["--ckpt", self.out / "runs" / f"cl-s{s}"]

        def body():
            shutil.rmtree(models, ignore_errors=True)
            self.run("export", cmd, log_file=self.out / "export.log")

        return self.step("export", {"cl": [r["outputs"] for r in cl_recs], "regions": regions_rec["outputs"]}, body,
                         lambda: {"ensemble": sha256_tree(sorted(models.glob("*.onnx")))})

    def pseudolabel_cmd(self, out: Path, manifest: Path, *filter_flags) -> list:
        return [self.anyd, "pseudolabel", "run", "--out", out, "--model", self.out / "models",
                "--regions", self.out / "regions.json", "--manifest", manifest, "--progress", "log", *filter_flags]

    def calibrate(self, export_rec: dict, bench_rec: dict) -> dict:
        """The validation frames without GPS → target ADE → calibrated threshold → ensemble.toml."""
        d = self.out / "calib"
        val = self.out / "bench" / "val"

        def body():
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir(parents=True)
            with (val / "manifest.jsonl").open() as src, (d / "manifest.jsonl").open("w") as dst:
                for line in src:
                    if line.strip():
                        rec = json.loads(line)
                        rec.pop("lat", None)
                        rec.pop("lon", None)
                        rec["path"] = os.path.relpath(val / rec["path"], d)
                        dst.write(json.dumps(rec) + "\n")
            self.run("calibrate", self.pseudolabel_cmd(d / "all", d / "manifest.jsonl", "--keep", "1"),
                     log_file=d / "run.log")
            report = self.pseudolabel_eval(d / "all", val / "labels.jsonl")
            (d / "all-eval.json").write_text(json.dumps(report, indent=2) + "\n")
            target = round(self.a.target_ratio * report["all_labels"]["ade"], 4)
            self.run("calibrate", self.pseudolabel_cmd(d / "calibrated", d / "manifest.jsonl",
                                                       "--calibrate", val / "labels.jsonl", "--target-ade", target),
                     log_file=d / "run.log")
            summary = json.loads((d / "calibrated" / "summary.json").read_text())
            if summary.get("threshold") is None:
                raise SslError(f"step calibrate: no threshold reaches the target ADE {target} m on {val}")
            self.run("calibrate", [self.py, "-m", "anyd_train.export", "--calibration", d / "calibrated" / "summary.json",
                                   "--ensemble-toml", self.out / "models" / "ensemble.toml",
                                   "--calibration-source", f"validation split of {_shown(self.out / 'bench')}, without GPS"],
                     log_file=d / "run.log")

        return self.step("calibrate", {"export": export_rec["outputs"], "bench": bench_rec["outputs"],
                                       "ratio": self.a.target_ratio}, body,
                         lambda: {"ensemble.toml": sha256_file(self.out / "models" / "ensemble.toml")})

    def pseudolabel_eval(self, run_dir: Path, truth: Path) -> dict:
        proc = subprocess.run([str(self.anyd), "pseudolabel", "eval", "--labels", str(truth), str(run_dir), "--json"],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise SslError(f"anyd pseudolabel eval {run_dir}: {proc.stderr.strip()}")
        return json.loads(proc.stdout)

    def pseudolabel(self, calib_rec: dict, pool_rec: dict) -> dict:
        d = self.out / "pseudo"

        def body():
            self.run("pseudolabel", self.pseudolabel_cmd(d, self.out / "pool" / "manifest.jsonl"),
                     log_file=self.out / "pseudo.log")
            (self.out / "pseudo-eval.json").write_text(
                json.dumps(self.pseudolabel_eval(d, self.out / "pool" / "truth.jsonl"), indent=2) + "\n")

        return self.step("pseudolabel", {"calibrate": calib_rec["outputs"], "pool": pool_rec["outputs"]}, body,
                         lambda: {f: sha256_file(d / f) for f in ("labels.jsonl", "rejected.jsonl", "failed.jsonl")})

    def finetune(self, variant: str, seed: int, cl_rec: dict, pl_rec: dict) -> dict:
        run = self.out / "runs" / f"{variant}-s{seed}"
        flags = ["--steps", self.a.steps, "--lr", self.a.lr, "--seed", seed, "--threads", 1]
        if variant != "cl-continued":
            flags += ["--pseudo-share", self.a.pseudo_share, "--labels", "kept" if variant == "ssl-filtered" else "all"]
        cmd = [self.py, "-m", "anyd_train.finetune", "--init", self.out / "runs" / f"cl-s{seed}", "--data",
               self.out / "bench", "--regions", self.out / "regions.json", "--out", run, "--cache", self.out / "cache",
               *flags]
        if variant != "cl-continued":
            cmd += ["--pseudo", self.out / "pseudo", "--pool", self.out / "pool"]
        inputs = {"cl": cl_rec["outputs"], "pseudo": pl_rec["outputs"] if variant != "cl-continued" else None,
                  "flags": [str(f) for f in flags]}
        return self.step(f"ft-{variant}-s{seed}", inputs, lambda: self.run(variant, cmd, log_file=run.with_suffix(".log")),
                         lambda: {"weights": _weights_sha(run / "model.pt")})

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

    def run_names(self) -> list[str]:
        return [f"{v}-s{s}" for v in ("cl", *VARIANTS) for s in self.a.seeds]

    # -- the whole loop ----------------------------------------------------------------------
    def parallel(self, *calls):
        """Run zero-argument callables side by side (two CPUs: two queues), in order within each."""
        with ThreadPoolExecutor(max_workers=self.a.jobs) as ex:
            futures = [ex.submit(c) for c in calls]
            return [f.result() for f in futures]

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
        pl_rec = self.pseudolabel(calib_rec, pool_rec)
        jobs = [lambda v=v, s=s, c=c: self.finetune(v, s, c, pl_rec) for v in VARIANTS for s, c in zip(seeds, cl_recs)]
        ft_recs = self.parallel(*jobs)
        eval_rec = self.evaluate(cl_recs + ft_recs)
        from . import ssl_report

        report = ssl_report.build(self.out, self.a, self.run_names())
        ssl_report.write(report, Path(self.a.results))
        self.log(f"report: {self.a.results}/ssl.json, ssl.md; this invocation took {time.time() - t0:.0f} s, "
                 f"the whole run's wall time (all invocations) is {report['wall_time']['total_s']:.0f} s")
        return report


def _weights_sha(path: Path) -> str:
    """sha256 of a checkpoint's weights (the file also holds timings, which differ run to run)."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=False)["state_dict"]
    d = hashlib.sha256()
    for k in sorted(state):
        d.update(k.encode() + b"\0" + state[k].detach().contiguous().numpy().tobytes())
    return d.hexdigest()


def _ckpt_seconds(path: Path) -> float:
    import torch

    return float(torch.load(path, map_location="cpu", weights_only=False)["seconds"])


def _same_run(ckpt_path: Path, train_argv: list, bench: Path, regions: Path) -> str | None:
    """None when ``ckpt_path`` is a finished ``anyd_train.train`` run of ``train_argv`` (paths
    aside) on this benchmark's train split and this region map; else why not."""
    if not ckpt_path.is_file():
        return "no model.pt"
    import torch

    from .regions import RegionMap
    from .train import parse_args

    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    paths = ("data", "regions", "out", "cache", "threads")
    want = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(parse_args([str(a) for a in train_argv])).items()
            if k not in paths}
    have = {k: v for k, v in ckpt.get("args", {}).items() if k not in paths}
    if want != have:
        diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
        return f"other training arguments ({', '.join(diff)})"
    split = Path(bench) / "train"
    digest = hashlib.sha256((split / "manifest.jsonl").read_bytes() + (split / "labels.jsonl").read_bytes()).hexdigest()
    if ckpt.get("train_data_sha256") != digest:
        return "other training data"
    if ckpt.get("region_map_hash") != RegionMap.load(regions).content_hash:
        return "another region map"
    return None


def _same_benchmark(path: Path, size: dict, a) -> bool:
    """Whether ``dataset.json`` describes the benchmark this run asks for (a pure function of these)."""
    if not path.is_file():
        return False
    ds = json.loads(path.read_text())
    cities = size["cities"].split(",") if size["cities"] else None
    return (ds.get("generator") == _generator_version() and ds.get("seed") == a.seed and ds.get("frames") == size["frames"]
            and ds.get("variant") == a.variant and ds.get("videos", {}).get("per_city") == 0
            and (cities is None or ds.get("cities") == cities) and ds.get("layout") == "splits")


def _generator_version() -> str:
    sys.path.insert(0, str(ROOT / "training"))
    from anyd_bench import GENERATOR_VERSION

    return GENERATOR_VERSION


def _shown(path: Path) -> str:
    """A path as a reader of the checkout would write it (relative to it when inside)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def default_anyd() -> str | None:
    for p in (ROOT / "target" / "release" / "anyd", ROOT / "target" / "debug" / "anyd"):
        if p.is_file():
            return str(p)
    return None


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m anyd_train.ssl", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(ROOT / ".anyd" / "ssl"), help="run directory (created; an existing one resumes)")
    p.add_argument("--results", help="where ssl.json, ssl.md and the plots go [default: <out>/results; "
                                     "training/results for the committed run]")
    p.add_argument("--small", action="store_true", help="the test suite's size: 3 cities, 600 frames, 1 epoch, minutes")
    p.add_argument("--seed", type=int, default=0, help="benchmark and pool seed")
    p.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[0, 1, 2],
                   help="the CL seeds (the ensemble's members)")
    p.add_argument("--variant", default="hidden", help="benchmark variant (anyd_bench.generate --variant)")
    p.add_argument("--region-dropout", type=float, default=0.15, help="CL's region dropout (run_all.sh's)")
    p.add_argument("--target-ratio", type=float, default=0.5,
                   help="calibration target: this × the ADE of all validation labels")
    p.add_argument("--steps", type=int, help="retraining steps [default: 500; 10 with --small]")
    p.add_argument("--lr", type=float, default=1e-3, help="retraining peak learning rate (the paper's 1e-3)")
    p.add_argument("--pseudo-share", type=float, default=0.5, help="share of pseudo-labelled frames in a batch")
    p.add_argument("--reuse-runs", help="a runs directory (run_all.sh's .anyd/runs) whose anyd-s<S> runs are reused "
                                        "as CL when trained by the same command on the same data")
    p.add_argument("--jobs", type=int, default=2, help="steps run side by side (one thread each)")
    p.add_argument("--anyd", default=default_anyd(), help="the anyd binary [default: target/release/anyd, else debug]")
    a = p.parse_args(argv)
    a.size = "small" if a.small else "default"
    a.steps = a.steps if a.steps is not None else SIZES[a.size]["steps"]
    if len(a.seeds) < 2:
        p.error("--seeds needs at least two seeds (the ensemble's variance)")
    a.results = a.results or str(Path(a.out) / "results")
    argv = list(sys.argv[1:] if argv is None else argv)
    for i, v in enumerate(argv):  # the binary's path is the machine's, not the run's
        if v == "--anyd" and i + 1 < len(argv):
            argv[i + 1] = "ANYD"
    a.command = " ".join(["python -m anyd_train.ssl", *argv])
    return a


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        Loop(args).all()
    except SslError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
