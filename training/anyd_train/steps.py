"""The pipelines' steps: hash-stamped, resumable, run side by side. ``anyd_train.table2`` (Table 2:
``training/run_all.sh``) and ``anyd_train.ssl`` (the semi-supervised loop) are both a ``Steps``:

- a step is a name, its inputs (hashed), a body that makes its outputs and a function that hashes
  them; ``<out>/steps/<name>.json`` records the inputs' hash, the outputs' hash and the wall time,
  and a step whose inputs are unchanged is skipped. Inputs are the hashes of the steps before and
  the resolved arguments of the command, so a changed recipe (``anyd_train.recipe``, the commands'
  defaults) re-runs what it affects and nothing else, and a run killed at any point resumes;
- ``run`` starts a step's command, a Python one forked from a process that has imported torch
  once (``preload.py``), its output in the step's log, which begins with the command line;
- ``supervised`` is the one step that trains an ``anyd_train.train`` run, shared by Table 2's
  models and the loop's CL: a finished run of the same command on the same data is adopted (the
  other pipeline's, or one made before its stamp), a killed one resumes from its ``resume.pt``;
- ``wall_time`` is the pipeline's time: the union of its steps' intervals (two run side by side).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from .preload import run_module
from .recipe import Recipe

ROOT = Path(__file__).resolve().parents[2]


class StepError(RuntimeError):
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


def wall_time(stamps: dict[str, dict]) -> dict:
    """A pipeline's wall time from its steps' stamps: each step's seconds, and the total as the union
    of their intervals (steps ran side by side) plus the recorded time of outputs adopted from an
    earlier run of the same command (``unknown``: adopted without a recorded time).

    >>> wall_time({"a": {"seconds": 10, "started": 0, "finished": 10},
    ...            "b": {"seconds": 8, "started": 5, "finished": 13}})["total_s"]
    13.0
    """
    wall = {k: v["seconds"] for k, v in stamps.items()}
    adopted = {k: v["adopted"] for k, v in stamps.items() if v.get("adopted")}
    spans = [(v["started"], v["finished"]) for v in stamps.values() if "started" in v and not v.get("adopted")]
    spans += [(a["finished"] - a["seconds"], a["finished"]) for a in adopted.values()
              if a.get("seconds") is not None and a.get("finished") is not None]
    total, end = 0.0, float("-inf")
    for a, b in sorted(spans):
        total += max(0.0, b - max(a, end))
        end = max(end, b)
    return {"steps_s": wall, "total_s": round(total, 1), "adopted": adopted,
            "unknown": sorted(k for k, v in adopted.items() if v.get("seconds") is None)}


def read_stamps(steps_dir: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(Path(steps_dir).glob("*.json"))}


def weights_sha(path: Path) -> str:
    """sha256 of a checkpoint's weights (the file also holds timings, which differ run to run)."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=False)["state_dict"]
    d = hashlib.sha256()
    for k in sorted(state):
        d.update(k.encode() + b"\0" + state[k].detach().contiguous().numpy().tobytes())
    return d.hexdigest()


def ckpt_seconds(path: Path) -> float:
    import torch

    return float(torch.load(path, map_location="cpu", weights_only=False)["seconds"])


WHERE = ("data", "regions", "out", "cache", "threads")
"""``anyd_train.train``'s arguments that say where a run reads and writes (and how fast), not what it trains."""


def train_args(train_argv: list) -> dict:
    """The arguments ``anyd_train.train`` resolves ``train_argv`` to (its defaults are the recipe's),
    ``WHERE`` aside: what a checkpoint records of the command that trained it."""
    from .train import parse_args

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(parse_args([str(a) for a in train_argv])).items()
            if k not in WHERE}


def same_run(ckpt_path: Path, train_argv: list, bench: Path, regions: Path) -> str | None:
    """None when ``ckpt_path`` is a finished ``anyd_train.train`` run of ``train_argv`` (paths
    aside) on this benchmark's train split and this region map; else why not."""
    if not ckpt_path.is_file():
        return "no model.pt"
    import torch

    from .regions import RegionMap

    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    want = train_args(train_argv)
    have = {k: v for k, v in ckpt.get("args", {}).items() if k not in WHERE}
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


def supervised_flags(size: Recipe, model: str, seed: int, region_dropout: float, epochs: int | None = None,
                     patience: int | None = None) -> list:
    """``anyd_train.train``'s flags for one of the recipe's supervised runs: Table 2's models and the
    SSL loop's CL are the same command (so either pipeline adopts the other's runs); the rest of the
    recipe is the command's defaults, which its resolved arguments (the stamps) hold."""
    return ["--model", model, "--seed", seed, "--epochs", size.epochs if epochs is None else epochs,
            "--patience", size.patience if patience is None else patience, "--min-epochs", size.min_epochs,
            "--region-dropout", region_dropout,
            "--threads", 1]


def generator_version() -> str:
    sys.path.insert(0, str(ROOT / "training"))
    from anyd_bench import GENERATOR_VERSION

    return GENERATOR_VERSION


def same_benchmark(path: Path, size: Recipe, seed: int, variant: str, conditions: str) -> bool:
    """Whether ``dataset.json`` describes the benchmark asked for (a pure function of these)."""
    if not path.is_file():
        return False
    ds = json.loads(path.read_text())
    cities = size.cities.split(",") if size.cities else None
    have = (ds.get("conditions") or {}).get("name", "same")  # absent: same (generator 2.0's dataset.json)
    return (ds.get("generator") == generator_version() and ds.get("seed") == seed and ds.get("frames") == size.frames
            and ds.get("variant") == variant and have == conditions and ds.get("videos", {}).get("per_city") == 0
            and (cities is None or ds.get("cities") == cities) and ds.get("layout") == "splits")


def shown(path: Path) -> str:
    """A path as a reader of the checkout would write it (relative to it when inside)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


class Steps:
    """A pipeline's directory, its record of finished steps, and the means to run them."""

    prefix = "steps"

    def __init__(self, out: Path, jobs: int = 2):
        self.out = Path(out).resolve()
        self.jobs = jobs
        self.py = sys.executable
        self.steps_dir = self.out / "steps"
        self.steps_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, PYTHONPATH=str(ROOT / "training") + os.pathsep + os.environ.get("PYTHONPATH", ""))

    # -- bookkeeping -------------------------------------------------------------------------
    def log(self, msg: str) -> None:
        # one write per line: print's separate write of the newline let two queues' lines run together
        sys.stderr.write(f"{self.prefix}: {msg}\n")
        sys.stderr.flush()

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
        """Run ``body()`` unless a stamp with the same inputs exists; ``outputs()`` hashes the result.
        ``body`` may return a record of outputs it adopted (made earlier by the same command)."""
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
            if cmd[:2] == [self.py, "-m"]:  # a Python step: forked with torch already imported (preload.py)
                returncode = run_module(cmd[2], cmd[3:], cwd=cwd or ROOT, env=self.env, log_file=log_file)
            else:
                returncode = subprocess.run(cmd, cwd=cwd or ROOT, env=self.env, stdout=lf,
                                            stderr=subprocess.STDOUT).returncode
        if returncode != 0:
            tail = "\n".join(log_file.read_text(errors="replace").strip().splitlines()[-15:])
            raise StepError(f"step {name}: `{' '.join(cmd)}` exited with {returncode} (log: {log_file}):\n{tail}")

    def parallel(self, *calls):
        """Run zero-argument callables side by side (two CPUs: two queues), in order within each:
        a call starts when a queue is free, so the longest first is the best order."""
        with ThreadPoolExecutor(max_workers=self.jobs) as ex:
            futures = [ex.submit(c) for c in calls]
            return [f.result() for f in futures]

    def wall_time(self) -> dict:
        return wall_time(read_stamps(self.steps_dir))

    # -- shared steps ------------------------------------------------------------------------
    def bench(self, bench: Path, size: Recipe, seed: int, variant: str, conditions: str) -> dict:
        """``anyd_bench.generate``: the labelled benchmark (the same call for Table 2 and the loop)."""
        cmd = [self.py, "-m", "anyd_bench.generate", "--out", bench, "--frames", size.frames, "--seed", seed,
               "--videos-per-city", 0, "--variant", variant, "--overwrite"]
        if size.cities:
            cmd += ["--cities", size.cities]
        if conditions != "same":  # absent for ``same``: the same-distribution run's stamps stay valid
            cmd += ["--conditions", conditions]

        def body():
            if same_benchmark(bench / "dataset.json", size, seed, variant, conditions):  # e.g. the other pipeline's
                self.log(f"bench: {bench} already holds this benchmark, reused")
                return {"from": shown(bench), "seconds": None}
            self.run("bench", cmd, cwd=ROOT / "training", log_file=self.out / "bench.log")

        return self.step("bench", {"cmd": [str(c) for c in cmd[1:]], "generator": generator_version()}, body,
                         lambda: {"dataset.json": sha256_file(bench / "dataset.json")})

    def supervised(self, name: str, run: Path, cmd: list, bench: Path, regions: Path, bench_rec: dict,
                   regions_rec: dict, reuse: list[Path] = ()) -> dict:
        """Step ``name``: ``cmd`` (an ``anyd_train.train`` command whose ``--out`` is ``run``), stamped on
        the benchmark, the map and the arguments as ``anyd_train.train`` resolves them: a changed
        recipe (its defaults) re-runs it, and so everything stamped on its weights."""
        train_argv = cmd[3:]

        def body():
            # stamped on other inputs (or by a loop whose stamps held its flags, not the resolved
            # arguments): start over, unless the run there is this very command on this data
            if self.stamp_path(name).is_file() and same_run(run / "model.pt", train_argv, bench, regions) is not None:
                shutil.rmtree(run, ignore_errors=True)
            # a finished run of the same command on the same data (the other pipeline's) is adopted
            for cand in [run, *map(Path, reuse)]:
                why = same_run(cand / "model.pt", train_argv, bench, regions)
                if why is None:
                    if cand != run:
                        shutil.rmtree(run, ignore_errors=True)
                        shutil.copytree(cand, run)
                    self.log(f"{name}: {cand} was trained by the same command on the same data, reused")
                    return {"from": shown(cand), "seconds": ckpt_seconds(run / "model.pt"),
                            "finished": round((cand / "model.pt").stat().st_mtime, 1)}
                if (cand / "model.pt").is_file():
                    self.log(f"{name}: {cand} not reused: {why}")
            (run / "model.pt").unlink(missing_ok=True)
            if (run / "resume.pt").is_file() and not _resumable(run / "resume.pt", train_argv):
                self.log(f"{name}: {run / 'resume.pt'} is another command's, started over")
                shutil.rmtree(run, ignore_errors=True)
            run.mkdir(parents=True, exist_ok=True)  # a resume.pt of this command resumes a killed run
            self.run(name, cmd, log_file=run.with_suffix(".log"))

        inputs = {"bench": bench_rec["outputs"], "regions": regions_rec["outputs"], "args": train_args(train_argv)}
        return self.step(name, inputs, body, lambda: {"weights": weights_sha(run / "model.pt")})


def run_pipeline(pipeline, args) -> int:
    """A pipeline's ``main``: build it from its parsed ``args`` and run every step (``.all()``); a
    failed step is one ``error:`` line on stderr and exit status 1 (``anyd_train.table2``,
    ``anyd_train.ssl``)."""
    try:
        pipeline(args).all()
    except StepError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


def _resumable(resume: Path, train_argv: list) -> bool:
    """Whether ``resume.pt`` is a killed run of ``train_argv`` (its arguments, ``threads`` aside)."""
    import torch

    from .train import parse_args

    state = torch.load(resume, map_location="cpu", weights_only=False)
    want = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(parse_args([str(a) for a in train_argv])).items()
            if k != "threads"}
    return state.get("args") == want
