#!/usr/bin/env bash
# Pseudo-labelling video at the speed of the decoder: `anyd pseudolabel run` over a videos manifest
# against ffmpeg alone producing the same frames, side by side in one run, on H.264 clips this
# script makes (720p and 1080p at 25 fps, 150 s of video in all, in clips of 20–60 s as dash-cams
# split them; real dash-cam clips are not redistributable). Contenders, each run REPEAT times in turn, median wall time:
#   anyd     `anyd pseudolabel run` (release): probe + decode + sample + resize + ensemble + write
#   full     ffmpeg with anyd's own arguments: the same `select` of the 2 frames/s, bit-exact
#            swscale to full-size rgb24 PPM, into a pipe (the pixels anyd reads before its resize)
#   scaled   ffmpeg -threads 2 -vf fps=2,scale=80:48 -f null (ffmpeg scaling to the model's size)
# Prints each time and the ratios full/anyd (target >= 0.8) and scaled/anyd, and checks that
# anyd labelled exactly the frames the full ffmpeg run produced.
#
#   bench/pseudolabel_video.sh [REPEAT=3]
#   CASE=short bench/pseudolabel_video.sh   # 30 clips of 8–50 s at 720p, as a pool of dash-cam files
#                                           # is: the fixed cost per clip counts (issue 24)
# Env: CASE (long, the default: the four clips below; short), MODELS (default data/models), REGIONS (default data/regions.json),
#      ANYD (binary; default: target/release/anyd, built here).
set -euo pipefail
cd "$(dirname "$0")/.."
REPEAT=${1:-3}
eval "$(scripts/setup.sh --env)"
PY=${ANYD_PYTHON:-.venv/bin/python}
MODELS=${MODELS:-data/models}
REGIONS=${REGIONS:-data/regions.json}
FFMPEG=${ANYD_FFMPEG:-ffmpeg}
CASE=${CASE:-long}
work=.anyd/bench-video
mkdir -p "$work"

# name  size       seconds  city  bit rate (a dash-cam's: 8 Mbit/s at 720p, 16 at 1080p)
case "$CASE" in
  long)
    clips=$work/clips
    CLIPS="c720a 1280x720 60 MIA 8M
c720b 1280x720 30 PIT 8M
c1080a 1920x1080 40 ATX 16M
c1080b 1920x1080 20 MIA 16M"
    ;;
  short)
    # 30 clips, 8 to 50 s (8 + 17·i mod 43), 870 s in all, cities in turn.
    clips=$work/clips-short
    CLIPS=$(for i in $(seq 0 29); do
      cities=(MIA PIT ATX SGP)
      printf 'd720-%02d 1280x720 %d %s 8M\n' "$i" $((8 + (17 * i) % 43)) "${cities[$((i % 4))]}"
    done)
    ;;
  *) echo "bench: CASE must be long or short, not $CASE" >&2; exit 2 ;;
esac
described=$(awk '{n++; s += $3; if (!min || $3 < min) min = $3; if ($3 > max) max = $3; sizes[$2] = 1}
  END {for (z in sizes) zs = zs (zs ? "+" : "") z; printf "%d clips of %d-%d s (%d s in all), %s", n, min, max, s, zs}' <<< "$CLIPS")

if [ ! -f "$clips/manifest.jsonl" ]; then
  echo "bench: making the clips in $clips (once)" >&2
  rm -rf "$clips.tmp"; mkdir -p "$clips.tmp"
  seed=0
  while read -r name size secs city rate; do
    seed=$((seed + 1))
    # testsrc2 with temporal noise, capped at a dash-cam's bit rate: every frame differs, as a road
    # scene's do, so the decoder works about as hard as on dash-cam footage of that rate. The seed
    # differs per clip so no two clips are the same bytes.
    "$FFMPEG" -v error -nostdin -f lavfi -i "testsrc2=size=$size:rate=25,noise=alls=10:allf=t+u:all_seed=$seed" \
      -t "$secs" -c:v libx264 -preset veryfast -crf 23 -maxrate "$rate" -bufsize "$rate" -g 50 \
      -pix_fmt yuv420p "$clips.tmp/$name.mp4"
    printf '{"path": "%s.mp4", "city": "%s"}\n' "$name" "$city" >> "$clips.tmp/manifest.jsonl"
  done <<< "$CLIPS"
  mv "$clips.tmp" "$clips"
fi

if [ -z "${ANYD:-}" ]; then
  echo "bench: building (release)" >&2
  cargo build --release -q -p anyd >&2
  ANYD=target/release/anyd
fi
cat "$clips"/*.mp4 > /dev/null  # page cache

# The select expression anyd uses for 25 fps sampled at 2/s (pseudolabel/src/video.rs): frame n
# is taken when a multiple of 25 lies in [2n, 2n + 2), i.e. n = floor(k * 12.5).
select="lt(mod(25-mod(n*2\,25)\,25)\,2)"

run_anyd() {
  rm -rf "$work/out"
  "$ANYD" pseudolabel run --out "$work/out" --model "$MODELS" --manifest "$clips/manifest.jsonl" \
    --regions "$REGIONS" --progress quiet > "$work/anyd.log" 2>&1 || { cat "$work/anyd.log" >&2; exit 1; }
}
run_full() {
  for clip in "$clips"/*.mp4; do
    # wc only counts the bytes (the frames are counted from them below), so the sink costs ~nothing.
    "$FFMPEG" -v error -nostdin -i "$clip" -vf "select='$select'" -fps_mode passthrough \
      -sws_flags bitexact+accurate_rnd+full_chroma_int -pix_fmt rgb24 -c:v ppm -f image2pipe - \
      | wc -c > "$work/full-$(basename "$clip").bytes"
  done
}
run_scaled() {
  for clip in "$clips"/*.mp4; do
    "$FFMPEG" -v error -nostdin -threads 2 -i "$clip" -vf fps=2,scale=80:48 -f null -
  done
}
seconds() { local t0 t1; t0=$(date +%s.%N); "$@"; t1=$(date +%s.%N); echo "$t1 - $t0" | bc; }

declare -a T_ANYD T_FULL T_SCALED
for i in $(seq "$REPEAT"); do
  T_FULL+=("$(seconds run_full)")
  T_ANYD+=("$(seconds run_anyd)")
  T_SCALED+=("$(seconds run_scaled)")
  echo "bench: round $i: full ${T_FULL[-1]} s, anyd ${T_ANYD[-1]} s, scaled ${T_SCALED[-1]} s" >&2
done

# Frames from bytes: each PPM is "P6\n<w> <h>\n255\n" and 3·w·h bytes.
frames_full=0
for clip in "$clips"/*.mp4; do
  wh=$(ffprobe -v error -select_streams v:0 -show_entries stream=width,height -of csv=p=0:s=x "$clip")
  w=${wh%x*}; h=${wh#*x}
  per=$(( 3 * w * h + ${#w} + ${#h} + 9 ))
  bytes=$(cat "$work/full-$(basename "$clip").bytes")
  [ $((bytes % per)) = 0 ] || { echo "bench: $clip: $bytes bytes is not a whole number of ${w}x$h frames" >&2; exit 1; }
  frames_full=$((frames_full + bytes / per))
done
"$PY" - "$work/out/summary.json" "$frames_full" "${T_ANYD[*]}" "${T_FULL[*]}" "${T_SCALED[*]}" <<PYEOF
import json, statistics, subprocess, sys
summary = json.load(open(sys.argv[1]))
frames_full = int(sys.argv[2])
anyd, full, scaled = (statistics.median(float(t) for t in a.split()) for a in sys.argv[3:6])
frames = summary["frames"] - summary["failed"]
print(f"case $CASE: $described at 25 fps (H.264), sampled at 2 frames/s;"
      f" cpus: $(nproc); median of $REPEAT; load: $(cut -d' ' -f1-3 /proc/loadavg)")
print(f"anyd pseudolabel run   {anyd:6.2f} s   {frames} frames labelled")
print(f"ffmpeg full-size rgb   {full:6.2f} s   {frames_full} frames   full/anyd   = {full / anyd:.2f}  (target >= 0.8)")
print(f"ffmpeg scaled to 80x48 {scaled:6.2f} s                scaled/anyd = {scaled / anyd:.2f}")
if frames != frames_full:
    sys.exit(f"bench: anyd labelled {frames} frames, ffmpeg produced {frames_full}: not the same frames")
PYEOF
