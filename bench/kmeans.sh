#!/usr/bin/env bash
# K-means build time: anyd's GridKMeans (regions/examples/kmeans_points.rs, release) against
# scikit-learn KMeans(n_clusters=10, n_init=1, algorithm="lloyd") (bench/kmeans_sklearn.py) on the
# same points file (bench/kmeans_gen.py, written once), for 1M and 10M points, run one after the
# other on the same machine with the same threads. Prints both wall times, the ratio (target
# <= 0.5), both inertias on the raw points and their relative difference (target within 0.5%),
# and anyd's peak RSS (target < 2 GB for 10M points).
#
# Each side runs REPEAT times (default 2), alternating, and the fastest run of each is reported,
# so a burst of load on a shared machine does not decide the ratio.
#
#   bench/kmeans.sh            # 1M and 10M
#   SIZES="1000000" REPEAT=3 bench/kmeans.sh
set -euo pipefail
cd "$(dirname "$0")/.."
python="${ANYD_PYTHON:-.venv/bin/python}"
dir="${ANYD_BENCH_DIR:-$PWD/target/bench-kmeans}"
sizes="${SIZES:-1000000 10000000}"
k="${K:-10}"
repeat="${REPEAT:-2}"
target="${CARGO_TARGET_DIR:-$PWD/target}"
mkdir -p "$dir"

cargo build --release -p anyd-regions --example kmeans_points >&2
anyd="$target/release/examples/kmeans_points"

printf '%-9s %10s %10s %7s %16s %16s %9s %10s\n' points anyd_s sklearn_s ratio anyd_inertia sklearn_inertia rel_diff anyd_MiB
for n in $sizes; do
  file="$dir/points-$n.f64"
  [ -f "$file" ] || "$python" bench/kmeans_gen.py "$n" "$file"
  ours=""; peer=""
  for _ in $(seq "$repeat"); do
    ours="$ours$("$anyd" "$file" --k "$k")"$'\n'
    peer="$peer$("$python" bench/kmeans_sklearn.py "$file" --k "$k")"$'\n'
  done
  "$python" - "$ours" "$peer" <<'PY'
import json, sys
runs = [[json.loads(l) for l in s.splitlines() if l.strip()] for s in sys.argv[1:3]]
a, b = (min(r, key=lambda x: x["seconds"]) for r in runs)
a["peak_rss_mib"] = max(x["peak_rss_mib"] for x in runs[0])
rel = (a["inertia"] - b["inertia"]) / b["inertia"]
print(f'{a["points"]:<9} {a["seconds"]:10.3f} {b["seconds"]:10.3f} {a["seconds"] / b["seconds"]:7.3f} '
      f'{a["inertia"]:16.6e} {b["inertia"]:16.6e} {rel:+9.4%} {a["peak_rss_mib"]:10.1f}')
print(f'  anyd: {a["iterations"]} Lloyd iterations, coreset {a["coreset"]} cells, {a["threads"]} threads, '
      f'read+project {a["read_project_s"]:.3f} s; sklearn: {b["iterations"]} iterations', file=sys.stderr)
PY
done
