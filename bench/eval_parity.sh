#!/usr/bin/env bash
# `anyd pseudolabel eval` against the training code's Python evaluation on the same frames (issue 4:
# "on the benchmark's unlabelled pool this must reproduce the Python evaluation within 1e-3 m").
#
#   bench/eval_parity.sh [MANIFEST=.anyd/bench/pool/manifest.jsonl] [TRUTH=.anyd/bench/pool_truth.jsonl]
#   bench/eval_parity.sh data/frames/manifest.jsonl data/frames/truth.jsonl     # the committed sample
#
# Two independent implementations, each end to end:
#   rust    `anyd pseudolabel run --keep 1.0` (every label kept; the image crate's JPEG decoder,
#           fast_image_resize bilinear, ort) then `anyd pseudolabel eval --labels TRUTH --json`
#   python  `python -m anyd_train.evaluate --manifest --truth --ensemble ensemble.toml`: PIL decode and
#           resize exactly as for training (anyd_train.data), onnxruntime, anyd_train.metrics
# compared by bench/eval_parity_compare.py on the training code's definitions (commanded branch,
# per city, balanced over cities, frame mean, risk–coverage rows), in three stages that separate
# where a difference comes from:
#   pixels  both read PNGs already resized to the model input by PIL: same pixels, so only ONNX
#           Runtime and the metric definitions can differ (must agree within TOL_SAME, default 1e-4)
#   resize  both read full-size PNGs decoded by PIL: same decoded pixels, each side's own resize
#   jpeg    both read the original JPEGs: each side's own decoder and resize (the issue's claim,
#           TOL, default 1e-3)
#   rust-pixels  python reads the exact pixels the jpeg stage's Rust run fed its models (dumped by
#           `--example preprocess_dump`), compared with that Rust run (TOL_SAME): when this agrees
#           and jpeg does not, the whole jpeg difference is preprocessing (decoder + resize)
# Exit status 1 when any stage exceeds its tolerance (every stage is still run and printed).
# Env: MODELS (default data/models), REGIONS (default data/regions.json), TOL, TOL_SAME, ANYD_BIN
#      and PREPROCESS_DUMP (built binaries instead of building them in target/release), THREADS.
set -euo pipefail
cd "$(dirname "$0")/.."
MANIFEST=${1:-.anyd/bench/pool/manifest.jsonl}
TRUTH=${2:-.anyd/bench/pool_truth.jsonl}
MODELS=${MODELS:-data/models}
REGIONS=${REGIONS:-data/regions.json}
TOL=${TOL:-1e-3}
TOL_SAME=${TOL_SAME:-1e-4}
eval "$(scripts/setup.sh --env)"
PY=${ANYD_PYTHON:-.venv/bin/python}
if [ ! -f "$MANIFEST" ] || [ ! -f "$TRUTH" ]; then
  echo "eval_parity: $MANIFEST or $TRUTH missing; the benchmark pool is made by" >&2
  echo "  (cd training && ../.venv/bin/python -m anyd_bench.generate --out ../.anyd/bench --frames 30000 --seed 0 --videos-per-city 0)" >&2
  exit 2
fi
if [ -n "${ANYD_BIN:-}" ]; then
  bin=$ANYD_BIN
else
  echo "eval_parity: building (release)" >&2
  cargo build --release -q -p anyd >&2
  bin=target/release/anyd
fi
if [ -n "${PREPROCESS_DUMP:-}" ]; then
  dump=$PREPROCESS_DUMP
else
  cargo build --release -q -p anyd-pseudolabel --example preprocess_dump >&2
  dump=target/release/examples/preprocess_dump
fi
name=$(basename "$(dirname "$MANIFEST")")
work=.anyd/eval-parity/$name
rm -rf "$work"
mkdir -p "$work"
size=$("$PY" -c 'import json,sys,onnx,tomllib,pathlib
t=pathlib.Path(sys.argv[1])/"ensemble.toml"; m=tomllib.loads(t.read_text())["members"][0]
meta={p.key:p.value for p in onnx.load(str(t.parent/m)).metadata_props}
h,w=json.loads(meta["anyd.input_size"]); print(f"{h}x{w}")' "$MODELS")

echo "eval_parity: PNG copies of $MANIFEST (model size $size, and full size)" >&2
"$PY" bench/eval_parity_pixels.py "$MANIFEST" "$work/pixels-frames" "$size"
"$PY" bench/eval_parity_pixels.py "$MANIFEST" "$work/resize-frames"

status=0
stage() {  # stage NAME MANIFEST TOLERANCE
  local st=$1 man=$2 tol=$3
  echo "eval_parity: stage $st: rust" >&2
  "$bin" pseudolabel run --out "$work/$st-run" --model "$MODELS" --regions "$REGIONS" --manifest "$man" \
    --keep 1.0 ${THREADS:+--threads "$THREADS"} --progress quiet 2> "$work/$st-run.log" \
    || { rc=$?; [ $rc = 3 ] || { cat "$work/$st-run.log" >&2; exit $rc; }; }
  "$bin" pseudolabel eval --labels "$TRUTH" --json "$work/$st-run" > "$work/$st-rust.json"
  echo "eval_parity: stage $st: python" >&2
  PYTHONPATH=training${PYTHONPATH:+:$PYTHONPATH} "$PY" -m anyd_train.evaluate --manifest "$man" --truth "$TRUTH" \
    --ensemble "$MODELS/ensemble.toml" --regions "$REGIONS" --cache "" --json "$work/$st-python.json" > /dev/null
  echo "== stage $st ($man; tolerance $tol)"
  "$PY" bench/eval_parity_compare.py "$work/$st-rust.json" "$work/$st-python.json" "$tol" "$st: " \
    | tee "$work/$st-compare.txt" || status=1
  echo
}
stage pixels "$work/pixels-frames/manifest.jsonl" "$TOL_SAME"
stage resize "$work/resize-frames/manifest.jsonl" "$TOL"
stage jpeg "$MANIFEST" "$TOL"

echo "eval_parity: stage rust-pixels: python on the Rust pipeline's own model inputs" >&2
"$dump" "$MANIFEST" "$work/rust-pixels-frames" "$size"
PYTHONPATH=training${PYTHONPATH:+:$PYTHONPATH} "$PY" -m anyd_train.evaluate --manifest "$work/rust-pixels-frames/manifest.jsonl" \
  --truth "$TRUTH" --ensemble "$MODELS/ensemble.toml" --regions "$REGIONS" --cache "" --json "$work/rust-pixels-python.json" > /dev/null
echo "== stage rust-pixels (the jpeg stage's Rust run vs Python on its pixels; tolerance $TOL_SAME)"
"$PY" bench/eval_parity_compare.py "$work/jpeg-rust.json" "$work/rust-pixels-python.json" "$TOL_SAME" "rust-pixels: " \
  | tee "$work/rust-pixels-compare.txt" || status=1
echo
echo "summary ($name, $(grep -c . "$MANIFEST") frames, models $MODELS):"
tail -qn1 "$work"/pixels-compare.txt "$work"/resize-compare.txt "$work"/jpeg-compare.txt "$work"/rust-pixels-compare.txt
exit $status
