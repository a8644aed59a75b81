#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs what the tests need (scripts/setup.sh, which also
# builds the Python package anyd), then runs the Rust workspace's tests (unit, integration, end-to-end,
# doc tests), the Python training tests and the anyd package's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS=0
echo "== setup (scripts/setup.sh; installers' output in .anyd/setup.log)"
bash scripts/setup.sh --training --test >/dev/null
eval "$(bash scripts/setup.sh --env)"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
# A one-off build (CI, a fresh clone) gains nothing from incremental state but its disk space; and
# CI's verdict should depend on the commit alone, so its property tests run from a fixed seed
# (elsewhere each run draws a new one and explores further).
if [ -n "${CI:-}" ]; then
  export CARGO_INCREMENTAL=0
  export PROPTEST_RNG_SEED="${PROPTEST_RNG_SEED:-20261214}"
fi
# Every test server is on loopback: never send that traffic to a proxy the environment names.
export NO_PROXY="${NO_PROXY:+$NO_PROXY,}127.0.0.1,localhost,::1"
export no_proxy="$NO_PROXY"
# Each phase's wall time, so a slow CI run shows where its minutes went.
phase() { echo "== $1 (at ${SECONDS}s)"; }
phase "cargo test (workspace)"
# anyd-py (python/) is the Python extension: built and installed by setup.sh, tested by pytest below.
cargo test --workspace --exclude anyd-py --locked
phase "pytest (training/)"
(cd training && "$ANYD_PYTHON" -m pytest -q tests)
phase "pytest (python/: the anyd package)"
"$ANYD_PYTHON" -m pytest -q python/tests
phase "done"
