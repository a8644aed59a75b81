#!/usr/bin/env bash
# lat/lon -> region lookups/s: the Rust RegionIndex (criterion, bench/benches/lookup.rs) against
# a scipy cKDTree batch query of the same 1 M points (bench/lookup_peer.py), side by side, both
# single-threaded (pinned to one CPU when taskset exists). Prints both rates and the ratio.
set -euo pipefail
cd "$(dirname "$0")/.."
export ANYD_BENCH_DIR="${ANYD_BENCH_DIR:-$PWD/target/bench-lookup}"
python="${ANYD_PYTHON:-.venv/bin/python}"
pin=()
if command -v taskset >/dev/null; then pin=(taskset -c "${BENCH_CPU:-0}"); fi
target="${CARGO_TARGET_DIR:-$PWD/target}"

# Build first (not pinned), then run the bench executable itself: no cargo lock waits while timing.
exe=$(cargo bench -p anyd-bench --bench lookup --no-run --message-format=json |
  "$python" -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "lookup" and m.get("executable"):
        print(m["executable"])')
CARGO_TARGET_DIR="$target" "${pin[@]}" "$exe" --bench --noplot 'lookup/1M_points$' >&2
peer=$("${pin[@]}" "$python" bench/lookup_peer.py --dir "$ANYD_BENCH_DIR" --json)

"$python" - "$target/criterion/lookup/1M_points/new/estimates.json" "$peer" <<'PY'
import json, sys
est = json.load(open(sys.argv[1]))
peer = json.loads(sys.argv[2])
ns = est["mean"]["point_estimate"]  # one iteration = all points
rust = peer["points"] / (ns * 1e-9)
print(f"rust RegionIndex::lookup : {rust / 1e6:8.2f} M lookups/s ({ns / peer['points']:.1f} ns each)")
print(f"scipy cKDTree (batch)    : {peer['lookups_per_s'] / 1e6:8.2f} M lookups/s")
print(f"ratio rust / scipy       : {rust / peer['lookups_per_s']:8.2f}x")
print(f"same region on in-city points: {peer['agreement_inside']:.4f}")
PY
