#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs what the tests need (scripts/setup.sh, which also
# builds the Python package anyd), then runs the Rust workspace's tests (unit, integration, end-to-end,
# doc tests), the Python training tests and the anyd package's tests.
#
# --image instead builds the OCI image (scripts/image.sh: a release build, a few minutes) and runs
# the tests of the image alone (deploy/tests/test_image.py).
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS=0
case "${1:-}" in
  "") ;;
  --image)
    bash scripts/setup.sh --system --test >/dev/null
    bash scripts/setup.sh --test --without-package >/dev/null
    eval "$(bash scripts/setup.sh --env)"
    echo "== image (scripts/image.sh; its build output in .anyd/image-build.log)"
    bash scripts/image.sh --out .anyd/anyd.oci.tar >/dev/null
    echo "== pytest (deploy/tests/test_image.py, at ${SECONDS}s)"
    # The host's side of the comparisons runs the same release binary as the image.
    ANYD_IMAGE="$PWD/.anyd/anyd.oci.tar" ANYD_BIN=target/release/anyd "$ANYD_PYTHON" -m pytest -q deploy/tests/test_image.py
    echo "== done (at ${SECONDS}s)"
    exit 0
    ;;
  *) echo "test.sh: unknown option $1 (none runs the whole suite; --image the image's tests)" >&2; exit 2 ;;
esac
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
# A one-off build (CI, a fresh clone) gains nothing from incremental state but its disk space; and
# CI's verdict should depend on the commit alone, so its property tests run from a fixed seed
# (elsewhere each run draws a new one and explores further).
if [ -n "${CI:-}" ]; then
  export CARGO_INCREMENTAL=0
  export PROPTEST_RNG_SEED="${PROPTEST_RNG_SEED:-20261214}"
fi
# Every test server is on loopback: never send that traffic to a proxy the environment names.
export NO_PROXY="${NO_PROXY:+$NO_PROXY,}127.0.0.1,localhost,::1"
export no_proxy="$NO_PROXY"
# Each phase's wall time, so a slow CI run shows where its minutes went.
phase() { echo "== $1 (at ${SECONDS}s)"; }
# anyd-py (python/) is the Python extension: built and installed by setup.sh, tested by pytest below.
# anyd-bench (bench/) holds the criterion benchmarks, which `cargo test` does not run.
cargo_test=(cargo test --workspace --exclude anyd-py --exclude anyd-bench --locked)

phase "setup (scripts/setup.sh; installers' output in .anyd/setup.log)"
bash scripts/setup.sh --system --test >/dev/null
# The Rust test build needs nothing from PyPI or npm: it compiles while the rest of the set-up
# downloads and installs (on a fresh clone, about four minutes of pip, mostly waiting on the network).
mkdir -p .anyd
build_log=.anyd/test-build.log
"${cargo_test[@]}" --no-run >"$build_log" 2>&1 &
build=$!
trap 'kill "$build" 2>/dev/null || true' EXIT
bash scripts/setup.sh --training --test --without-package >/dev/null
eval "$(bash scripts/setup.sh --env)"
phase "cargo test build (started beside the set-up; its output in $build_log)"
if ! wait "$build"; then
  tail -n 40 "$build_log" >&2
  echo "test.sh: the cargo test build failed; its whole output is in $build_log" >&2
  exit 1
fi
trap - EXIT
# The pytest suites need the Python package; `cargo test` does not. So once the test build is done,
# `cargo test` runs in the foreground while, beside it, the package builds (about 50 s on 2 cores) and
# then the pytest suites start: the test binaries and the training tests' two workers each leave a core
# idle much of the time (cargo holds target/'s lock only while it builds), and one after the other they
# took 190 + 335 s of a fresh clone's 969 s (13dc36d). Their output follows cargo test's.
package_log=.anyd/package-build.log
training_log=.anyd/pytest-training.log
side_log=.anyd/pytest-side.log
rc_file=.anyd/pytest-rc
rm -f "$rc_file"
(
  if ! bash scripts/setup.sh --training --test >/dev/null 2>"$package_log"; then
    echo "package" >"$rc_file"
    exit 1
  fi
  # python/'s and deploy/'s tests spend most of their time waiting (on a Slurm array's daemons, on
  # servers): they run beside the training tests, one after the other in a queue of their own.
  (
    echo "== pytest (python/: the anyd package; started at ${SECONDS}s)"
    "$ANYD_PYTHON" -m pytest -q python/tests
    echo "== pytest (deploy/: a real Slurm array, the Kubernetes manifests; the image's tests run with --image)"
    ANYD_BIN=target/debug/anyd "$ANYD_PYTHON" -m pytest -q deploy/tests
  ) >"$side_log" 2>&1 &
  side=$!
  # Two workers, each taking whole files (a file's module fixtures, e.g. test_ssl's loop, run once), in
  # the order training/tests/conftest.py gives them (the longest first), not by test count.
  training_rc=0
  {
    echo "== pytest (training/, two workers; started at ${SECONDS}s)"
    (cd training && "$ANYD_PYTHON" -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder tests)
  } >"$training_log" 2>&1 || training_rc=$?
  echo "== pytest (training/) finished at ${SECONDS}s" >>"$training_log"
  side_rc=0
  wait "$side" || side_rc=$?
  echo "$training_rc $side_rc" >"$rc_file"
) &
pytests=$!
# A failure or Ctrl-C here stops the pytest queue and everything it started.
stop_tree() {
  local child
  for child in $(pgrep -P "$1" 2>/dev/null); do stop_tree "$child"; done
  kill "$1" 2>/dev/null || true
}
trap 'stop_tree "$pytests"' EXIT
phase "cargo test (workspace; beside it the Python package's build ($package_log), then pytest)"
"${cargo_test[@]}"
phase "cargo test done; waiting for pytest (training/: $training_log; python/ and deploy/: $side_log)"
wait "$pytests" || true
trap - EXIT
if [ "$(cat "$rc_file" 2>/dev/null)" = package ]; then
  cat "$package_log" >&2
  echo "test.sh: building the Python package failed (scripts/setup.sh --training --test)" >&2
  exit 1
fi
cat "$training_log" "$side_log"
read -r training_rc side_rc <"$rc_file" || { echo "test.sh: the pytest queue ended without a status" >&2; exit 1; }
if [ "$training_rc" -ne 0 ] || [ "$side_rc" -ne 0 ]; then
  echo "test.sh: tests failed (training/ pytest exit $training_rc; python/ and deploy/ exit $side_rc)" >&2
  exit 1
fi
phase "done"
