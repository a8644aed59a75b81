#!/usr/bin/env bash
# Pseudo-labelling throughput, three pipelines side by side in one run on the same frames:
#   rust   `anyd pseudolabel run` (release): read + decode + resize + 3-model ensemble + write
#   bound  the same ensemble run by ort on pre-built tensors of the same batch size (no I/O)
#   python bench/pseudolabel_py.py: PIL + numpy + onnxruntime doing the same work
# Prints frames/s and the ratios rust/bound (target >= 0.8) and rust/python (target >= 2).
#
#   bench/pseudolabel.sh [N_FRAMES=2000] [BATCH=32]
# Env: MODELS (dir with ensemble.toml; default data/models, else the test fixtures),
#      REGIONS (default data/regions.json with data/models), THREADS (decode), ORT_THREADS.
set -euo pipefail
cd "$(dirname "$0")/.."
N=${1:-2000}
BATCH=${2:-32}
eval "$(scripts/setup.sh --env)"
PY=${ANYD_PYTHON:-.venv/bin/python}
CPUS=$(nproc)
THREADS=${THREADS:-$CPUS}
ORT_THREADS=${ORT_THREADS:-$CPUS}
work=.anyd/bench-pseudolabel
mkdir -p "$work"

if [ -z "${MODELS:-}" ]; then
  if [ -f data/models/ensemble.toml ] && [ -f data/regions.json ]; then
    MODELS=data/models; REGIONS=${REGIONS:-data/regions.json}
  else
    echo "bench: data/models not there yet: using the tiny test models (ratios then measure I/O, not inference)" >&2
    MODELS=pseudolabel/tests/fixtures/models; REGIONS=${REGIONS:-pseudolabel/tests/fixtures/regions.json}
    CITIES=MIA,PIT  # the fixture map's cities
  fi
fi
CITIES=${CITIES:-}
REGIONS=${REGIONS:-data/regions.json}

frames="$work/frames-$N${CITIES:+-$CITIES}"
if [ ! -f "$frames/manifest.jsonl" ]; then
  echo "bench: making $N frames from data/frames in $frames" >&2
  rm -rf "$frames.tmp"
  "$PY" bench/pseudolabel_frames.py data/frames "$frames.tmp" "$N" $CITIES
  mv "$frames.tmp" "$frames"
fi

echo "bench: building (release)" >&2
cargo build --release -q -p anyd >&2
cargo build --release -q -p anyd-pseudolabel --example ort_bound >&2
bin=target/release/anyd

# Warm the page cache so the first contender does not pay for cold reads.
cat "$frames"/*/*.jpg > /dev/null

rm -rf "$work/out"
"$bin" pseudolabel run --out "$work/out" --model "$MODELS" --manifest "$frames/manifest.jsonl" \
  --regions "$REGIONS" --batch-size "$BATCH" --threads "$THREADS" --ort-threads "$ORT_THREADS" \
  --progress quiet 2> "$work/rust.log" || { rc=$?; [ $rc = 3 ] || { cat "$work/rust.log" >&2; exit $rc; }; }
rust=$("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["throughput"]["frames_per_s"])' "$work/out/summary.json")

bound=$(target/release/examples/ort_bound --model "$MODELS" --frames "$N" --batch-size "$BATCH" --ort-threads "$ORT_THREADS" \
  | "$PY" -c 'import json,sys; print(json.load(sys.stdin)["frames_per_s"])')

python=$("$PY" bench/pseudolabel_py.py --manifest "$frames/manifest.jsonl" --ensemble "$MODELS/ensemble.toml" \
  --regions "$REGIONS" --out "$work/python-labels.jsonl" --batch-size "$BATCH" --threads "$ORT_THREADS" \
  | "$PY" -c 'import json,sys; print(json.load(sys.stdin)["frames_per_s"])')

"$PY" - "$rust" "$bound" "$python" <<PYEOF
import sys
rust, bound, python = map(float, sys.argv[1:4])
print(f"frames: $N  batch: $BATCH  decode threads: $THREADS  ort intra-op threads: $ORT_THREADS  cpus: $CPUS  models: $MODELS")
print(f"rust end-to-end   {rust:10.1f} frames/s")
print(f"ort bound         {bound:10.1f} frames/s   rust/bound  = {rust / bound:.2f}  (target >= 0.8)")
print(f"python pipeline   {python:10.1f} frames/s   rust/python = {rust / python:.2f}  (target >= 2)")
PYEOF
