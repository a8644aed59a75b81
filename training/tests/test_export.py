"""The ONNX export round-trip against onnxruntime, its metadata, and the committed ensemble."""

import json
import sys
import tomllib
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train import synthetic  # noqa: E402
from anyd_train.export import example_inputs, export_checkpoint, main as export_main  # noqa: E402
from anyd_train.regions import RegionMap  # noqa: E402
from anyd_train.engine import load_checkpoint  # noqa: E402
from anyd_train.train import parse_args, train  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
KEYS = {"anyd.schema", "anyd.region_vocabulary", "anyd.region_map_hash", "anyd.input_size", "anyd.channel_order",
        "anyd.normalization", "anyd.commands", "anyd.waypoint_units", "anyd.waypoint_step_s", "anyd.waypoints",
        "anyd.seed", "anyd.train_data_sha256", "anyd.val_ade", "anyd.val_fde", "anyd.architecture"}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp")
    synthetic.write_region_map(root / "regions.json")
    synthetic.write_benchmark(root / "bench", n_train=32, n_eval=16)
    runs = []
    for seed in (0, 1):
        out = root / f"run-s{seed}"
        train(parse_args(["--data", str(root / "bench"), "--regions", str(root / "regions.json"), "--out", str(out),
                          "--input-size", "32", "56", "--epochs", "1", "--batch", "16", "--seed", str(seed), "--cache", ""]))
        runs.append(out)
    return root, runs


def test_export_matches_pytorch_in_onnxruntime_with_any_batch_size(trained, tmp_path):
    root, runs = trained
    rmap = RegionMap.load(root / "regions.json")
    res = export_checkpoint(runs[0], rmap, tmp_path / "m.onnx")
    assert res["max_abs_diff"] <= 1e-4

    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    ins = {i.name: (i.type, i.shape) for i in sess.get_inputs()}
    assert list(ins) == ["image", "command", "speed", "region"]
    assert ins["image"] == ("tensor(float)", ["batch", 3, 32, 56])
    assert ins["command"] == ("tensor(float)", ["batch", 3])
    assert ins["speed"] == ("tensor(float)", ["batch"])
    assert ins["region"] == ("tensor(int64)", ["batch"])
    assert [o.name for o in sess.get_outputs()] == ["waypoints"]

    model, _ = load_checkpoint(runs[0])
    for n in (1, 5, 40):
        feed = example_inputs(n, (32, 56), len(rmap), seed=10 + n)
        (got,) = sess.run(None, feed)
        with torch.no_grad():
            want = model(*(torch.from_numpy(feed[k]) for k in ("image", "speed", "region"))).waypoints.numpy()
        assert got.shape == (n, 3, 5, 2)
        diff = np.abs(got - want).max()
        print(f"batch {n}: max abs diff {diff:.2e}")
        assert diff <= 1e-4


def test_export_writes_the_metadata_convention(trained, tmp_path):
    root, runs = trained
    rmap = RegionMap.load(root / "regions.json")
    export_checkpoint(runs[1], rmap, tmp_path / "m.onnx")
    proto = onnx.load(str(tmp_path / "m.onnx"))
    assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in proto.graph.initializer)
    meta = {p.key: p.value for p in proto.metadata_props}
    assert KEYS <= set(meta)
    assert json.loads(meta["anyd.region_vocabulary"]) == rmap.vocabulary
    assert meta["anyd.region_map_hash"] == rmap.content_hash
    assert json.loads(meta["anyd.input_size"]) == [32, 56]
    assert json.loads(meta["anyd.commands"]) == ["left", "forward", "right"]
    assert json.loads(meta["anyd.normalization"])["applied"] == "inside_model"
    assert meta["anyd.seed"] == "1" and meta["anyd.schema"] == "anyd.model/1"
    assert meta["anyd.architecture"] == "anyd-geo-transformer/small-cnn"
    assert float(meta["anyd.val_ade"]) > 0


def test_ensemble_export_and_metadata_only_rewrite(trained, tmp_path, capsys):
    root, runs = trained
    args = ["--regions", str(root / "regions.json"), "--out-dir", str(tmp_path)]
    for r in runs:
        args += ["--ckpt", str(r)]
    assert export_main(args) == 0
    members = tomllib.loads((tmp_path / "ensemble.toml").read_text())["members"]
    assert members == ["anyd-seed0.onnx", "anyd-seed1.onnx"]
    assert "max abs diff" in capsys.readouterr().err

    raw = json.loads((root / "regions.json").read_text())
    raw["generator"] = "a rebuild with the same vocabulary"  # another map, so another content hash
    raw = synthetic.seal(raw)
    (tmp_path / "rebuilt.json").write_text(json.dumps(raw))
    assert export_main(["--regions", str(tmp_path / "rebuilt.json"), "--metadata-only", str(tmp_path / members[0])]) == 0
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / members[0])).metadata_props}
    assert meta["anyd.region_map_hash"] == raw["content_hash"]


def test_export_refuses_a_map_with_another_vocabulary(trained, tmp_path, capsys):
    root, runs = trained
    raw = json.loads((root / "regions.json").read_text())
    raw["cities"] = raw["cities"][:1]
    raw["vocabulary"] = raw["vocabulary"][:2] + ["AAA"]
    (tmp_path / "other.json").write_text(json.dumps(synthetic.seal(raw)))
    code = export_main(["--ckpt", str(runs[0]), "--regions", str(tmp_path / "other.json"), "--out", str(tmp_path / "m.onnx")])
    err = capsys.readouterr().err
    assert code == 2 and "region vocabulary (6 ids) does not match region map" in err
    assert not (tmp_path / "m.onnx").exists()


def test_committed_ensemble_matches_the_committed_region_map():
    toml_path = REPO / "data" / "models" / "ensemble.toml"
    if not toml_path.is_file():
        pytest.skip("data/models/ensemble.toml is not committed yet")
    rmap = RegionMap.load(REPO / "data" / "regions.json")
    members = tomllib.loads(toml_path.read_text())["members"]
    assert len(members) == 3
    seeds = set()
    for m in members:
        path = toml_path.parent / m
        assert path.stat().st_size < 8 * 1024 * 1024, f"{path} is larger than a few MB"
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        meta = sess.get_modelmeta().custom_metadata_map
        assert KEYS <= set(meta)
        vocab = json.loads(meta["anyd.region_vocabulary"])
        assert vocab == rmap.vocabulary
        # every city's city-level id (the code) is in the exported vocabulary: frames without GPS
        assert set(rmap.cities) <= set(vocab) and rmap.city_levels().keys() == rmap.cities.keys()
        assert meta["anyd.region_map_hash"] == rmap.content_hash
        seeds.add(meta["anyd.seed"])
        h, w = json.loads(meta["anyd.input_size"])
        (out,) = sess.run(None, example_inputs(32, (h, w), len(rmap), seed=0))
        assert out.shape == (32, 3, 5, 2) and np.isfinite(out).all()
    assert len(seeds) == 3
