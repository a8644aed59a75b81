"""A tiny training run on the synthetic set, and the trainer's refusals of bad inputs."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train import synthetic  # noqa: E402
from anyd_train.data import DataError, load_split  # noqa: E402
from anyd_train.regions import RegionMap  # noqa: E402
from anyd_train.engine import Engine, load_checkpoint, predict  # noqa: E402
from anyd_train.recipe import DEFAULT as RECIPE  # noqa: E402
from anyd_train.train import main, parse_args, train  # noqa: E402

SIZE = ["32", "56"]
BEFORE_THE_RECIPE = ["--patience", "0", "--flat", "0", "--min-epochs", "0", "--region-dropout", "0",
                     "--embedding-lr-scale", "module"]
"""train.py's defaults before they were the recipe's, which these tests were written against (a
test's own flags come after them, and the last wins)."""


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    synthetic.write_region_map(root / "regions.json")
    synthetic.write_benchmark(root / "bench", n_train=96, n_eval=32)
    return root


def run_args(bench, out, *extra):
    return parse_args(["--data", str(bench / "bench"), "--regions", str(bench / "regions.json"), "--out", str(out),
                       "--input-size", *SIZE, "--batch", "16", "--cache", "", *BEFORE_THE_RECIPE, *extra])


def test_tiny_training_run_lowers_the_loss_and_beats_the_mean_trajectory(bench, tmp_path):
    ckpt = train(run_args(bench, tmp_path / "run", "--model", "anyd", "--epochs", "8", "--lr", "0.02"))
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 8
    assert log[-1]["train"]["bc"] < 0.6 * log[0]["train"]["bc"]
    assert {"bc", "cmd_ct", "geo_ct", "loss"} <= set(log[0]["train"])

    model, saved = load_checkpoint(tmp_path / "run")
    assert saved["vocabulary"] == RegionMap.load(bench / "regions.json").vocabulary
    val = load_split(bench / "bench", "val", RegionMap.load(bench / "regions.json"), (32, 56))
    pred = predict(model, val)
    truth = val.waypoints[np.arange(len(val)), val.command]
    err = np.linalg.norm(pred[np.arange(len(val)), val.command] - truth, axis=-1).mean()
    train_split = load_split(bench / "bench", "train", RegionMap.load(bench / "regions.json"), (32, 56))
    mean = train_split.waypoints.mean(0)[val.command]
    err_mean = np.linalg.norm(mean - truth, axis=-1).mean()
    assert err < 0.95 * err_mean, (err, err_mean)  # better than always predicting the mean path
    assert ckpt["val"]["ade"] == pytest.approx(min(r["val_ade"] for r in log))


def test_same_seed_reproduces_the_run(bench, tmp_path):
    a = train(run_args(bench, tmp_path / "a", "--model", "planner", "--epochs", "1", "--seed", "3"))
    b = train(run_args(bench, tmp_path / "b", "--model", "planner", "--epochs", "1", "--seed", "3"))
    assert a["val"]["ade"] == pytest.approx(b["val"]["ade"], abs=1e-5)


def test_region_index_of_each_frame_comes_from_the_map(bench):
    rmap = RegionMap.load(bench / "regions.json")
    split = load_split(bench / "bench", "train", rmap, (32, 56))
    manifest = [json.loads(line) for line in (bench / "bench" / "train" / "manifest.jsonl").read_text().splitlines()]
    for rec, region in zip(manifest, split.region):
        east = rec["lon"] > synthetic.CITIES[rec["city"]][1]
        assert rmap.vocabulary[region] == f"{rec['city']}-{int(east)}"


def _copy_split(bench, tmp_path, edit_manifest=None, edit_labels=None):
    root = tmp_path / "bench"
    for split in ("train", "val"):
        src = bench / "bench" / split
        dst = root / split
        dst.mkdir(parents=True)
        (dst / "AAA").symlink_to(src / "AAA")
        (dst / "BBB").symlink_to(src / "BBB")
        man = (src / "manifest.jsonl").read_text().splitlines()
        lab = (src / "labels.jsonl").read_text().splitlines()
        if split == "train":
            man = edit_manifest(man) if edit_manifest else man
            lab = edit_labels(lab) if edit_labels else lab
        (dst / "manifest.jsonl").write_text("".join(line + "\n" for line in man))
        (dst / "labels.jsonl").write_text("".join(line + "\n" for line in lab))
    return root


def _run_main(root, regions, tmp_path, capsys):
    code = main(["--data", str(root), "--regions", str(regions), "--out", str(tmp_path / "out"),
                 "--input-size", *SIZE, "--epochs", "1", "--cache", ""])
    return code, capsys.readouterr().err


def test_trainer_refuses_an_unknown_city(bench, tmp_path, capsys):
    def rename(lines):
        rec = json.loads(lines[2])
        rec["city"] = "XYZ"
        return lines[:2] + [json.dumps(rec)] + lines[3:]

    root = _copy_split(bench, tmp_path, edit_manifest=rename)
    code, err = _run_main(root, bench / "regions.json", tmp_path, capsys)
    assert code == 2
    assert "manifest.jsonl:3" in err and "city 'XYZ' is not in region map" in err and "AAA, BBB" in err


def test_trainer_refuses_an_empty_split(bench, tmp_path, capsys):
    root = _copy_split(bench, tmp_path, edit_manifest=lambda lines: [], edit_labels=lambda lines: [])
    code, err = _run_main(root, bench / "regions.json", tmp_path, capsys)
    assert code == 2 and "split 'train' is empty" in err


def test_trainer_refuses_frames_without_labels(bench, tmp_path, capsys):
    root = _copy_split(bench, tmp_path, edit_labels=lambda lines: lines[1:])
    code, err = _run_main(root, bench / "regions.json", tmp_path, capsys)
    assert code == 2 and "no label in" in err and "manifest.jsonl:1" in err


def test_trainer_refuses_a_vocabulary_that_does_not_match_the_map(bench, tmp_path, capsys):
    raw = json.loads((bench / "regions.json").read_text())
    raw["vocabulary"] = [v for v in raw["vocabulary"] if v != "BBB-1"] + ["CCC-0"]
    bad = tmp_path / "regions.json"
    bad.write_text(json.dumps(raw))
    code, err = _run_main(bench / "bench", bad, tmp_path, capsys)
    assert code == 2
    assert "inconsistent vocabulary" in err and "BBB-1" in err


def test_trainer_refuses_a_map_of_another_schema(bench, tmp_path, capsys):
    raw = json.loads((bench / "regions.json").read_text())
    raw["schema"] = "anyd.regions/9"
    bad = tmp_path / "regions.json"
    bad.write_text(json.dumps(raw))
    code, err = _run_main(bench / "bench", bad, tmp_path, capsys)
    assert code == 2 and 'unknown schema "anyd.regions/9" (this build reads "anyd.regions/1")' in err


def test_bad_waypoints_name_the_record(bench, tmp_path):
    def truncate(lines):
        rec = json.loads(lines[0])
        rec["waypoints"]["left"] = rec["waypoints"]["left"][:4]
        return [json.dumps(rec)] + lines[1:]

    root = _copy_split(bench, tmp_path, edit_labels=truncate)
    with pytest.raises(DataError, match=r"waypoints\['left'\] must be 5 finite"):
        load_split(root, "train", RegionMap.load(bench / "regions.json"), (32, 56))


def test_region_dropout_still_learns_and_knows_the_city_level_id(bench, tmp_path):
    rmap = RegionMap.load(bench / "regions.json")
    assert rmap.city_levels() == {"AAA": 4, "BBB": 5}
    train(run_args(bench, tmp_path / "run", "--model", "anyd", "--epochs", "8", "--region-dropout", "0.3"))
    model, saved = load_checkpoint(tmp_path / "run")
    assert saved["args"]["region_dropout"] == 0.3
    val = load_split(bench / "bench", "val", rmap, (32, 56))
    rows = np.arange(len(val))
    truth = val.waypoints[rows, val.command]
    gps = np.linalg.norm(predict(model, val)[rows, val.command] - truth, axis=-1).mean()
    val.region = val.city_level.copy()
    city = np.linalg.norm(predict(model, val)[rows, val.command] - truth, axis=-1).mean()
    train_split = load_split(bench / "bench", "train", rmap, (32, 56))
    err_mean = np.linalg.norm(train_split.waypoints.mean(0)[val.command] - truth, axis=-1).mean()
    assert gps < 0.95 * err_mean and city < 0.95 * err_mean, (gps, city, err_mean)
    assert gps <= city * 1.05  # the neighbourhood is worth at least as much as the city alone


def test_region_dropout_needs_city_level_ids(bench, tmp_path, capsys):
    synthetic.write_region_map(tmp_path / "old.json", city_level=False)
    code = main(["--data", str(bench / "bench"), "--regions", str(tmp_path / "old.json"), "--out", str(tmp_path / "r"),
                 "--input-size", *SIZE, "--cache", "", "--region-dropout", "0.2", "--epochs", "1"])
    assert code == 2
    assert "has no city-level ids" in capsys.readouterr().err


def test_a_killed_run_resumes_to_the_same_result(bench, tmp_path):
    import os
    import signal
    import subprocess
    import time

    import torch

    args = ["--data", str(bench / "bench"), "--regions", str(bench / "regions.json"), "--input-size", *SIZE,
            "--batch", "8", "--cache", "", *BEFORE_THE_RECIPE, "--model", "anyd", "--epochs", "4", "--threads", "1",
            "--region-dropout", "0.2"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    whole = tmp_path / "whole"
    subprocess.run([sys.executable, "-m", "anyd_train.train", *args, "--out", str(whole)], env=env, check=True,
                   capture_output=True)
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "anyd_train.train", *args, "--out", str(cut)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (cut / "resume.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    state = torch.load(cut / "resume.pt", weights_only=False)
    assert 1 <= state["epoch"] < 4 and not (cut / "model.pt").exists(), state["epoch"]
    out = subprocess.run([sys.executable, "-m", "anyd_train.train", *args, "--out", str(cut)], env=env, check=True,
                         capture_output=True, text=True)
    assert f"resuming {cut} after epoch {state['epoch']}" in out.stderr
    a, b = torch.load(whole / "model.pt", weights_only=False), torch.load(cut / "model.pt", weights_only=False)
    assert a["epoch"] == b["epoch"] and a["val"] == b["val"]
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    assert (whole / "log.jsonl").read_text().count("\n") == (cut / "log.jsonl").read_text().count("\n") == 4
    assert not (cut / "resume.pt").exists()
    # a resume file of another run is refused, not silently continued
    (cut / "model.pt").unlink()
    torch.save({**state, "args": {**state["args"], "lr": 0.5}}, cut / "resume.pt")
    bad = subprocess.run([sys.executable, "-m", "anyd_train.train", *args, "--out", str(cut)], env=env,
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "is from another run" in bad.stderr


def test_patience_stops_a_plateaued_run(bench, tmp_path):
    ckpt = train(run_args(bench, tmp_path / "run", "--model", "planner", "--epochs", "30", "--lr", "0.0",
                          "--patience", "2"))
    # lr 0 never improves by 1% after epoch 1 (batch-norm statistics still move a little): epochs 2 and 3
    # are the patience, then it stops
    assert ckpt["epochs_run"] == 3 and ckpt["epoch"] <= 3
    assert ckpt["stopped_by"] == "patience"
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["stopped_by"] == "patience"


def test_neither_patience_nor_flat_stops_a_run_before_min_epochs(bench, tmp_path):
    """The recipe's ``min_epochs``: the plateau of the test above, which patience 2 stops after
    epoch 3, runs on to the floor and stops there."""
    ckpt = train(run_args(bench, tmp_path / "run", "--model", "planner", "--epochs", "30", "--lr", "0.0",
                          "--patience", "2", "--flat", "0.005", "--min-epochs", "6"))
    assert ckpt["epochs_run"] == 6 and ckpt["stopped_by"] == "patience"


def test_engine_doc_examples():
    import doctest

    from anyd_train import engine

    result = doctest.testmod(engine)
    assert result.attempted > 0 and result.failed == 0


_VALIDATE = Engine.validate
"""The engine's own validation, which ``_scripted`` wraps (a test may script twice)."""


def _scripted(monkeypatch, curve):
    """Make every epoch's validation ADE the next of ``curve`` (the training steps still run)."""
    from anyd_train import engine

    values = iter(curve)

    def validate(self):
        v = _VALIDATE(self)
        return {**v, "ade": next(values)}

    monkeypatch.setattr(engine.Engine, "validate", validate)


def test_patience_counts_from_the_last_1pct_improvement(bench, tmp_path, monkeypatch):
    """A curve falling 0.8 % an epoch never beats the epoch before by 1 %, but beats the last 1 %
    improvement every second epoch: still learning, so patience does not stop it (it did when the
    1 % was measured against the running best); it stops once three epochs add up to under 1 %."""
    curve = [1.0 * 0.992 ** k for k in range(8)] + [0.9445, 0.9440, 0.9436, 0.9432]
    _scripted(monkeypatch, curve)
    ckpt = train(run_args(bench, tmp_path / "run", "--model", "planner", "--epochs", "30", "--patience", "3"))
    # 1 % improvements at epochs 1, 3, 5, 7 (each on the one before); epochs 8–10 add up to under 1 %
    assert ckpt["epochs_run"] == 10 and ckpt["stopped_by"] == "patience"


def test_a_flat_curve_stops_the_run_and_the_cap_is_recorded(bench, tmp_path, monkeypatch):
    _scripted(monkeypatch, [1.0, 0.8, 0.7, 0.69, 0.688, 0.687, 0.6869, 0.9])
    ckpt = train(run_args(bench, tmp_path / "flat", "--model", "planner", "--epochs", "8", "--flat", "0.005"))
    # |0.6869 / 0.69 - 1| = 0.45 % over the last three epochs, at the best: flat after epoch 7
    assert ckpt["epochs_run"] == 7 and ckpt["stopped_by"] == "flat" and ckpt["epoch"] == 7
    log = [json.loads(line) for line in (tmp_path / "flat" / "log.jsonl").read_text().splitlines()]
    assert [r["val_ade"] for r in log][-1] == 0.6869
    _scripted(monkeypatch, [1.0, 0.9])
    capped = train(run_args(bench, tmp_path / "cap", "--model", "planner", "--epochs", "2"))
    assert capped["stopped_by"] == "epoch_cap" and capped["steps"] == 2 * (96 // 16)


def test_the_defaults_are_the_recipe():
    """A plain ``python -m anyd_train.train`` trains the recipe's run (Table 2's, run_all.sh's, the SSL
    loop's CL): its defaults are read from ``anyd_train.recipe``, not written again."""
    a = parse_args(["--data", "d", "--regions", "r", "--out", "o"])
    for k in ("epochs", "patience", "flat", "min_epochs", "region_dropout", "embedding_lr_scale", "lr", "batch", "momentum", "weight_decay",
              "geo_lr_scale", "clip", "bf16", "channels_last", "compile", "eval_batch"):
        assert getattr(a, k) == getattr(RECIPE, k), k
    # the embedding at its module's rate, the default before the recipe, is still reachable
    assert parse_args(["--data", "d", "--regions", "r", "--out", "o", "--embedding-lr-scale", "module"]).embedding_lr_scale is None
