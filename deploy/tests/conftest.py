"""Fixtures of the deployment tests: the anyd binary, a pool of frames, one unsharded run of it.

The binary is `ANYD_BIN`, or the workspace's debug build (`target/debug/anyd`, which the test
build of `scripts/test.sh` makes); ONNX Runtime is `ORT_DYLIB_PATH` (set by
`eval "$(scripts/setup.sh --env)"`).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "data"

# Files of a finished run that hold the labels: a merge of shards must equal one run in each.
LABEL_FILES = ("labels.jsonl", "rejected.jsonl", "failed.jsonl", "labels.parquet", "rejected.parquet")

# The pool: the sample frames repeated under new ids, past the 5,000 frames.
POOL_REPEATS = 16
# Small chunks and batches: a shard takes a few seconds, long enough to be killed mid-run.
RUN_FLAGS = ["--chunk-size", "32", "--batch-size", "8"]


def anyd_bin() -> Path:
    path = Path(os.environ.get("ANYD_BIN", ROOT / "target" / "debug" / "anyd")).resolve()
    if not path.is_file():
        pytest.fail(f"{path} not found: build it with `cargo build -p anyd` or set ANYD_BIN")
    return path


def env() -> dict[str, str]:
    e = dict(os.environ)
    if "ORT_DYLIB_PATH" not in e:
        pytest.fail('ORT_DYLIB_PATH is not set: eval "$(scripts/setup.sh --env)" first')
    e.pop("JOB_COMPLETION_INDEX", None)
    e.pop("SLURM_ARRAY_TASK_ID", None)
    return e


def run_anyd(*args: str, extra_env: dict[str, str] | None = None, check: bool = True) -> subprocess.CompletedProcess:
    e = env()
    e.update(extra_env or {})
    p = subprocess.run([str(anyd_bin()), *args], env=e, capture_output=True, text=True)
    if check and p.returncode != 0:
        raise AssertionError(f"anyd {' '.join(args)} exited {p.returncode}:\n{p.stderr[-3000:]}")
    return p


def write_pool(path: Path, repeats: int = POOL_REPEATS) -> int:
    """The sample frames, `repeats` times under new ids, with absolute paths; returns the count."""
    n = 0
    with path.open("w") as out:
        for r in range(repeats):
            for line in (DATA / "frames" / "manifest.jsonl").read_text().splitlines():
                frame = json.loads(line)
                frame["id"] = f"{frame['id']}-r{r:02d}"
                frame["path"] = str(DATA / "frames" / frame["path"])
                out.write(json.dumps(frame) + "\n")
                n += 1
    return n


def journaled_chunks(shard_dir: Path) -> int:
    try:
        return sum(1 for line in (shard_dir / "journal.jsonl").read_text().splitlines() if line.strip())
    except FileNotFoundError:
        return 0


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def assert_same_labels(a: Path, b: Path) -> None:
    for name in LABEL_FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), f"{name} differs between {a} and {b}"


@pytest.fixture(scope="session")
def pool(tmp_path_factory) -> tuple[Path, int]:
    path = tmp_path_factory.mktemp("pool") / "pool.jsonl"
    return path, write_pool(path)


@pytest.fixture(scope="session")
def reference(pool, tmp_path_factory) -> Path:
    """One unsharded run over the pool, with the flags the shards get."""
    out = tmp_path_factory.mktemp("reference") / "one-run"
    run_anyd("pseudolabel", "run", "--manifest", str(pool[0]), "--out", str(out), "--progress", "quiet", *RUN_FLAGS)
    s = summary(out)
    assert s["frames"] == pool[1]
    assert s["kept"] > 0 and s["rejected"] > 0
    return out
