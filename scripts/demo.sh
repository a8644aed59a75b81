#!/usr/bin/env bash
# The main job on the embedded default data, from a fresh clone: installs what anyd needs
# (scripts/setup.sh), builds the release binary and runs `anyd demo` (extra arguments are passed on).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
eval "$(bash scripts/setup.sh --env)"
cargo build --release --locked -p anyd
exec "${CARGO_TARGET_DIR:-target}/release/anyd" demo "$@"
