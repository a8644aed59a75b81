#!/usr/bin/env bash
# Reproduces the AnyD results end to end: generate the benchmark → region maps → train the
# baselines, AnyD (3 seeds) and AnyD on city-level regions → evaluate (Table 2, risk–coverage)
# → export the three-seed ensemble to data/models/ → evaluate the exported ONNX ensemble.
#
#   training/run_all.sh                 # everything, outputs under .anyd/
#   EPOCHS=1 FRAMES=3000 training/run_all.sh   # a quick smoke run
#   SKIP_EXPORT=1 training/run_all.sh   # leave data/models/ alone
#
# Two training queues run side by side with one thread each (the same CPU as one 2-thread run,
# better used: small convolutions do not scale across threads).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export PYTHONPATH=training${PYTHONPATH:+:$PYTHONPATH}
OUT=${OUT:-.anyd}
BENCH=${BENCH:-$OUT/bench}
RUNS=${RUNS:-$OUT/runs}
FRAMES=${FRAMES:-30000}
EPOCHS=${EPOCHS:-3}
REGIONS=${REGIONS:-data/regions.json}
CITY_REGIONS=$OUT/regions-city.json
TRAIN_FLAGS=(--epochs "$EPOCHS" --threads 1 --cache "$OUT/cache" ${TRAIN_EXTRA:-})
log() { echo "run_all: $*" >&2; }

# 1. Benchmark (pure function of the seed; skipped if already there).
if [ ! -f "$BENCH/dataset.json" ]; then
  log "generating $FRAMES frames into $BENCH"
  bench_abs=$(realpath -m "$BENCH")
  (cd training && "../$PY" -m anyd_bench.generate --out "$bench_abs" --frames "$FRAMES" --seed 0 --videos-per-city 0)
fi

# 2. Region maps: K-means neighbourhoods (the committed default map) and city level (K=1).
if [ ! -f "$REGIONS" ]; then
  log "$REGIONS missing: build it with 'cargo run -q -p anyd -- regions build --out $REGIONS'"
  exit 1
fi
if ! cargo run -q -p anyd -- regions build --k 1 --out "$CITY_REGIONS" 2>/dev/null; then
  log "anyd regions build unavailable: city-level map derived from $REGIONS in Python"
  "$PY" -m anyd_train.regions city-level --from "$REGIONS" --out "$CITY_REGIONS"
fi

# 3. Training.
train() { # name model regions seed
  if [ -f "$RUNS/$1/model.pt" ]; then log "$1 exists, skipped"; return; fi
  log "training $1"
  "$PY" -m anyd_train.train --data "$BENCH" --regions "$3" --model "$2" --seed "$4" --out "$RUNS/$1" "${TRAIN_FLAGS[@]}" \
    2> >(tee "$RUNS/$1.log" >&2)
}
mkdir -p "$RUNS"
( train anyd-s0 anyd "$REGIONS" 0; train anyd-s1 anyd "$REGIONS" 1; train planner-s0 planner "$REGIONS" 0 ) &
qa=$!
( train anyd-s2 anyd "$REGIONS" 2; train anyd-city-s0 anyd "$CITY_REGIONS" 0; train concat-s0 concat "$REGIONS" 0 ) &
qb=$!
wait $qa
wait $qb

# 4. Evaluation of the checkpoints on the test split.
"$PY" -m anyd_train.evaluate --data "$BENCH" --split test --cache "$OUT/cache" \
  --run "planner=$RUNS/planner-s0" --run "concat=$RUNS/concat-s0" --run "anyd=$RUNS/anyd-s0" \
  --run "anyd-city=$RUNS/anyd-city-s0" \
  --ensemble "$RUNS/anyd-s0,$RUNS/anyd-s1,$RUNS/anyd-s2" --json "$OUT/eval-test.json" | tee "$OUT/eval-test.txt"

# 5. Export the ensemble (each model checked against onnxruntime) and evaluate the ONNX files.
if [ -z "${SKIP_EXPORT:-}" ]; then
  "$PY" -m anyd_train.export --ckpt "$RUNS/anyd-s0" --ckpt "$RUNS/anyd-s1" --ckpt "$RUNS/anyd-s2" \
    --regions "$REGIONS" --out-dir data/models
  "$PY" -m anyd_train.evaluate --data "$BENCH" --split test --cache "$OUT/cache" \
    --ensemble data/models/ensemble.toml --regions "$REGIONS" --json "$OUT/eval-onnx.json" | tee "$OUT/eval-onnx.txt"
fi
