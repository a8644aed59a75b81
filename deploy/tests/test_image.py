"""The OCI image of scripts/image.sh, run with buildah (chroot isolation, no engine): a lookup, a
pseudo-label run whose labels equal the same run outside the image byte for byte, and `anyd
serve` inside it answering /readyz and /v1/region from outside on loopback.

Building the image (a release build) takes minutes, so these tests run in `scripts/test.sh
--image`, which builds it and sets ANYD_IMAGE to the archive; elsewhere they are skipped.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import tarfile
import time
import urllib.request
from pathlib import Path

import pytest

from conftest import DATA, assert_same_labels, run_anyd, summary

IMAGE = os.environ.get("ANYD_IMAGE")
pytestmark = pytest.mark.skipif(not IMAGE, reason="no image: run `scripts/test.sh --image`")
BUILDAH = ["buildah", "--storage-driver", "vfs"]
# The bound on the archive.
MAX_ARCHIVE_BYTES = 400 * 10**6


@pytest.fixture(scope="module")
def container():
    ctr = subprocess.run([*BUILDAH, "from", "--quiet", f"oci-archive:{IMAGE}"], capture_output=True, text=True, check=True).stdout.strip()
    image = subprocess.run([*BUILDAH, "inspect", "--format", "{{.FromImageID}}", ctr], capture_output=True, text=True).stdout.strip()
    try:
        yield ctr
    finally:
        # The container and the copy of the image that `buildah from` stored (hundreds of MB).
        subprocess.run([*BUILDAH, "rm", ctr], capture_output=True, check=False)
        if image:
            subprocess.run([*BUILDAH, "rmi", image], capture_output=True, check=False)


def in_image(ctr: str, *cmd: str, mounts: tuple[tuple[Path, str], ...] = (), check: bool = True) -> subprocess.CompletedProcess:
    vols = [a for host, inside in mounts for a in ("-v", f"{host}:{inside}")]
    p = subprocess.run([*BUILDAH, "run", "--isolation", "chroot", *vols, ctr, "--", *cmd], capture_output=True, text=True)
    if check and p.returncode != 0:
        raise AssertionError(f"in the image, {' '.join(cmd)} exited {p.returncode}: {p.stderr[-3000:]}")
    return p


def image_files() -> set[str]:
    """The paths in the image's layers (an OCI archive: index → manifest → gzipped layer tars)."""
    with tarfile.open(IMAGE) as t:
        blob = lambda digest: t.extractfile("blobs/sha256/" + digest.split(":", 1)[1])  # noqa: E731
        index = json.load(t.extractfile("index.json"))
        manifest = json.load(blob(index["manifests"][0]["digest"]))
        files = set()
        for layer in manifest["layers"]:
            with tarfile.open(fileobj=blob(layer["digest"]), mode="r:*") as lt:
                files |= {n.lstrip("./") for n in lt.getnames()}
    return files


def test_archive_is_small_and_holds_only_the_job():
    assert Path(IMAGE).stat().st_size < MAX_ARCHIVE_BYTES
    files = image_files()
    for f in ("usr/local/bin/anyd", "usr/bin/ffmpeg", "usr/bin/ffprobe", "usr/share/anyd/regions.json",
              "usr/share/anyd/models/ensemble.toml"):
        assert f in files, f
    assert any(f.startswith("usr/lib/anyd/libonnxruntime.so") for f in files)
    # No shell, no package manager: only the programs the job runs.
    assert not {"bin/sh", "usr/bin/sh", "bin/bash", "usr/bin/apt", "usr/bin/dpkg"} & files
    assert {f for f in files if f.startswith(("usr/bin/", "usr/local/bin/")) and not f.endswith("/")} == {
        "usr/bin/ffmpeg", "usr/bin/ffprobe", "usr/local/bin/anyd"}


def test_lookup_in_the_image_matches_the_host(container):
    inside = in_image(container, "anyd", "regions", "lookup", "25.7617", "-80.1918").stdout
    host = run_anyd("regions", "lookup", "25.7617", "-80.1918").stdout
    assert "region MIA-1" in inside
    # The map's path differs (/usr/share/anyd in the image); the answer does not.
    assert inside.split("  distance")[0] == host.split("  distance")[0]


def test_pseudolabels_in_the_image_equal_the_hosts(container, tmp_path):
    frames = DATA / "frames"
    out = tmp_path / "out"
    out.mkdir()
    out.chmod(0o777)  # the image runs as uid 10001
    # The frames at the same path inside as outside: each label names its source file.
    in_image(container, "anyd", "pseudolabel", "run", "--manifest", str(frames / "manifest.jsonl"), "--out", "/out/run",
             "--progress", "quiet", mounts=((frames, f"{frames}:ro"), (out, "/out")))
    host = tmp_path / "host"
    run_anyd("pseudolabel", "run", "--manifest", str(frames / "manifest.jsonl"), "--out", str(host), "--progress", "quiet")
    assert_same_labels(out / "run", host)
    inside, outside = summary(out / "run"), summary(host)
    assert inside["kept"] == outside["kept"] > 0
    assert inside["models"] == outside["models"] and inside["region_map_hash"] == outside["region_map_hash"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url: str) -> tuple[int, dict]:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_serve_in_the_image_answers_on_loopback(container):
    port = free_port()
    server = subprocess.Popen(
        [*BUILDAH, "run", "--isolation", "chroot", "--network", "host", container, "--",
         "anyd", "serve", "--listen", f"127.0.0.1:{port}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                status, ready = get(f"{base}/readyz")
                if status == 200:
                    break
            except OSError:
                pass
            assert server.poll() is None, server.stdout.read()
            assert time.monotonic() < deadline, "anyd serve in the image was not ready within 60 s"
            time.sleep(0.2)
        status, body = get(f"{base}/v1/region?lat=25.7617&lon=-80.1918")
        assert status == 200 and body["region"] == "MIA-1" and body["city"] == "MIA", body
        status, problem = get(f"{base}/v1/region?lat=95&lon=0")
        assert status == 400 and problem["type"] == "/problems/invalid-coordinate", problem
    finally:
        # SIGTERM to the whole group (buildah and the anyd it started): anyd's graceful shutdown.
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
