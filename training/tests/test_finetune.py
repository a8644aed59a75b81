"""`anyd_train.finetune`'s full budget (``--epochs``, ``--augment``): the schedule, the best epoch,
the augmentation that keeps the labels, and a resumed run that ends with the same weights."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train import finetune, synthetic  # noqa: E402
from anyd_train.train import main as train_main  # noqa: E402

SIZE = ["40", "70"]


@pytest.fixture(scope="module")
def cl(tmp_path_factory):
    root = tmp_path_factory.mktemp("ft")
    synthetic.write_region_map(root / "regions.json")
    synthetic.write_benchmark(root / "bench", n_train=96, n_eval=32)
    assert train_main(["--data", str(root / "bench"), "--regions", str(root / "regions.json"), "--out", str(root / "cl"),
                       "--input-size", *SIZE, "--batch", "16", "--cache", "", "--epochs", "1", "--threads", "1",
                       "--region-dropout", "0.2"]) == 0
    return root


def _args(root, out, *extra):
    return finetune.parse_args(["--init", str(root / "cl"), "--data", str(root / "bench"), "--regions",
                                str(root / "regions.json"), "--out", str(out), "--batch", "16", "--cache", "",
                                "--lr", "0.01", *extra])


def test_augmentation_moves_pixels_not_shapes_and_is_seeded():
    x = torch.rand(6, 3, 48, 80)
    a = finetune.augment(x, np.random.default_rng(1))
    b = finetune.augment(x, np.random.default_rng(1))
    assert torch.equal(a, b) and a.shape == x.shape and 0.0 <= a.min() and a.max() <= 1.0
    assert (a - x).abs().mean() > 0.01
    # no flip: a frame whose left half is bright keeps its left half brighter
    y = torch.zeros(8, 3, 48, 80)
    y[..., :40] = 0.8
    z = finetune.augment(y, np.random.default_rng(2))
    assert (z[..., :30].mean((1, 2, 3)) > z[..., 50:].mean((1, 2, 3))).all()


def test_full_budget_keeps_the_best_epoch_and_records_the_curve(cl, tmp_path):
    ckpt = finetune.finetune(_args(cl, tmp_path / "full", "--epochs", "3", "--augment"))
    ft = ckpt["finetune"]
    assert ft["epochs"] == 3 and ft["epochs_run"] == 3 and len(ft["val_curve"]) == 3
    assert ft["val_curve"][ft["best_epoch"] - 1] == pytest.approx(ckpt["val"]["ade"])
    assert ckpt["val"]["ade"] == min(ft["val_curve"])
    assert ft["steps"] == 3 * (96 // 16) and ft["augment"] == finetune.AUGMENT
    assert ft["last_epoch_change"] == pytest.approx(ft["val_curve"][2] / ft["val_curve"][1] - 1.0)
    log = [json.loads(line) for line in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2, 3]
    assert not (tmp_path / "full" / "resume.pt").exists()
    metrics = json.loads((tmp_path / "full" / "metrics.json").read_text())
    assert metrics["best_epoch"] == ft["best_epoch"] and metrics["pseudo_labels"] == 0


def test_an_interrupted_full_budget_run_resumes_to_the_same_weights(cl, tmp_path, monkeypatch):
    whole = finetune.finetune(_args(cl, tmp_path / "whole", "--epochs", "3", "--augment"))
    calls = {"n": 0}
    real = finetune.metrics.summary

    def dies_in_epoch_two(*a, **k):  # call 1: before training, 2: epoch 1, 3: epoch 2
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt("killed")
        return real(*a, **k)

    monkeypatch.setattr(finetune.metrics, "summary", dies_in_epoch_two)
    with pytest.raises(KeyboardInterrupt):
        finetune.finetune(_args(cl, tmp_path / "cut", "--epochs", "3", "--augment"))
    monkeypatch.setattr(finetune.metrics, "summary", real)
    assert torch.load(tmp_path / "cut" / "resume.pt", weights_only=False)["epoch"] == 1
    with pytest.raises(finetune.DataError, match="another run"):
        finetune.finetune(_args(cl, tmp_path / "cut", "--epochs", "4", "--augment"))
    again = finetune.finetune(_args(cl, tmp_path / "cut", "--epochs", "3", "--augment"))
    assert again["finetune"]["val_curve"] == whole["finetune"]["val_curve"]
    for k, v in whole["state_dict"].items():
        assert torch.equal(v, again["state_dict"][k]), k


def test_the_fixed_step_recipe_has_no_epochs(cl, tmp_path):
    ckpt = finetune.finetune(_args(cl, tmp_path / "steps", "--steps", "4"))
    ft = ckpt["finetune"]
    assert ft["steps"] == 4 and ft["epochs"] == 0 and ft["val_curve"] == [] and ft["augment"] is None
    assert not (tmp_path / "steps" / "log.jsonl").exists()


def _fake_pool(n: int):
    """A pseudo-labelled set of ``n`` frames in place of decoded clips: every branch labelled."""
    rng = np.random.default_rng(7)

    def load(pseudo_dir, pool_dir, which, size, cache_dir=None):
        return finetune.PseudoSet([f"clip#{i}" for i in range(n)], ["PIT"] * n,
                                  rng.integers(0, 255, (n, 3, *size), dtype=np.uint8), np.zeros(n, np.int64),
                                  np.full(n, 5.0, np.float32), np.zeros(n, np.int64),
                                  rng.normal(0, 1, (n, 3, finetune.N_WAYPOINTS, 2)).astype(np.float32),
                                  np.ones((n, 3), np.float32), f"fake-{which}")

    return load


def _training_inputs(monkeypatch, args) -> list[torch.Tensor]:
    """The image batches the model is trained on (not the validation passes)."""
    seen: list[torch.Tensor] = []
    real = finetune.load_checkpoint

    def load_with_hook(path):
        model, init = real(path)
        model.register_forward_pre_hook(lambda m, inputs: seen.append(inputs[0].clone()) if m.training else None)
        return model, init

    monkeypatch.setattr(finetune, "load_checkpoint", load_with_hook)
    finetune.finetune(args)
    monkeypatch.setattr(finetune, "load_checkpoint", real)
    return seen


def test_added_pseudo_labels_leave_the_controls_batches_as_they_were(cl, tmp_path, monkeypatch):
    control = _training_inputs(monkeypatch, _args(cl, tmp_path / "control", "--epochs", "1", "--augment"))
    monkeypatch.setattr(finetune, "load_pseudo", _fake_pool(10))
    pseudo = ["--pseudo", str(tmp_path / "labels"), "--pool", str(tmp_path / "clips")]
    added = _training_inputs(monkeypatch, _args(cl, tmp_path / "added", "--epochs", "1", "--augment", *pseudo,
                                                "--pseudo-added", "5"))
    assert len(control) == len(added) == 96 // 16
    for c, a in zip(control, added):
        assert c.shape[0] == 16 and a.shape[0] == 16 + 5
        assert torch.equal(a[:16], c)  # the control's frames, region dropout and augmentation
    metrics = json.loads((tmp_path / "added" / "metrics.json").read_text())
    assert metrics["pseudo_added"] == 5 and metrics["labelled_per_step"] == 16
    assert metrics["pseudo_share"] == pytest.approx(5 / 21)
    # the share recipe, by contrast, takes its pseudo-labelled frames out of the batch
    shared = _training_inputs(monkeypatch, _args(cl, tmp_path / "shared", "--epochs", "1", *pseudo,
                                                 "--pseudo-share", "0.25"))
    assert all(b.shape[0] == 16 for b in shared)
    assert json.loads((tmp_path / "shared" / "metrics.json").read_text())["labelled_per_step"] == 12


def test_pseudo_share_and_pseudo_added_exclude_each_other(cl, tmp_path):
    with pytest.raises(finetune.DataError, match="exclude each other"):
        finetune.finetune(_args(cl, tmp_path / "x", "--pseudo-share", "0.5", "--pseudo-added", "4"))
    with pytest.raises(finetune.DataError, match="--pseudo-added must be >= 0"):
        finetune.finetune(_args(cl, tmp_path / "x", "--pseudo-added", "-1"))
