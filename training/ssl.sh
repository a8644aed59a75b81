#!/usr/bin/env bash
# The semi-supervised loop end to end (python -m anyd_train.ssl; see its --help and the training
# README): builds the anyd binary it drives, then runs or resumes the loop.
#
#   training/ssl.sh                                  # default size, outputs under .anyd/ssl
#   training/ssl.sh --results training/results       # ... and the committed report
#   training/ssl.sh --small --out /tmp/ssl-small     # the test suite's size
#   training/ssl.sh --conditions fleet-web --results training/results   # the paper's setting (issue 22)
#   training/ssl.sh --results training/results/ssl-same                 # the same-distribution setting
set -euo pipefail
cd "$(dirname "$0")/.."
eval "$(bash scripts/setup.sh --env)"
cargo build --release --locked -q -p anyd
export PYTHONPATH=training${PYTHONPATH:+:$PYTHONPATH}
exec "$ANYD_PYTHON" -m anyd_train.ssl --anyd target/release/anyd "$@"
