"""`anyd pseudolabel eval` against `anyd_train.evaluate` on the committed sample (data/frames with
truth.jsonl), each side end to end through its own implementation: the Rust binary runs the ONNX
ensemble through ort and scores its labels; the Python side runs it through onnxruntime and scores
with anyd_train.metrics. bench/eval_parity.sh does the same on the benchmark's pool.

Needs the `anyd` binary: $ANYD_BIN, else the newer of target/debug/anyd and target/release/anyd
(scripts/test.sh runs `cargo test` first, which builds target/debug/anyd).
"""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime
import pytest
from conftest import anyd_binary as _anyd
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train import evaluate  # noqa: E402
from anyd_train.data import _decode  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "data" / "frames"


def _compare_module():
    spec = importlib.util.spec_from_file_location("eval_parity_compare", REPO / "bench" / "eval_parity_compare.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _env() -> dict:
    env = dict(os.environ)
    if "ORT_DYLIB_PATH" not in env:  # the onnxruntime wheel's library, as scripts/setup.sh exports it
        capi = Path(onnxruntime.__file__).parent / "capi"
        env["ORT_DYLIB_PATH"] = str(sorted(capi.glob("libonnxruntime.so*"))[-1])
    return env


def _pseudolabel_run(manifest: Path, out: Path) -> None:
    """`anyd pseudolabel run` with the committed ensemble and map, every label kept."""
    run = subprocess.run(
        [str(_anyd()), "pseudolabel", "run", "--out", str(out), "--manifest", str(manifest), "--keep", "1.0",
         "--model", str(REPO / "data" / "models"), "--regions", str(REPO / "data" / "regions.json"),
         "--progress", "quiet"],
        env=_env(), capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def _both(manifest: Path, truth: Path, tmp: Path) -> tuple[dict, dict]:
    out = tmp / "run"
    _pseudolabel_run(manifest, out)
    ev = subprocess.run([str(_anyd()), "pseudolabel", "eval", "--labels", str(truth), "--json", str(out)],
                        env=_env(), capture_output=True, text=True)
    assert ev.returncode == 0, ev.stderr
    py_json = tmp / "python.json"
    rc = evaluate.main(["--manifest", str(manifest), "--truth", str(truth), "--ensemble",
                        str(REPO / "data" / "models" / "ensemble.toml"), "--regions", str(REPO / "data" / "regions.json"),
                        "--cache", "", "--json", str(py_json)])
    assert rc == 0
    return json.loads(ev.stdout), json.loads(py_json.read_text())


def _png_sample(tmp_path: Path, edit=lambda n, rec: None) -> Path:
    """The sample as PIL-resized PNGs at the model size (so neither side resizes or decodes lossy
    data) with its manifest, each record passed through ``edit(n, rec)`` first."""
    frames = tmp_path / "frames"
    with open(SAMPLE / "manifest.jsonl") as src, open(tmp_path / "manifest.jsonl", "w") as dst:
        for n, line in enumerate(src):
            rec = json.loads(line)
            rel = rec["path"].rsplit(".", 1)[0] + ".png"
            (frames / rel).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(_decode(SAMPLE / rec["path"], (48, 80), rec["id"]).transpose(1, 2, 0)).save(frames / rel)
            rec["path"] = f"frames/{rel}"
            edit(n, rec)
            dst.write(json.dumps(rec) + "\n")
    return tmp_path / "manifest.jsonl"


def test_same_pixels_agree_on_every_number(tmp_path):
    # Same pixels on both sides: any difference is ONNX Runtime arithmetic or a metric definition.
    rust, py = _both(_png_sample(tmp_path), SAMPLE / "truth.jsonl", tmp_path)
    rows = list(_compare_module().rows(rust, py))
    assert rust["commanded"]["frames"] == 330
    assert len(rust["commanded"]["cities"]) == 11
    compare = _compare_module()
    for name, a, b, kind in rows:
        if kind == "exact":
            assert a == b, name
        else:
            assert compare.difference(a, b, kind) <= 1e-4, f"{name}: rust {a} python {b}"


def test_jpeg_frames_agree_on_every_number(tmp_path):
    # Each side decodes and resizes the JPEGs itself: the Rust pipeline with libjpeg-turbo and its
    # reimplementation of Pillow's bilinear resize (anyd_pseudolabel::pixels), Python with PIL. The
    # pixels are then the same bytes, so every number must agree as closely as with shared pixels
    # (the issue asks for 1e-3 m; a one-level pixel difference costs ~2e-3 m on the pool, see
    # pseudolabel/README.md "Scale and parity"); the pool-sized check is bench/eval_parity.sh.
    rust, py = _both(SAMPLE / "manifest.jsonl", SAMPLE / "truth.jsonl", tmp_path)
    compare = _compare_module()
    rows = list(compare.rows(rust, py))
    assert rust["commanded"]["frames"] == 330
    for name, a, b, kind in rows:
        if kind == "exact":
            assert a == b, name
        else:
            assert compare.difference(a, b, kind) <= 1e-4, f"{name}: rust {a} python {b}"


@pytest.fixture(scope="module")
def city_only(tmp_path_factory):
    """The sample at the model size (PNG, so neither side resamples), with two frames in three
    stripped of their GPS: every third frame has none at all (a city-tagged video frame), every
    third has GPS outside every city of the map (0, 0: a bad fix), the rest keep theirs; and the
    Python reference on it: the split (regions as anyd_train.evaluate finds them), the members'
    mean [N,3,5,2] and variance [N,3,5]."""
    from types import SimpleNamespace

    def strip_gps(n, rec):
        if n % 3 == 0:
            rec.pop("lat"), rec.pop("lon")
        elif n % 3 == 1:
            rec["lat"], rec["lon"] = 0.0, 0.0

    tmp_path = tmp_path_factory.mktemp("city-only")
    manifest = _png_sample(tmp_path, strip_gps)
    args = SimpleNamespace(manifest=str(manifest), truth=str(SAMPLE / "truth.jsonl"), cache="", region_source="gps",
                           regions=str(REPO / "data" / "regions.json"))
    members, split = evaluate.ensemble_members(str(REPO / "data" / "models" / "ensemble.toml"), args)
    return SimpleNamespace(manifest=manifest, dir=tmp_path, split=split, mean=members.mean(0),
                           var=members.var(0, ddof=0).sum(-1))


def test_city_only_frames_get_the_same_labels_from_rust_and_python(city_only, tmp_path):
    # A frame without GPS, or with GPS outside the map, is answered on its city-level id, whose
    # embedding the exported graph ties to the city's neighbourhoods: `anyd pseudolabel run` and
    # the Python reference (onnxruntime on the same pixels, anyd_train.evaluate's regions) must give
    # the same region, mean waypoints and variance for every frame and command.
    from anyd_train.regions import RegionMap

    out = tmp_path / "run"
    _pseudolabel_run(city_only.manifest, out)
    rust = [json.loads(line) for line in (out / "labels.jsonl").read_text().splitlines()]
    split, mean, var = city_only.split, city_only.mean, city_only.var
    index = {fid: i for i, fid in enumerate(split.ids)}
    levels = set(RegionMap.load(REPO / "data" / "regions.json").city_levels().values())
    assert len(rust) == 3 * len(split)
    sources = {}
    for rec in rust:
        i, b = index[rec["id"]], ("left", "forward", "right").index(rec["command"])
        assert rec["region_index"] == split.region[i], rec["id"]
        sources[rec["region_source"]] = sources.get(rec["region_source"], 0) + 1
        if rec["region_source"] != "gps":
            assert rec["region_index"] in levels, rec
        assert np.abs(np.asarray(rec["waypoints"]) - mean[i, b]).max() <= 1e-3, rec["id"]
        assert np.abs(np.asarray(rec["variance"]) - var[i, b]).max() <= 1e-4 + 1e-3 * var[i, b].max(), rec["id"]
    # Both ways of lacking GPS occur, each on a third of the frames (× 3 commands).
    assert sources["city"] == 3 * 110 and sources["city_gps_outside"] == 3 * 110, sources


def test_city_only_frames_get_the_same_answer_from_anyd_serve_as_from_python(city_only):
    # `anyd serve`'s `city` field (no lat/lon) and GPS outside the map with a city: the city-level
    # id, through the same exported graph; the answer must equal the Python reference.
    import base64
    import socket
    import time
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen(
        [str(_anyd()), "serve", "--listen", f"127.0.0.1:{port}", "--map", str(REPO / "data" / "regions.json"),
         "--models", str(REPO / "data" / "models")],
        env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                with urllib.request.urlopen(f"{base}/readyz", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.1)
        else:
            pytest.fail(f"anyd serve did not become ready: {server.stderr.read() if server.poll() is not None else ''}")
        records = [json.loads(line) for line in city_only.manifest.read_text().splitlines()]
        split, mean, var = city_only.split, city_only.mean, city_only.var
        checked = 0
        for i, rec in enumerate(records):
            if "lat" in rec and rec["lat"] != 0.0:
                continue  # a frame with real GPS: the GPS tests cover it
            body = {"image": base64.b64encode((city_only.dir / rec["path"]).read_bytes()).decode(), "speed": rec["speed"],
                    "city": rec["city"]}
            if "lat" in rec:
                body["lat"], body["lon"] = rec["lat"], rec["lon"]
            req = urllib.request.Request(f"{base}/v1/waypoints", json.dumps(body).encode(),
                                         {"Content-Type": "application/json"})
            with urllib.request.urlopen(req, timeout=30) as r:
                answer = json.loads(r.read())
            assert answer["region"]["id"] == rec["city"], answer["region"]
            assert answer["region"]["source"] == ("city_gps_outside" if "lat" in rec else "city")
            assert answer["region"]["index"] == split.region[i]
            for b, name in enumerate(("left", "forward", "right")):
                got = answer["branches"][name]
                assert np.abs(np.asarray(got["waypoints"]) - mean[i, b]).max() <= 1e-3, (rec["id"], name)
                assert np.abs(np.asarray(got["variance"]) - var[i, b]).max() <= 1e-4 + 1e-3 * var[i, b].max()
            checked += 1
        assert checked == 220
    finally:
        server.terminate()
        server.wait(timeout=30)
