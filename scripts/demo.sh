#!/usr/bin/env bash
# The main job on the embedded default data, from a fresh clone: installs what anyd needs
# (scripts/setup.sh), builds the release binary and runs `anyd demo` (extra arguments are passed on).
set -euo pipefail
cd "$(dirname "$0")/.."
# setup.sh logs one line per step on stderr; its stdout is the `export` lines read below.
bash scripts/setup.sh >/dev/null
eval "$(bash scripts/setup.sh --env)"
# One line for the build, as for each set-up step: cargo's few hundred lines go to a log, and
# are shown only when the build fails.
mkdir -p .anyd
build_log=.anyd/demo-build.log
echo "demo: building anyd (release; a few minutes on a fresh clone; cargo's output in $build_log)" >&2
start=$SECONDS
if ! cargo build --release --locked -p anyd >"$build_log" 2>&1; then
  tail -n 30 "$build_log" >&2
  echo "demo: the build failed; its whole output is in $build_log" >&2
  exit 1
fi
echo "demo: built in $((SECONDS - start)) s" >&2
exec "${CARGO_TARGET_DIR:-target}/release/anyd" demo "$@"
