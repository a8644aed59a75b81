#!/usr/bin/env bash
# Hostile clients against a real `anyd serve` on the embedded data (issue 11): concurrent
# oversized JSON bodies on both batch routes, then 1,000 slowloris connections while an ordinary
# client keeps asking for /healthz. Prints what the clients saw and the server's peak RSS.
#
#   bench/hostile.sh                 # 4 + 4 bodies of 20 MB, 1,000 slow connections
#   BODIES=8 BODY_MB=30 SLOW=2000 bench/hostile.sh
#
# Env: ANYD_BIN (a built binary instead of building target/release/anyd), HEADER_TIMEOUT
# (the server's --header-read-timeout-s for the run, default 2).
set -euo pipefail
cd "$(dirname "$0")/.."
eval "$(scripts/setup.sh --env)"
PY=${ANYD_PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
BIN=${ANYD_BIN:-target/release/anyd}
if [ -z "${ANYD_BIN:-}" ]; then
  cargo build --release -q -p anyd
fi
HEADER_TIMEOUT=${HEADER_TIMEOUT:-2}
SLOW=${SLOW:-1000}
# Each slow connection is a descriptor on both sides.
ulimit -n "$(( SLOW * 2 + 256 ))" 2>/dev/null || ulimit -n "$(ulimit -Hn)"
LOG=$(mktemp)
trap 'kill "$SERVER" 2>/dev/null || true; rm -f "$LOG"' EXIT
"$BIN" serve --listen 127.0.0.1:0 --log-format json --header-read-timeout-s "$HEADER_TIMEOUT" \
  --max-connections "$(( SLOW + 64 ))" 2>"$LOG" &
SERVER=$!
for _ in $(seq 600); do
  ADDR=$(grep -m1 '"anyd serving"' "$LOG" | grep -o '"addr":"[^"]*"' | cut -d'"' -f4 || true)
  [ -n "$ADDR" ] && break
  kill -0 "$SERVER" 2>/dev/null || { cat "$LOG" >&2; exit 1; }
  sleep 0.1
done
[ -n "$ADDR" ] || { echo "hostile: the server never logged its address" >&2; cat "$LOG" >&2; exit 1; }
echo "anyd serve at $ADDR (pid $SERVER), $(nproc) cores"
"$PY" bench/hostile.py --base "http://$ADDR" --pid "$SERVER" --bodies "${BODIES:-4}" \
  --body-mb "${BODY_MB:-20}" --slow "$SLOW" --header-timeout "$HEADER_TIMEOUT"
kill -0 "$SERVER" 2>/dev/null && echo "server still up after the attacks" || { echo "the server died" >&2; exit 1; }
