"""`training/run_all.sh --small` (``anyd_train.table2``): Table 2 end to end at the test size, every
model over the seeds, as the SSL loop's hash-stamped steps.

What must hold at any size: every step's stamp and file exists, every model is trained and
reported with each seed, the report has the paired comparisons and every run's ``stopped_by``, a
rerun skips every step and rewrites the report byte for byte, a changed recipe changes the training
steps' stamps (so they run again), the runs are the SSL loop's CL command (either pipeline adopts
the other's), and run_all.sh passes its knobs on.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import pipeline_run, stamped_steps

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "training"))

SEEDS = "0,1"
"""Two seeds keep the test short; the default is the recipe's three."""


def _run_all(out: Path, *extra, env=None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO / "training"), **(env or {}))
    return subprocess.run(["bash", str(REPO / "training" / "run_all.sh"), "--small", "--out", str(out), "--seeds", SEEDS,
                           "--results", str(out / "results"), "--models-dir", str(out / "models"), *extra],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=1800)


@pytest.fixture(scope="module")
def t2(tmp_path_factory):
    return pipeline_run(tmp_path_factory, "table2", _run_all)


def test_every_model_is_trained_over_the_seeds_and_reported(t2):
    out, _ = t2
    names = [f"{m}-s{s}" for m in ("planner", "concat", "anyd") for s in (0, 1)]
    assert stamped_steps(out) == {
        "bench", "regions", "evaluate", "export", "evaluate-onnx", *(f"train-{n}" for n in names)}
    t = json.loads((out / "results" / "table2.json").read_text())
    assert list(t["models"]) == names
    by = t["summary"]["by_model"]
    assert list(by) == ["planner", "concat", "anyd"] and all(v["seeds"] == [0, 1] for v in by.values())
    for base in ("concat", "planner"):
        p = t["summary"]["paired"][f"anyd_vs_{base}"]
        assert p["seeds"] == [0, 1]
        assert p["differences"] == [round(t["models"][f"anyd-s{s}"]["test"]["ade"] - t["models"][f"{base}-s{s}"]["test"]["ade"], 4)
                                    for s in (0, 1)]
    conv = t["summary"]["convergence"]
    assert set(conv) == set(names) and all(c["stopped_by"] in ("patience", "flat", "epoch_cap") for c in conv.values())
    for n in names:  # the engine's own record, not a guess from the curve
        assert conv[n]["stopped_by"] == json.loads((out / "runs" / n / "metrics.json").read_text())["stopped_by"]
    assert t["wall_time"]["total_s"] > 0 and "train-anyd-s0" in t["wall_time"]["steps_s"]
    assert t["summary"]["ensemble"]["members"] == 2
    md = (out / "results" / "table2.md").read_text()
    assert "Paired over the seeds" in md and "| concat-s1 |" in md
    assert (out / "results" / "learning_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (out / "models").iterdir()) == ["anyd-seed0.onnx", "anyd-seed1.onnx", "ensemble.toml"]
    assert json.loads((out / "eval-onnx.json").read_text())["confidence"]["members"] == 2
    # the planner ignores the region: trained without region dropout
    import torch

    ckpt = torch.load(out / "runs" / "planner-s0" / "model.pt", weights_only=False)
    assert ckpt["args"]["region_dropout"] == 0 and ckpt["args"]["threads"] == 1


def test_a_rerun_skips_every_step_and_rewrites_the_report_byte_for_byte(t2):
    out, _ = t2
    before = (out / "results" / "table2.json").read_bytes(), (out / "results" / "table2.md").read_bytes()
    proc = _run_all(out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert ": running" not in proc.stderr, proc.stderr
    assert ((out / "results" / "table2.json").read_bytes(), (out / "results" / "table2.md").read_bytes()) == before


def test_a_changed_recipe_changes_the_training_stamps_and_the_runs_are_the_loops_cl(tmp_path, monkeypatch):
    """The training steps' stamps hold the arguments ``anyd_train.train`` resolves the command to, so
    a recipe value the command leaves to its defaults (the learning rate) re-runs the step; AnyD's
    command is the SSL loop's CL command, so the two pipelines adopt each other's runs."""
    import dataclasses

    from anyd_train import ssl, table2, train
    from anyd_train.recipe import DEFAULT

    seen = {}

    def fake_step(self, name, inputs, body, outputs):
        seen.setdefault(name, []).append(inputs)
        return {"outputs": {}}

    monkeypatch.setattr(table2.Table2, "step", fake_step)
    monkeypatch.setattr(ssl.Loop, "step", fake_step)
    t = table2.Table2(table2.parse_args(["--out", str(tmp_path / "t2")]))
    t.train("anyd-s0", "anyd", 0, {"outputs": {}}, {"outputs": {}})
    monkeypatch.setattr(train, "RECIPE", dataclasses.replace(DEFAULT, lr=DEFAULT.lr / 2))
    t.train("anyd-s0", "anyd", 0, {"outputs": {}}, {"outputs": {}})
    first, second = seen["train-anyd-s0"]
    assert first["args"]["lr"] == DEFAULT.lr and second["args"]["lr"] == DEFAULT.lr / 2
    monkeypatch.setattr(train, "RECIPE", DEFAULT)
    ssl.Loop(ssl.parse_args(["--out", str(tmp_path / "ssl"), "--anyd", "/bin/true"])).cl(0, {"outputs": {}}, {"outputs": {}})
    assert seen["cl-s0"][0]["args"] == first["args"]
    assert first["args"]["epochs"] == DEFAULT.epochs and first["args"]["flat"] == DEFAULT.flat


def test_run_all_passes_its_knobs_and_records_them(tmp_path):
    env = dict(os.environ, PY="echo", EPOCHS="1", FRAMES="3000", SKIP_EXPORT="1", TRAIN_EXTRA="--geo-residual image")
    proc = subprocess.run(["bash", str(REPO / "training" / "run_all.sh"), "--seeds", "0"], cwd=REPO, env=env,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.strip()
    for piece in ("-m anyd_train.table2", "--epochs 1", "--frames 3000", "--no-export", "--train-extra=--geo-residual image",
                  "--seeds 0", r"--command FRAMES=3000 EPOCHS=1 SKIP_EXPORT=1 TRAIN_EXTRA=--geo-residual\ image "
                  "training/run_all.sh --seeds 0"):
        assert piece in line, (piece, line)
