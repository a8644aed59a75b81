#!/usr/bin/env bash
# What `--jpeg-decoding draft` costs in accuracy: the same frames labelled with exact and with draft
# JPEG decoding, each scored against held-back truth by `anyd pseudolabel eval`, and the waypoint
# difference per label.
#
#   bench/pseudolabel_draft.sh [N=5000]
# Frames: bench/pseudolabel_frames.py copies of data/frames at SCALES (default "1,2,4,0.75": 160x96,
# 320x192, 640x384, 120x72), each copy with its source frame's truth from data/frames/truth.jsonl.
# Env: MODELS (default data/models), REGIONS (default data/regions.json), FILTER (default --keep 0.5).
set -euo pipefail
cd "$(dirname "$0")/.."
N=${1:-5000}
SCALES=${SCALES:-1,2,4,0.75}
MODELS=${MODELS:-data/models}
REGIONS=${REGIONS:-data/regions.json}
FILTER=${FILTER:---keep 0.5}
eval "$(scripts/setup.sh --env)"
PY=${ANYD_PYTHON:-.venv/bin/python}
work=.anyd/bench-pseudolabel
frames="$work/frames-$N-x${SCALES//,/_}"
if [ ! -f "$frames/truth.jsonl" ]; then
  rm -rf "$frames" "$frames.tmp"
  SCALES=$SCALES "$PY" bench/pseudolabel_frames.py data/frames "$frames.tmp" "$N"
  mv "$frames.tmp" "$frames"
fi
cargo build --release -q -p anyd >&2
bin=target/release/anyd
for mode in exact draft; do
  rm -rf "$work/draft-$mode"
  # shellcheck disable=SC2086
  "$bin" pseudolabel run --out "$work/draft-$mode" --model "$MODELS" --regions "$REGIONS" \
    --manifest "$frames/manifest.jsonl" --jpeg-decoding "$mode" $FILTER --progress quiet \
    2> "$work/draft-$mode.log" || { rc=$?; [ $rc = 3 ] || { cat "$work/draft-$mode.log" >&2; exit $rc; }; }
  "$bin" pseudolabel eval --labels "$frames/truth.jsonl" --json "$work/draft-$mode" > "$work/draft-$mode.eval.json"
done
"$PY" - "$work" "$N" "$SCALES" <<'PYEOF'
import json, sys
import numpy as np
work, n, scales = sys.argv[1:4]
def labels(mode):
    out = {}
    for f in ("labels.jsonl", "rejected.jsonl"):
        for line in open(f"{work}/draft-{mode}/{f}"):
            r = json.loads(line)
            out[(r["id"], r["command"])] = np.array(r["waypoints"])
    return out
ev = {m: json.load(open(f"{work}/draft-{m}.eval.json")) for m in ("exact", "draft")}
print(f"frames: {n} (size factors {scales})")
for m in ("exact", "draft"):
    e = ev[m]
    print(f"{m:6s} kept labels ADE {e['overall']['ade']:.4f} m   all labels ADE {e['all_labels']['ade']:.4f} m   "
          f"commanded branch, all frames: balanced ADE {e['commanded']['ade']:.4f} m")
a, b = labels("exact"), labels("draft")
d = np.array([np.abs(a[k] - b[k]).max() for k in a])
print(f"per label, largest waypoint coordinate change: median {np.median(d):.3f} m, mean {d.mean():.3f} m, max {d.max():.2f} m ({len(d)} labels)")
PYEOF
