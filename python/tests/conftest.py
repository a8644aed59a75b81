"""Helpers of the `anyd` package's tests (run against the installed package: scripts/setup.sh
builds and installs it into .venv; scripts/test.sh runs these after `cargo test`)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
MAP = REPO / "data" / "regions.json"


def anyd_binary() -> Path:
    """The `anyd` CLI: $ANYD_BIN, else the newer of target/debug/anyd and target/release/anyd
    (as training/tests/conftest.py finds it; `cargo test` builds target/debug/anyd)."""
    if os.environ.get("ANYD_BIN"):
        return Path(os.environ["ANYD_BIN"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    built = [p for p in (target / "debug" / "anyd", target / "release" / "anyd") if p.is_file()]
    if not built:
        pytest.fail("no anyd binary: run `cargo build -p anyd` (or set ANYD_BIN)")
    return max(built, key=lambda p: p.stat().st_mtime)


def cli(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    """Run `anyd ARGS…`, capturing text output."""
    return subprocess.run([str(anyd_binary()), *args], input=stdin, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="session")
def region_map():
    import anyd

    return anyd.RegionMap.open(MAP)
