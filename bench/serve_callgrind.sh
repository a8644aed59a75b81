#!/usr/bin/env bash
# Instructions per request of `anyd serve`, counted by valgrind's callgrind: GET /v1/region vs the
# bare axum route /bench/constant, on the same server. Instruction counts do not depend on what
# else runs on the machine, so this is the benchmark for a shared or noisy machine (wrk's
# requests/s, bench/serve.sh, is the real target, and it is only meaningful on a quiet one).
#  - Starts the release binary under callgrind on data/regions.json (no models: /v1/region does
#    not need them), zeroes the counters after start-up, sends N requests of one route with wrk,
#    dumps, and divides the server's instructions by the requests wrk completed.
#  - Prints Ir/request for each route, their ratio, and the inclusive Ir/request of the parts of
#    the region request (middleware, handler, query, lookup, answer) when callgrind_annotate can
#    name them.
# Needs valgrind and wrk. Env: SECONDS_EACH (default 8), PORT (18090), OUT (target/bench-serve-cg),
# ANYD (binary; default: a fresh release build).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
each=${SECONDS_EACH:-8}
port=${PORT:-18090}
out=${OUT:-$root/target/bench-serve-cg}
command -v valgrind >/dev/null || { echo "serve_callgrind.sh: valgrind not found: apt-get install -y valgrind" >&2; exit 2; }
command -v wrk >/dev/null || { echo "serve_callgrind.sh: wrk not found: apt-get install -y wrk" >&2; exit 2; }
rm -rf "$out"; mkdir -p "$out"
if [ -z "${ANYD:-}" ]; then
  cargo build --release -p anyd --bin anyd >&2
  ANYD="${CARGO_TARGET_DIR:-$root/target}/release/anyd"
fi
read -r lat lon < <(python3 -c "
import json; r = json.load(open('data/regions.json'))['cities'][0]['regions'][0]
print(r['centroid']['lat'], r['centroid']['lon'])")

valgrind --tool=callgrind --callgrind-out-file="$out/cg.out" "$ANYD" serve --listen "127.0.0.1:$port" \
  --map data/regions.json --models "$out/no-models" --bench-constant-route >"$out/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
base=http://127.0.0.1:$port
for _ in $(seq 1 600); do curl -sf "$base/healthz" >/dev/null && break; sleep 0.2; done
curl -sf "$base/v1/region?lat=$lat&lon=$lon" >/dev/null

count() { # name url: Ir per request of the server while wrk sends `url`
  local name=$1 url=$2
  callgrind_control -z "$server" >/dev/null 2>&1
  wrk -t1 -c8 -d"${each}s" "$url" >"$out/$name.wrk"
  callgrind_control -d "$name" "$server" >/dev/null 2>&1
  sleep 1
  local n dump
  n=$(grep -oE '^ +[0-9]+ requests in' "$out/$name.wrk" | grep -oE '[0-9]+')
  dump=$(ls -t "$out"/cg.out.* | head -n1)
  mv "$dump" "$out/$name.cg"
  echo "$n" >"$out/$name.n"
}
count constant "$base/bench/constant"
count region "$base/v1/region?lat=$lat&lon=$lon"

python3 - "$out" <<'PY'
import re, subprocess, sys
d = sys.argv[1]
def per_request(name):
    n = int(open(f"{d}/{name}.n").read())
    text = subprocess.run(["callgrind_annotate", "--inclusive=yes", "--threshold=100", f"{d}/{name}.cg"],
                          capture_output=True, text=True).stdout
    total = int(re.search(r"([\d,]+) \S*\s*PROGRAM TOTALS", text).group(1).replace(",", ""))
    return n, total, text
nc, tc, _ = per_request("constant")
nr, tr, text = per_request("region")
c, r = tc / nc, tr / nr
print(f"== instructions per request (callgrind, {nc} + {nr} requests, wrk -c8)")
print(f"  GET /bench/constant (bare axum route)  {c:9.0f} Ir/request")
print(f"  GET /v1/region                         {r:9.0f} Ir/request")
print(f"  ratio constant / region: {c / r:.3f}  (region costs {r - c:.0f} Ir more per request)")
# Inclusive cost of the region request's parts, where the symbols are there to name them.
parts = [
    # The request middleware: the from_fn layer before this change, the Observe service after.
    ("middleware and everything inside it", r"server/mod\.rs:<axum::middleware::from_fn::FromFn|Observe<S> as tower_service::Service"),
    ("handler regions::region (through the router)", r"server/regions\.rs:<F as axum::handler::Handler"),
    ("regions::region_now (answered at once)", r"anyd::server::regions::region_now\b"),
    ("query parse (PointQuery::parse)", r"PointQuery::parse"),
    ("lookup", r"anyd::server::regions::look\b"),
    ("answer JSON (point_answer_json)", r"point_answer_json"),
    ("allocator (malloc)", r"malloc\.c:malloc "),
    ("allocator (free)", r"malloc\.c:free "),
]
for label, pattern in parts:
    best = 0
    for line in text.splitlines():
        m = re.match(r"\s*([\d,]+) \(", line)
        if m and re.search(pattern, line):
            best = max(best, int(m.group(1).replace(",", "")))
    if best:
        print(f"    {label:42s} {best / nr:8.0f} Ir/request (inclusive)")
PY
