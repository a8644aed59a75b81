#!/usr/bin/env bash
# lat/lon -> region lookups/s from Python: the `anyd` package's vectorised RegionMap.lookup_many
# against scipy's cKDTree (nearest centroid) and h3-py's latlng_to_cell, on the same N NumPy points
# (default 1 M), side by side in one run, one thread each (pinned to one CPU when taskset exists);
# prints each rate and the ratios (bench/lookup_py.py). Targets: >= 50 M points/s, >= 10x cKDTree.
#
#   bench/lookup_py.sh                 # 1 M points, best of 5
#   N=10000 REPEAT=2 bench/lookup_py.sh
#   MAP=other.json bench/lookup_py.sh
#
# It uses the anyd installed in .venv (scripts/setup.sh --training or --test builds it in the dev
# profile, dependencies at opt-level 1 and the binding at 3); RELEASE=1 first builds and installs a
# release wheel (a second build of the dependencies, a few minutes), which the next scripts/setup.sh
# replaces with the dev build again.
set -euo pipefail
cd "$(dirname "$0")/.."
python="${ANYD_PYTHON:-.venv/bin/python}"
pin=()
if command -v taskset >/dev/null; then pin=(taskset -c "${BENCH_CPU:-0}"); fi
if [ "${RELEASE:-0}" = 1 ]; then
  wheels="${CARGO_TARGET_DIR:-target}/anyd-wheel-release"
  rm -rf "$wheels"
  "$(dirname "$python")/maturin" build --release --manifest-path python/Cargo.toml --interpreter "$python" --out "$wheels" >&2
  "$python" -m pip install -q --disable-pip-version-check --no-deps --force-reinstall "$wheels"/anyd-*.whl >&2
  rm -f .venv/.anyd-python-package  # setup.sh's stamp: its dev build is no longer the installed one
fi
if ! "$python" -c 'import anyd, h3, scipy' 2>/dev/null; then
  echo "lookup_py.sh: needs the anyd package, h3 and scipy in $python: run scripts/setup.sh --test" >&2
  exit 1
fi
# One thread for NumPy/scipy too, so every contender runs on the one pinned core.
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
exec "${pin[@]}" "$python" bench/lookup_py.py --map "${MAP:-data/regions.json}" --n "${N:-1000000}" --repeat "${REPEAT:-5}" "$@"
