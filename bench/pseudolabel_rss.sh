#!/usr/bin/env bash
# Peak memory of `anyd pseudolabel run` against manifest size (issue 4: "1M-frame manifests must run
# in < 1 GB RSS").
#
#   bench/pseudolabel_rss.sh [N=1000000 ...]        e.g. bench/pseudolabel_rss.sh 10000 100000 1000000
#
# For each N: writes an N-line manifest (unique ids `rss-0000000`…, paths reusing the sample JPEGs of
# data/frames: the pipeline requires ids, not paths, to be unique, and decodes every item from its
# file again, so repeated paths cost the same work), runs the release binary on it under
# `/usr/bin/time -v` and samples the process's VmRSS / VmHWM from /proc every INTERVAL seconds with
# the chunks finished so far. A flat RSS curve and a peak that does not grow with N mean the bounded
# queues hold; a peak growing with N means some structure is O(N) (work order, filter, summary).
#
# Models: by default the tiny three-seed test ensemble (pseudolabel/tests/fixtures/models, with its
# fixture map, cities MIA and PIT) so inference is cheap and 1M frames take minutes instead of an
# hour: the question is the pipeline's memory, not the models' (their weights and ONNX Runtime's
# arenas are a constant, checked by MODELS=data/models at a smaller N).
#
# Env: MODELS, REGIONS (model dir / region map; MODELS=data/models uses data/regions.json and every
#      city), FILTER (run flags, default "--keep 0.5"), INTERVAL (s, default 2), THREADS,
#      ORT_THREADS, KEEP_OUT=1 (keep the run directory; it is ~3 kB per frame on disk), ANYD_BIN
#      (use this binary instead of building target/release/anyd).
# Prints one table row per N: wall s, frames/s, peak RSS (time -v), last sampled RSS, load average.
# Sample curves: .anyd/bench-rss/rss-N.tsv (elapsed_s, rss_mb, hwm_mb, chunks_done).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -gt 0 ] || set -- 1000000
eval "$(scripts/setup.sh --env)"
PY=${ANYD_PYTHON:-.venv/bin/python}
INTERVAL=${INTERVAL:-2}
CPUS=$(nproc)
THREADS=${THREADS:-$CPUS}
ORT_THREADS=${ORT_THREADS:-1}
FILTER=${FILTER:---keep 0.5}
MODELS=${MODELS:-pseudolabel/tests/fixtures/models}
if [ "$MODELS" = pseudolabel/tests/fixtures/models ]; then
  REGIONS=${REGIONS:-pseudolabel/tests/fixtures/regions.json}
  CITIES=${CITIES:-MIA,PIT}  # the fixture map's cities
else
  REGIONS=${REGIONS:-data/regions.json}
  CITIES=${CITIES:-}
fi
work=.anyd/bench-rss
mkdir -p "$work"

if [ -n "${ANYD_BIN:-}" ]; then
  bin=$ANYD_BIN  # a binary built elsewhere (e.g. while the checkout does not build)
else
  echo "bench: building (release)" >&2
  cargo build --release -q -p anyd >&2
  bin=target/release/anyd
fi
cat data/frames/*/*.jpg > /dev/null  # page cache warm: the first N does not pay for cold reads

rows=()
for N in "$@"; do
  manifest="$work/manifest-$N${CITIES:+-$CITIES}.jsonl"
  [ -f "$manifest" ] || "$PY" bench/pseudolabel_rss_manifest.py data/frames "$manifest" "$N" $CITIES
  out="$work/out-$N"
  rm -rf "$out"
  tsv="$work/rss-$N.tsv"
  printf 'elapsed_s\trss_mb\thwm_mb\tchunks_done\n' > "$tsv"
  start=$(date +%s.%N)
  # shellcheck disable=SC2086
  /usr/bin/time -v -o "$work/time-$N.txt" "$bin" pseudolabel run --out "$out" --model "$MODELS" \
    --regions "$REGIONS" --manifest "$manifest" $FILTER --threads "$THREADS" \
    --ort-threads "$ORT_THREADS" --progress quiet 2> "$work/run-$N.log" &
  tpid=$!
  pid=""
  while kill -0 "$tpid" 2> /dev/null; do
    [ -n "$pid" ] || pid=$(pgrep -P "$tpid" || true)
    if [ -n "$pid" ] && [ -r "/proc/$pid/status" ]; then
      rss=$(awk '/^VmRSS/ {print $2}' "/proc/$pid/status" 2> /dev/null || true)
      hwm=$(awk '/^VmHWM/ {print $2}' "/proc/$pid/status" 2> /dev/null || true)
      chunks=0; [ ! -f "$out/journal.jsonl" ] || chunks=$(wc -l < "$out/journal.jsonl")
      now=$(date +%s.%N)
      [ -z "$rss" ] || printf '%.1f\t%.1f\t%.1f\t%s\n' "$(echo "$now - $start" | bc)" \
        "$(echo "$rss / 1024" | bc -l)" "$(echo "$hwm / 1024" | bc -l)" "$chunks" >> "$tsv"
    fi
    sleep "$INTERVAL"
  done
  rc=0; wait "$tpid" || rc=$?
  if [ $rc != 0 ] && [ $rc != 3 ]; then
    echo "bench: run on N=$N failed (exit $rc):" >&2; tail -20 "$work/run-$N.log" >&2; exit 1
  fi
  load=$(cut -d' ' -f1-3 /proc/loadavg)
  row=$("$PY" - "$N" "$work/time-$N.txt" "$out/summary.json" "$tsv" "$load" <<'PYEOF'
import json, sys
n, timef, summaryf, tsv, load = sys.argv[1:6]
t = {}
for line in open(timef):
    k, _, v = line.strip().rpartition(": ")
    t[k] = v
peak_mb = int(t["Maximum resident set size (kbytes)"]) / 1024
w = t["Elapsed (wall clock) time (h:mm:ss or m:ss)"].split(":")
wall = sum(float(x) * 60 ** i for i, x in enumerate(reversed(w)))
s = json.load(open(summaryf))
assert s["frames"] + s["failed"] == int(n), f"summary has {s['frames']} + {s['failed']} frames, expected {n}"
rows = [l.split("\t") for l in open(tsv).read().splitlines()[1:]]
# RSS once a tenth of the chunks were done vs the last sample: equal when flat.
early = next((float(r[1]) for r in rows if int(r[3]) > 0), float("nan"))
last = float(rows[-1][1]) if rows else float("nan")
print(f"{int(n):>9} {wall:>8.1f} {int(n) / wall:>9.0f} {peak_mb:>9.1f} {early:>9.1f} {last:>9.1f} {s['failed']:>6}  {load}")
PYEOF
)
  rows+=("$row")
  echo "$row" >&2
  [ "${KEEP_OUT:-0}" = 1 ] || rm -rf "$out"
done

echo "models: $MODELS  map: $REGIONS  filter: $FILTER  decode threads: $THREADS  ort threads: $ORT_THREADS  cpus: $CPUS"
printf '%9s %8s %9s %9s %9s %9s %6s  %s\n' N wall_s frames/s peak_MB rss1_MB rss_end_MB failed "load avg (1/5/15 min)"
printf '%s\n' "${rows[@]}"
echo "peak_MB: time -v maximum resident set size; rss1_MB: first sample after a chunk finished; rss_end_MB: last sample."
