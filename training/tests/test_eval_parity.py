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


def _both(manifest: Path, truth: Path, tmp: Path) -> tuple[dict, dict]:
    out = tmp / "run"
    run = subprocess.run(
        [str(_anyd()), "pseudolabel", "run", "--out", str(out), "--manifest", str(manifest), "--keep", "1.0",
         "--model", str(REPO / "data" / "models"), "--regions", str(REPO / "data" / "regions.json"),
         "--progress", "quiet"],
        env=_env(), capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    ev = subprocess.run([str(_anyd()), "pseudolabel", "eval", "--labels", str(truth), "--json", str(out)],
                        env=_env(), capture_output=True, text=True)
    assert ev.returncode == 0, ev.stderr
    py_json = tmp / "python.json"
    rc = evaluate.main(["--manifest", str(manifest), "--truth", str(truth), "--ensemble",
                        str(REPO / "data" / "models" / "ensemble.toml"), "--regions", str(REPO / "data" / "regions.json"),
                        "--cache", "", "--json", str(py_json)])
    assert rc == 0
    return json.loads(ev.stdout), json.loads(py_json.read_text())


def test_same_pixels_agree_on_every_number(tmp_path):
    # PIL-resized PNGs at the model size: neither side resizes or decodes lossy data, so any
    # difference is ONNX Runtime arithmetic or a metric definition.
    frames = tmp_path / "frames"
    with open(SAMPLE / "manifest.jsonl") as src, open(tmp_path / "manifest.jsonl", "w") as dst:
        for line in src:
            rec = json.loads(line)
            rel = rec["path"].rsplit(".", 1)[0] + ".png"
            (frames / rel).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(_decode(SAMPLE / rec["path"], (48, 80), rec["id"]).transpose(1, 2, 0)).save(frames / rel)
            rec["path"] = f"frames/{rel}"
            dst.write(json.dumps(rec) + "\n")
    rust, py = _both(tmp_path / "manifest.jsonl", SAMPLE / "truth.jsonl", tmp_path)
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
