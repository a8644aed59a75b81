#!/usr/bin/env bash
# Benchmark of `anyd serve` on loopback with wrk, every peer measured in the same run:
#  1. GET /v1/region vs a bare axum route returning a constant (hidden --bench-constant-route),
#     64 connections: requests/s, p50/p99 latency, errors, ratio (target >= 0.8), and the
#     server's CPU time per request of each route (less load-sensitive than requests/s).
#  2. POST /v1/waypoints (one JPEG per request) at 1, 8 and 32 clients: frames/s and p99, against
#     `anyd pseudolabel run` on the same models and the same JPEG (batch throughput; target >= 0.7).
#  3. Soak: 256 connections on /v1/region + 32 on /v1/waypoints for $SOAK_S s (default 60):
#     errors, and the server's RSS at start and end.
# Uses data/regions.json + data/models/ (the defaults of `anyd serve`) when both exist, else the
# pseudo-labeller's tiny fixture ensemble. Needs wrk (apt-get install -y wrk).
# wrk shares the server's cores, so requests/s move with whatever else runs: on a shared machine,
# bench/serve_callgrind.sh counts instructions per request of the same two routes instead.
# Env: SECONDS_EACH (default 10), ROUNDS (3), SOAK_S (60), PORT (18080), OUT (target/bench-serve),
# PARTS (default "region waypoints soak": which of 1, 2, 3 to run).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
each=${SECONDS_EACH:-10}
soak=${SOAK_S:-60}
port=${PORT:-18080}
out=${OUT:-$root/target/bench-serve}
python=${ANYD_PYTHON:-$root/.venv/bin/python}
command -v wrk >/dev/null || { echo "serve.sh: wrk not found: apt-get install -y wrk" >&2; exit 2; }
rm -rf "$out"; mkdir -p "$out"

cargo build --release -p anyd --bin anyd >&2
anyd="${CARGO_TARGET_DIR:-$root/target}/release/anyd"

if [ -f data/regions.json ] && [ -f data/models/ensemble.toml ]; then
  map=data/regions.json; models=data/models
else
  echo "serve.sh: no data/regions.json + data/models/ensemble.toml: using the fixture ensemble" >&2
  "$python" bench/serve_fixture_map.py pseudolabel/tests/fixtures/regions.json "$out/regions.json"
  map=$out/regions.json; models=pseudolabel/tests/fixtures/models
fi

# One frame: a sample JPEG when there is one, at the centroid of the first region of the first city.
jpeg=$(ls data/frames/*/*.jpg 2>/dev/null | head -n1 || true)
if [ -z "$jpeg" ]; then
  jpeg=$out/frame.jpg
  "$python" -c "from PIL import Image; import numpy as np; Image.fromarray((np.random.default_rng(0).random((240, 320, 3)) * 255).astype('uint8')).save('$jpeg', quality=90)"
fi
read -r city lat lon < <("$python" -c "
import json; m = json.load(open('$map')); c = m['cities'][0]; r = c['regions'][0]
print(c['code'], r['centroid']['lat'], r['centroid']['lon'])")
"$python" -c "
import base64, json
print(json.dumps({'image': base64.b64encode(open('$jpeg','rb').read()).decode(), 'speed': 6.0, 'command': 'forward', 'lat': $lat, 'lon': $lon}))" > "$out/frame.json"

"$anyd" serve --listen "127.0.0.1:$port" --map "$map" --models "$models" --bench-constant-route \
  --queue 4096 >"$out/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
base=http://127.0.0.1:$port
for _ in $(seq 1 100); do curl -sf "$base/healthz" >/dev/null && break; sleep 0.1; done
curl -sf "$base/readyz" >"$out/readyz.json" || { echo "serve.sh: server not ready:" >&2; cat "$out/readyz.json" >&2; exit 1; }
curl -sf "$base/v1/region?lat=$lat&lon=$lon" >/dev/null

# Alternate the two, ROUNDS times: a shared machine's load changes over seconds, and alternating
# exposes both to the same conditions. The report takes the median round of each.
parts=" ${PARTS:-region waypoints soak} "
rounds=${ROUNDS:-3}
if [[ $parts == *" region "* ]]; then
echo "== wrk: constant and /v1/region alternately, ${rounds} x ${each} s each, 64 connections" >&2
# Also the server's CPU time (user + system, /proc) per request of each run: it moves far less
# with the machine's load than requests/s do.
ticks() { awk '{print $14 + $15}' "/proc/$server/stat"; }
getconf CLK_TCK >"$out/clk_tck"
for r in $(seq 1 "$rounds"); do
  t0=$(ticks)
  wrk -t2 -c64 -d"${each}s" --latency "$base/bench/constant" >"$out/constant-$r.wrk"
  t1=$(ticks)
  wrk -t2 -c64 -d"${each}s" --latency "$base/v1/region?lat=$lat&lon=$lon" >"$out/region-$r.wrk"
  t2=$(ticks)
  echo $((t1 - t0)) >"$out/constant-$r.cpu"
  echo $((t2 - t1)) >"$out/region-$r.cpu"
done
fi

if [[ $parts == *" waypoints "* ]]; then

echo "== wrk: /v1/waypoints at 1, 8, 32 clients" >&2
for c in 1 8 32; do
  ANYD_BENCH_BODY=$out/frame.json wrk -t1 -c$c -d"${each}s" --latency -s bench/serve_waypoints.lua "$base/v1/waypoints" >"$out/waypoints-$c.wrk"
done

echo "== peer: anyd pseudolabel run on the same models and JPEG" >&2
n=2000
mkdir -p "$out/frames/$city"
for i in $(seq -f "%06g" 1 $n); do ln -sf "$(realpath "$jpeg")" "$out/frames/$city/$city-$i.jpg"; done
"$anyd" pseudolabel run --out "$out/labels" --model "$models" --frames-dir "$out/frames" --regions "$map" \
  >"$out/peer.log" 2>&1 || { echo "serve.sh: peer run failed:" >&2; tail -5 "$out/peer.log" >&2; }
grep -oE '[0-9.]+ frames/s' "$out/peer.log" | tail -n1 | cut -d' ' -f1 >"$out/peer.txt" || rm -f "$out/peer.txt"
[ -s "$out/peer.txt" ] || rm -f "$out/peer.txt"
fi

if [[ $parts == *" soak "* ]]; then

echo "== soak: ${soak} s, 256 connections on /v1/region + 32 on /v1/waypoints" >&2
rss() { awk '/VmRSS/ {print $2}' "/proc/$server/status"; }
rss_start=$(rss)
wrk -t1 -c256 -d"${soak}s" --latency "$base/v1/region?lat=$lat&lon=$lon" >"$out/soak-region.wrk" &
w1=$!
ANYD_BENCH_BODY=$out/frame.json wrk -t1 -c32 -d"${soak}s" --latency -s bench/serve_waypoints.lua "$base/v1/waypoints" >"$out/soak-waypoints.wrk"
wait $w1
rss_end=$(rss)
echo "$rss_start $rss_end $soak" >"$out/rss.txt"
fi
kill -0 $server || { echo "serve.sh: the server died" >&2; exit 1; }

"$python" bench/serve_report.py "$out"
