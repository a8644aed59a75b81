"""Helpers shared by the training tests."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


# The files that take longest, longest first (`pytest --durations`, 2026-12-25: test_ssl's loop and its
# added students are about 60 % of the training tests' time). scripts/test.sh runs two workers that each
# take whole files in collection order (`-n 2 --dist loadfile --no-loadscope-reorder`): test_ssl then starts
# at once instead of after the files with more tests, and the short files fill the other worker around it.
LONGEST_FIRST = ("test_ssl.py", "test_table2.py", "test_train.py", "test_mobilenet.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests keep their order


def anyd_binary() -> Path:
    """The `anyd` binary: $ANYD_BIN, else the newer of target/debug/anyd and target/release/anyd
    (scripts/test.sh runs `cargo test` first, which builds target/debug/anyd)."""
    if os.environ.get("ANYD_BIN"):
        return Path(os.environ["ANYD_BIN"])
    built = [p for p in (REPO / "target" / "debug" / "anyd", REPO / "target" / "release" / "anyd") if p.is_file()]
    if not built:
        pytest.fail("no anyd binary: run `cargo build -p anyd` (or set ANYD_BIN)")
    return max(built, key=lambda p: p.stat().st_mtime)


def pipeline_run(tmp_path_factory, name: str, run) -> tuple[Path, subprocess.CompletedProcess]:
    """A pipeline's run that a module's tests share: ``run(out)`` into a fresh directory, which must
    succeed (else the tail of its stderr); returns the directory and the finished process."""
    out = tmp_path_factory.mktemp(name)
    proc = run(out)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out, proc


def stamped_steps(out: Path) -> set[str]:
    """The steps that a pipeline (``anyd_train.steps.Steps``) run into ``out`` has stamped as done."""
    return {p.stem for p in (out / "steps").glob("*.json")}
