#!/usr/bin/env bash
# Reproduces the AnyD results end to end: generate the benchmark → train the planner, concat and
# AnyD, each over the recipe's 3 seeds, until validation ADE stops improving or is flat → evaluate
# (Table 2 with GPS and with the city only, risk–coverage) → export the three AnyD seeds as the
# ONNX ensemble in data/models/ and evaluate it → results/table2.{json,md} and the learning curves.
#
#   training/run_all.sh                        # everything, outputs under .anyd/
#   EPOCHS=1 FRAMES=3000 training/run_all.sh   # a quick smoke run
#   SKIP_EXPORT=1 training/run_all.sh          # leave data/models/ and training/results/ alone
#   VARIANT=painted training/run_all.sh        # the generator-1.x benchmark (per-city looks)
#   training/run_all.sh --small --out /tmp/t2  # the test suite's size (flags go to anyd_train.table2)
#
# The pipeline is python -m anyd_train.table2 (its --help): hash-stamped resumable steps, the SSL
# loop's (anyd_train.steps). A killed run started again skips every finished step and each
# unfinished run continues from its last epoch; a changed recipe (anyd_train/recipe.py, the one
# home of every number of the recipe) re-runs the runs it changes and what depends on them.
# Two runs train side by side with one thread each: one 2-thread process doing both runs' steps
# took 2.7-3.5x as long on the loaded machine (anyd_train.speed_ab --what layout).
#
# The knobs below override the recipe (FRAMES, EPOCHS, PATIENCE, DROPOUT) or say where things go.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export PYTHONPATH=training${PYTHONPATH:+:$PYTHONPATH}
shown=()  # the knobs set, for the command the numbers are recorded under
for knob in FRAMES EPOCHS PATIENCE DROPOUT BENCH RUNS REGIONS RESULTS VARIANT OUT SKIP_EXPORT TRAIN_EXTRA; do
  if [ -n "${!knob:-}" ]; then shown+=("$knob=$(printf '%q' "${!knob}")"); fi
done
args=(--out "${OUT:-.anyd}" --variant "${VARIANT:-hidden}")
[ -n "${FRAMES:-}" ] && args+=(--frames "$FRAMES")
[ -n "${EPOCHS:-}" ] && args+=(--epochs "$EPOCHS")
[ -n "${PATIENCE:-}" ] && args+=(--patience "$PATIENCE")
[ -n "${DROPOUT:-}" ] && args+=(--region-dropout "$DROPOUT")
[ -n "${BENCH:-}" ] && args+=(--bench "$BENCH")
[ -n "${RUNS:-}" ] && args+=(--runs "$RUNS")
[ -n "${REGIONS:-}" ] && args+=(--regions "$REGIONS")
[ -n "${RESULTS:-}" ] && args+=(--results "$RESULTS")
[ -n "${SKIP_EXPORT:-}" ] && args+=(--no-export)
[ -n "${TRAIN_EXTRA:-}" ] && args+=("--train-extra=$TRAIN_EXTRA")
command="${shown[*]:+${shown[*]} }training/run_all.sh${*:+ $*}"
exec "$PY" -m anyd_train.table2 "${args[@]}" --command "$command" "$@"
