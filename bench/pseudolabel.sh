#!/usr/bin/env bash
# Pseudo-labelling throughput, three pipelines side by side in one run on the same frames:
#   rust   `anyd pseudolabel run` (release): read + decode + resize + 3-model ensemble + write
#   bound  the same ensemble run by ort on pre-built tensors of the same batch size (no I/O)
#   python bench/pseudolabel_py.py: PIL + numpy + onnxruntime doing the same work
# Prints frames/s, the ratios rust/bound (target >= 0.9) and rust/python (target >= 2), and the
# ONNX Runtime settings each contender used. rust's frames/s count its whole run up to the last
# label (loading the models included; the filtering and final files after it are not); the bound
# is printed twice: its steady state (after loading and a warm-up batch: the ratio the targets
# were set on) and from its start (loading and the first batch counted, as in rust's). The bound gets the same ONNX Runtime flags as the
# pipeline (ORT_FLAGS, default: none = the pipeline's defaults), so it measures the models as the
# pipeline runs them. It runs one batch at a time (the bound the target was set on) and, on a
# second line, with as many batches in flight as the pipeline (`ort_bound --lanes pipeline`,
# EnsembleOptions::batches_in_flight), which keeps the cores busy at every batch's end: rust/that
# is the share of the models' own best the pipeline reaches. The Python peer is a straightforward onnxruntime user: default SessionOptions
# except intra_op_num_threads = the CPU count (what onnxruntime picks anyway), members in turn.
#
#   bench/pseudolabel.sh [N_FRAMES=5000] [BATCH=32]
#   SCALES=1,2,4,0.75 bench/pseudolabel.sh 5000 32                 # mixed sizes up to 640x384
#   SCALES=1,2,4,0.75 DRAFT=1 bench/pseudolabel.sh 5000 32         # ... with --jpeg-decoding draft
# Frames: the benchmark generator's sample frames (data/frames, 160x96, the models' input is 80x48)
# repeated to N and re-encoded; SCALES makes them cycle through other sizes (one factor per pass
# over the 330 sample frames).
# Env: MODELS (dir with ensemble.toml; default data/models, else the test fixtures),
#      REGIONS (default data/regions.json with data/models), THREADS (decode threads; default: the
#      pipeline's own default), ORT_FLAGS (extra `anyd pseudolabel run` ONNX Runtime flags for rust
#      and bound, e.g. "--sequential-members --ort-threads 2 --ort-spinning" = onnxruntime's defaults),
#      PY_THREADS (the Python peer's intra_op_num_threads; default: the CPU count),
#      ROUNDS (alternating rust / bound rounds, default 3: the ratios printed are the rounds'
#      medians; ROUNDS=1 is the single pass of earlier versions),
#      SCALES (frame size factors, default 1), DRAFT=1 (rust --jpeg-decoding draft and the Python
#      peer's Image.draft: both shrink large JPEGs while decoding; the bound has no decoding).
set -euo pipefail
cd "$(dirname "$0")/.."
N=${1:-5000}  # at 1000 each contender runs ~1 s and the ratio is noise
BATCH=${2:-32}
eval "$(scripts/setup.sh --env)"
PY=${ANYD_PYTHON:-.venv/bin/python}
CPUS=$(nproc)
THREADS=${THREADS:-}
ORT_FLAGS=${ORT_FLAGS:-}
PY_THREADS=${PY_THREADS:-$CPUS}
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
SCALES=${SCALES:-1}
ROUNDS=${ROUNDS:-3}
case "$ROUNDS" in ""|*[!0-9]*|0) echo "bench: ROUNDS must be a whole number >= 1, not $ROUNDS" >&2; exit 2 ;; esac
# DRAFT=1 turns draft decoding on; unset, empty or 0 leaves it off.
case "${DRAFT:-0}" in 0|"") DRAFT= ;; 1) DRAFT=1 ;; *) echo "bench: DRAFT must be 0 or 1, not $DRAFT" >&2; exit 2 ;; esac

frames="$work/frames-$N${CITIES:+-$CITIES}-x${SCALES//,/_}"
if [ ! -f "$frames/manifest.jsonl" ]; then
  echo "bench: making $N frames from data/frames in $frames" >&2
  rm -rf "$frames.tmp"
  SCALES=$SCALES "$PY" bench/pseudolabel_frames.py data/frames "$frames.tmp" "$N" $CITIES
  mv "$frames.tmp" "$frames"
fi

echo "bench: building (release)" >&2
cargo build --release -q -p anyd >&2
cargo build --release -q -p anyd-pseudolabel --example ort_bound >&2
bin=target/release/anyd

# Warm the page cache so the first contender does not pay for cold reads.
cat "$frames"/*/*.jpg > /dev/null

# The pipeline and the bound run in ROUNDS alternating rounds (odd rounds rust first, even rounds
# the bound first): this machine's speed drifts by 20-30 % within a minute, so one pair measures
# the drift as much as the pipeline. The ratios are each round's, and the summary is their
# median. ROUNDS=1 is the single pass of earlier versions (rust, then the bound).
run_rust() {
  rm -rf "$work/out"
  "$bin" pseudolabel run --out "$work/out" --model "$MODELS" --manifest "$frames/manifest.jsonl" \
    --regions "$REGIONS" --batch-size "$BATCH" ${THREADS:+--threads "$THREADS"} $ORT_FLAGS \
    ${DRAFT:+--jpeg-decoding draft} \
    --progress log 2> "$work/rust.log" || { rc=$?; [ $rc = 3 ] || { cat "$work/rust.log" >&2; exit $rc; }; }
  "$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["throughput"]["frames_per_s"])' "$work/out/summary.json" \
    >> "$work/rust.txt"
}
run_bound() {
  target/release/examples/ort_bound --model "$MODELS" --frames "$N" --batch-size "$BATCH" $ORT_FLAGS >> "$work/bound.jsonl"
  target/release/examples/ort_bound --model "$MODELS" --frames "$N" --batch-size "$BATCH" --lanes pipeline $ORT_FLAGS \
    >> "$work/bound-lanes.jsonl"
}
rm -f "$work/rust.txt" "$work/bound.jsonl" "$work/bound-lanes.jsonl"
for round in $(seq 1 "$ROUNDS"); do
  if [ $((round % 2)) = 1 ]; then run_rust; run_bound; else run_bound; run_rust; fi
done
# The pipeline logs the settings it ran with ("ONNX Runtime: ..., decode threads N").
rust_ort=$(grep -o 'ONNX Runtime: .*' "$work/rust.log" | head -1 | sed 's/\x1b\[[0-9;]*m//g')

python=$("$PY" bench/pseudolabel_py.py --manifest "$frames/manifest.jsonl" --ensemble "$MODELS/ensemble.toml" \
  --regions "$REGIONS" --out "$work/python-labels.jsonl" --batch-size "$BATCH" --threads "$PY_THREADS" \
  ${DRAFT:+--draft})

"$PY" - "$work/rust.txt" "$work/bound.jsonl" "$python" "$rust_ort" "$work/bound-lanes.jsonl" <<PYEOF
import json, statistics, sys
rusts = [float(l) for l in open(sys.argv[1])]
bounds = [json.loads(l) for l in open(sys.argv[2])]
python = json.loads(sys.argv[3])
laness = [json.loads(l) for l in open(sys.argv[5])]
med = statistics.median
def ratios(key, of):
    return [r / b[key] for r, b in zip(rusts, of)]
print(f"frames: $N (size factors $SCALES${DRAFT:+, draft JPEG decoding})  batch: $BATCH  cpus: $CPUS  models: $MODELS  load: $(cut -d' ' -f1-3 /proc/loadavg)")
if len(rusts) > 1:
    for i, (r, b, l) in enumerate(zip(rusts, bounds, laness)):
        print(f"  round {i + 1} ({'rust' if i % 2 == 0 else 'bound'} first): rust {r:.1f}, bound {b['frames_per_s']:.1f} "
              f"(from its start {b['frames_per_s_from_start']:.1f}), {l['lanes']} in flight {l['frames_per_s']:.1f} frames/s: "
              f"rust/bound {r / b['frames_per_s']:.3f}")
    print(f"medians of {len(rusts)} alternating rounds:")
rust = med(rusts)
bound, lanes = bounds[-1], laness[-1]
print(f"rust end-to-end   {rust:10.1f} frames/s   {sys.argv[4]}")
print(f"ort bound         {med(b['frames_per_s'] for b in bounds):10.1f} frames/s   rust/bound  = {med(ratios('frames_per_s', bounds)):.2f}  (target >= 0.9)   ONNX Runtime: {bound['ort']}")
print(f"  from its start  {med(b['frames_per_s_from_start'] for b in bounds):10.1f} frames/s   rust/bound  = {med(ratios('frames_per_s_from_start', bounds)):.2f}  (loading {med(b['load_seconds'] for b in bounds):.3f} s + first batch {med(b['warm_up_seconds'] for b in bounds):.3f} s counted, as in rust's)")
print(f"ort, {lanes['lanes']} in flight {med(l['frames_per_s'] for l in laness):8.1f} frames/s   rust/that   = {med(ratios('frames_per_s', laness)):.2f}  (as many batches at once as rust; from its start {med(ratios('frames_per_s_from_start', laness)):.2f})")
print(f"python pipeline   {python['frames_per_s']:10.1f} frames/s   rust/python = {rust / python['frames_per_s']:.2f}  (target >= 2)     onnxruntime: {python['ort']}")
PYEOF
