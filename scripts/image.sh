#!/usr/bin/env bash
# Builds the anyd container image as an OCI archive, with no Docker engine and no registry pull:
#
#   scripts/image.sh --out anyd.oci.tar [--tag anyd:VERSION]
#
# The image is FROM scratch and holds only what `anyd` runs with: the release binary, ONNX
# Runtime's shared library (from the PyPI onnxruntime wheel in .venv), Debian's ffmpeg and ffprobe
# (the video path), the shared libraries those programs load (their ldd closure, glibc included),
# the embedded models and region map (data/models, data/regions.json, data/cities.toml) under
# /usr/share/anyd, an unprivileged user (uid 10001) and /tmp. Debian's buildah assembles it
# (storage driver vfs, so it needs no kernel overlay support) and writes it with `buildah commit
# oci-archive:FILE`, gzip-compressed; its files, layer and config carry one fixed timestamp
# (SOURCE_DATE_EPOCH, default the last commit's time) rather than the time of the build.
#
# Load it anywhere with `skopeo copy oci-archive:FILE docker://REGISTRY/anyd:TAG` or
# `podman load -i FILE`; deploy/README.md says how to run it. Prints the image's digest, its
# size and what takes the space.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

out=""
tag="anyd:$(grep -m1 '^version' Cargo.toml | cut -d'"' -f2)"
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out=${2:?--out needs a file}; shift 2 ;;
    --tag) tag=${2:?--tag needs a name}; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "image.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ -n "$out" ] || { echo "image.sh: --out FILE is required (see --help)" >&2; exit 2; }
case "$out" in /*) ;; *) out="$root/$out" ;; esac

log() { echo "image: $*" >&2; }
mkdir -p .anyd
build_log=.anyd/image-build.log
: > "$build_log"

# buildah and skopeo are Debian's; the ONNX Runtime library comes from setup.sh's .venv.
if ! command -v buildah >/dev/null || ! command -v skopeo >/dev/null; then
  log "installing Debian's buildah and skopeo"
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq >>"$build_log" 2>&1
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends buildah skopeo >>"$build_log" 2>&1
fi
bash scripts/setup.sh
eval "$(bash scripts/setup.sh --env)"

log "building the release anyd (cargo's output in $build_log)"
if ! cargo build --release --locked -p anyd >>"$build_log" 2>&1; then
  tail -n 30 "$build_log" >&2
  log "the release build failed; its whole output is in $build_log"
  exit 1
fi
bin="${CARGO_TARGET_DIR:-$root/target}/release/anyd"

# The root file system, staged in a fresh directory.
stage=$(mktemp -d "${TMPDIR:-/tmp}/anyd-image.XXXXXX")
ctr=""
cleanup() {
  [ -z "$ctr" ] || buildah rm "$ctr" >/dev/null 2>&1 || true
  rm -rf "$stage"
}
trap cleanup EXIT

ort_dir=/usr/lib/anyd
mkdir -p "$stage/usr/local/bin" "$stage/usr/bin" "$stage$ort_dir" "$stage/usr/share/anyd" "$stage/etc" "$stage/tmp" "$stage/work"
chmod 1777 "$stage/tmp"
install -m 0755 "$bin" "$stage/usr/local/bin/anyd"
# Debug line tables are kept in the host's build (backtraces); the image carries none.
strip --strip-debug "$stage/usr/local/bin/anyd"
install -m 0755 "$(command -v ffmpeg)" "$stage/usr/bin/ffmpeg"
install -m 0755 "$(command -v ffprobe)" "$stage/usr/bin/ffprobe"
ort_lib=$(basename "$ORT_DYLIB_PATH")
install -m 0644 "$ORT_DYLIB_PATH" "$stage$ort_dir/$ort_lib"

# Every shared library the three programs load (ONNX Runtime is dlopen'ed by anyd: its own
# dependencies are added too), copied to the path the loader finds it at, symlinks resolved.
libs=$( { ldd "$bin"; ldd "$(command -v ffmpeg)"; ldd "$(command -v ffprobe)"; ldd "$ORT_DYLIB_PATH"; } \
  | awk '$2 == "=>" && $3 ~ /^\// {print $3} $1 ~ /^\// {print $1}' | sort -u)
for lib in $libs; do
  mkdir -p "$stage$(dirname "$lib")"
  cp -L "$lib" "$stage$lib"
done
# /lib64 is a symlink on Debian (merged /usr): the loader's path must resolve the same way.
for d in lib lib64; do
  if [ -L "/$d" ] && [ -d "$stage/$d" ] && [ ! -L "$stage/$d" ]; then
    mkdir -p "$stage/usr/$d"
    cp -a "$stage/$d/." "$stage/usr/$d/"
    rm -rf "${stage:?}/$d"
    ln -s "usr/$d" "$stage/$d"
  fi
done

cp -r data/models "$stage/usr/share/anyd/models"
cp data/regions.json data/cities.toml "$stage/usr/share/anyd/"
cp -r data/LICENSES "$stage/usr/share/anyd/LICENSES"
printf 'root:x:0:0:root:/root:/sbin/nologin\nanyd:x:10001:10001:anyd:/work:/sbin/nologin\n' > "$stage/etc/passwd"
printf 'root:x:0:\nanyd:x:10001:\n' > "$stage/etc/group"
chown 10001:10001 "$stage/work"

epoch=${SOURCE_DATE_EPOCH:-$(git log -1 --format=%ct 2>/dev/null || echo 0)}
find "$stage" -exec touch -h -d "@$epoch" {} +

log "assembling the image with buildah (storage driver vfs)"
export STORAGE_DRIVER=vfs BUILDAH_ISOLATION=chroot
ctr=$(buildah --storage-driver vfs from --quiet scratch)
buildah --storage-driver vfs copy --quiet "$ctr" "$stage/." / >>"$build_log"
buildah --storage-driver vfs config \
  --env ANYD_DATA=/usr/share/anyd \
  --env "ORT_DYLIB_PATH=$ort_dir/$ort_lib" \
  --env ANYD_FFMPEG=/usr/bin/ffmpeg \
  --env LANG=C.UTF-8 \
  --user 10001:10001 \
  --workingdir /work \
  --port 8080 \
  --entrypoint '["/usr/local/bin/anyd"]' \
  --cmd '["--help"]' \
  --label "org.opencontainers.image.title=anyd" \
  --label "org.opencontainers.image.version=${tag#*:}" \
  --label "org.opencontainers.image.revision=$(git rev-parse HEAD 2>/dev/null || echo unknown)" \
  "$ctr"
rm -f "$out"
buildah --storage-driver vfs commit --quiet --disable-compression=false --timestamp "$epoch" --rm "$ctr" "oci-archive:$out:$tag" >>"$build_log"
ctr=""

digest=$(skopeo inspect --format '{{.Digest}}' "oci-archive:$out" 2>/dev/null || true)
size=$(du -m "$out" | cut -f1)
log "wrote $out ($size MB, image $tag${digest:+, digest $digest})"
log "what takes the space, uncompressed:"
{
  du -sm "$stage/usr/local/bin/anyd" | sed "s|$stage||;s|\$|  (anyd, release, no debug info)|"
  du -sm "$stage$ort_dir" | sed "s|$stage||;s|\$|  (ONNX Runtime)|"
  du -cm "$stage/usr/bin/ffmpeg" "$stage/usr/bin/ffprobe" | tail -1 | sed 's|total|/usr/bin/ffmpeg + ffprobe|'
  du -sm "$stage/usr/lib/x86_64-linux-gnu" 2>/dev/null | sed "s|$stage||;s|\$|  (shared libraries, mostly ffmpeg's codecs and filters)|"
  du -sm "$stage/usr/share/anyd" | sed "s|$stage||;s|\$|  (models, region map)|"
} | sed 's/^/  /' >&2
echo "$digest"
