#!/usr/bin/env bash
# Reproduces the AnyD results end to end: generate the benchmark → region maps → train the
# planner and concat baselines and AnyD (3 seeds) until validation ADE plateaus → evaluate
# (Table 2 with GPS and with the city only, risk–coverage) → results/table2.{json,md} and the
# learning curves → export the three-seed ensemble to data/models/ → evaluate the ONNX ensemble.
#
#   training/run_all.sh                        # everything, outputs under .anyd/ (≈ 2 h on 2 cores)
#   EPOCHS=1 FRAMES=3000 training/run_all.sh   # a quick smoke run
#   SKIP_EXPORT=1 training/run_all.sh          # leave data/models/ and training/results/ alone
#   VARIANT=painted training/run_all.sh        # the generator-1.x benchmark (per-city looks)
#
# Resumable: a killed run started again skips the benchmark and finished runs, and each
# unfinished run continues from its last epoch (anyd_train.train's resume.pt).
#
# Two training queues run side by side with one thread each (the same CPU as one 2-thread run,
# better used: small convolutions do not scale across threads).
#
# The recipe (frames, epochs, patience, region dropout, rates) is anyd_train/recipe.py's, the one
# home it shares with anyd_train.train's defaults and the SSL loop; FRAMES, EPOCHS, PATIENCE and
# DROPOUT in the environment override it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export PYTHONPATH=training${PYTHONPATH:+:$PYTHONPATH}
recipe=$("$PY" -m anyd_train.recipe --shell)
eval "$recipe"
OUT=${OUT:-.anyd}
VARIANT=${VARIANT:-hidden}
BENCH=${BENCH:-$OUT/bench}
RUNS=${RUNS:-$OUT/runs}
FRAMES=${FRAMES:-$RECIPE_FRAMES}
EPOCHS=${EPOCHS:-$RECIPE_EPOCHS}
PATIENCE=${PATIENCE:-$RECIPE_PATIENCE}
DROPOUT=${DROPOUT:-$RECIPE_REGION_DROPOUT}
REGIONS=${REGIONS:-data/regions.json}
RESULTS=${RESULTS:-training/results}
# On the command line, so that each run's log and checkpoint say what it was trained with (the
# rates and the batch are the recipe's through anyd_train.train's defaults).
TRAIN_FLAGS=(--epochs "$EPOCHS" --patience "$PATIENCE" --threads 1 --cache "$OUT/cache" ${TRAIN_EXTRA:-})
log() { echo "run_all: $*" >&2; }

# 1. Benchmark (pure function of the seed and variant; skipped if already there).
if [ ! -f "$BENCH/dataset.json" ]; then
  log "generating $FRAMES frames ($VARIANT variant) into $BENCH"
  bench_abs=$(realpath -m "$BENCH")
  (cd training && "../$PY" -m anyd_bench.generate --out "$bench_abs" --frames "$FRAMES" --seed 0 \
    --videos-per-city 0 --variant "$VARIANT" --overwrite)
fi

# 2. The region map: K-means neighbourhoods with the city-level ids (the committed default map).
if [ ! -f "$REGIONS" ]; then
  log "$REGIONS missing: build it with 'cargo run -q -p anyd -- regions build --out $REGIONS'"
  exit 1
fi

# 3. Training. Region dropout (the city-level id on a fraction of frames) for the region-aware
# models, whose neighbourhood embeddings are their city's plus their own (train.py's default
# --city-tie nested); the planner ignores the region (--region-dropout 0: its record says so).
# TRAIN_EXTRA="--geo-residual image --no-geo-shift --city-tie none --embedding-lr-scale 0.1"
# DROPOUT=0.15 EPOCHS=16 PATIENCE=4 gives the anyd ≤ 0.3 recipe.
train() { # name model seed [flags]
  local name=$1 model=$2 seed=$3
  shift 3
  if [ -f "$RUNS/$name/model.pt" ]; then log "$name exists, skipped"; return; fi
  log "training $name"
  "$PY" -m anyd_train.train --data "$BENCH" --regions "$REGIONS" --model "$model" --seed "$seed" --out "$RUNS/$name" \
    "${TRAIN_FLAGS[@]}" "$@" 2> >(tee -a "$RUNS/$name.log" >&2)
}
mkdir -p "$RUNS"
( train anyd-s0 anyd 0 --region-dropout "$DROPOUT"; train anyd-s1 anyd 1 --region-dropout "$DROPOUT" ) &
qa=$!
( train anyd-s2 anyd 2 --region-dropout "$DROPOUT"; train planner-s0 planner 0 --region-dropout 0; train concat-s0 concat 0 --region-dropout "$DROPOUT" ) &
qb=$!
wait $qa
wait $qb

# 4. Evaluation of the checkpoints on the test split: with GPS (each frame's neighbourhood) and
# with the city only (every frame on its city-level id, as a frame without GPS).
runs=(--run "planner=$RUNS/planner-s0" --run "concat=$RUNS/concat-s0" --run "anyd-s0=$RUNS/anyd-s0"
      --run "anyd-s1=$RUNS/anyd-s1" --run "anyd-s2=$RUNS/anyd-s2")
for source in gps city; do
  "$PY" -m anyd_train.evaluate --data "$BENCH" --split test --cache "$OUT/cache" --region-source "$source" "${runs[@]}" \
    --ensemble "$RUNS/anyd-s0,$RUNS/anyd-s1,$RUNS/anyd-s2" --json "$OUT/eval-test-$source.json" | tee "$OUT/eval-test-$source.txt"
done

# 5. Results (table2.json/.md, learning curves), the exported ensemble and its evaluation.
if [ -z "${SKIP_EXPORT:-}" ]; then
  "$PY" -m anyd_train.report --bench "$BENCH" --runs "$RUNS" --eval "$OUT/eval-test-gps.json" \
    --eval-city "$OUT/eval-test-city.json" --epoch-cap "$EPOCHS" --out "$RESULTS"
  "$PY" -m anyd_train.export --ckpt "$RUNS/anyd-s0" --ckpt "$RUNS/anyd-s1" --ckpt "$RUNS/anyd-s2" \
    --regions "$REGIONS" --out-dir data/models
  "$PY" -m anyd_train.evaluate --data "$BENCH" --split test --cache "$OUT/cache" \
    --ensemble data/models/ensemble.toml --regions "$REGIONS" --json "$OUT/eval-onnx.json" | tee "$OUT/eval-onnx.txt"
fi
