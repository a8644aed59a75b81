"""Helpers shared by the training tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def anyd_binary() -> Path:
    """The `anyd` binary: $ANYD_BIN, else the newer of target/debug/anyd and target/release/anyd
    (scripts/test.sh runs `cargo test` first, which builds target/debug/anyd)."""
    if os.environ.get("ANYD_BIN"):
        return Path(os.environ["ANYD_BIN"])
    built = [p for p in (REPO / "target" / "debug" / "anyd", REPO / "target" / "release" / "anyd") if p.is_file()]
    if not built:
        pytest.fail("no anyd binary: run `cargo build -p anyd` (or set ANYD_BIN)")
    return max(built, key=lambda p: p.stat().st_mtime)
