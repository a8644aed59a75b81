#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs what the tests need (scripts/setup.sh), then runs
# the Rust workspace's tests (unit, integration, end-to-end, doc tests) and the Python training tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --training --test >/dev/null
eval "$(bash scripts/setup.sh --env)"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
# A one-off build (CI, a fresh clone) gains nothing from incremental state but its disk space.
if [ -n "${CI:-}" ]; then export CARGO_INCREMENTAL=0; fi
echo "== cargo test (workspace)"
cargo test --workspace --locked
echo "== pytest (training/)"
(cd training && "$ANYD_PYTHON" -m pytest -q tests)
