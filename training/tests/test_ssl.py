"""`python -m anyd_train.ssl --small`: the semi-supervised loop end to end at the test size, with the
real `anyd` binary (pseudo-labelling, calibration) and real training.

What must hold at any size: every step's files exist and parse, counts agree from step to step,
no pool frame is lost or labelled twice, the calibrated threshold reaches the ensemble's
ensemble.toml and becomes the pool run's filter, a rerun skips every step and rewrites the
report byte for byte, and a step redone after a "kill" gives the same bytes.

Needs the `anyd` binary: $ANYD_BIN, else the newer of target/debug/anyd and target/release/anyd.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from conftest import anyd_binary as _anyd
from conftest import pipeline_run, stamped_steps

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "training"))

from anyd_train.recipe import SIZES  # noqa: E402
from anyd_train.ssl_names import matched_runs, model_name, plan  # noqa: E402

STUDENTS = "paper,full"
"""The fixture's students (the default, paper,round2, is asserted by name below; round2 is added to a
finished loop in its own test)."""
MODELS = [model_name(*m) for m in plan(STUDENTS.split(","), ["city", "gps"])] + matched_runs(STUDENTS.split(","))


def _ssl(out: Path, *extra) -> subprocess.CompletedProcess:
    if "--students" not in extra:
        extra = ("--students", STUDENTS, *extra)
    env = dict(os.environ, PYTHONPATH=str(REPO / "training"))
    return subprocess.run([sys.executable, "-m", "anyd_train.ssl", "--small", "--out", str(out), "--anyd", str(_anyd()),
                           *extra], env=env, capture_output=True, text=True, timeout=1200)


def _jsonl(p: Path) -> list[dict]:
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    return pipeline_run(tmp_path_factory, "ssl", _ssl)


def test_every_step_writes_its_files_and_the_report_is_complete(loop):
    out, proc = loop
    expected = {"bench", "pool", "regions", "export", "calibrate", "pseudolabel", "calibrate-gps", "pseudolabel-gps",
                "evaluate", "evaluate-teachers", *(f"cl-s{s}" for s in range(3)),
                *(f"ft-{m}-s{s}" for m in MODELS for s in range(3))}
    assert stamped_steps(out) == expected
    assert {"ssl-filtered", "ssl-unfiltered", "cl-continued", "ssl-filtered-gps", "full-ssl-filtered",
            "full-cl-continued", "full-ssl-filtered-gps"} <= set(MODELS)
    res = out / "results"
    for f in ("ssl.json", "ssl.md", "ssl_cities.png", "ssl_risk_coverage.png", "ssl_kept.png"):
        assert (res / f).is_file() and (res / f).stat().st_size > 0, f
    r = json.loads((res / "ssl.json").read_text())
    assert r["schema"] == "anyd.ssl-report/1"
    for m in ("cl", "cl-continued", "ssl-unfiltered", "ssl-filtered"):
        t = r["test"]["gps"]["models"][m]
        assert len(t["ade_per_seed"]) == 3 and all(v > 0 for v in t["ade_per_seed"])
        assert set(t["cities"]) == {"PIT", "SGP", "MTV"}
    # steps ran two side by side: the run's wall time is between the longest step and their sum
    steps_s = r["wall_time"]["steps_s"].values()
    assert max(steps_s) <= r["wall_time"]["total_s"] <= sum(steps_s) + 1e-6
    assert "SSL-filtered" in (res / "ssl.md").read_text()
    assert (res / "ssl_cities.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # both students and both pools beside the main table, which is the best student's (by validation)
    assert r["setting"]["conditions"] == "same" and r["benchmark"]["conditions"] == "same"
    best = r["best_student"]
    vals = best["val_ade_ssl_filtered"]
    assert set(vals) == {"paper", "full"} and best["name"] == min(vals, key=vals.get)
    assert r["test"] == r["students"][best["name"]]["pools"]["city"]["test"]
    for st in ("paper", "full"):
        for pool in ("city", "gps"):
            t = r["students"][st]["pools"][pool]["test"]["gps"]["models"]
            assert {"cl", "cl-continued", "ssl-filtered"} <= set(t), (st, pool)
            assert t["ssl-filtered"]["run"] == model_name(st, pool, "ssl-filtered")
    assert r["students"]["full"]["pools"]["city"]["test"]["gps"]["models"]["cl-continued"]["run"] == "full-cl-continued"
    assert r["pseudo_labels_gps"]["labels"] == 3 * r["pseudo_labels_gps"]["frames"]


def test_the_report_compares_ssl_filtered_with_the_compute_matched_control_and_the_teacher(loop):
    """``test.gps.models["cl-matched"]`` per city, ``teacher.test_ade`` (the teacher's seeds' averaged
    prediction on the test split, with GPS, per city), and SSL-filtered against both."""
    out, _ = loop
    r = json.loads((out / "results" / "ssl.json").read_text())
    best = r["best_student"]["name"]
    matched = r["test"]["gps"]["models"]["cl-matched"]
    assert matched["run"] == model_name(best, None, "cl-matched")  # paper: its own control, cl-continued
    assert set(matched["cities"]) == {"PIT", "SGP", "MTV"} and len(matched["ade_per_seed"]) == 3
    teacher = r["teacher"]
    assert teacher["name"] == "cl" and teacher["runs"] == ["cl-s0", "cl-s1", "cl-s2"]
    ens = json.loads((out / "eval-teacher-cl-gps.json").read_text())["confidence"]["ensemble"]
    assert teacher["test_ade"] == ens["ade"] and set(teacher["cities"]) == {"PIT", "SGP", "MTV"}
    assert teacher["cities"]["SGP"]["ade"] == ens["cities"]["SGP"]["ade"] and teacher["city_only"]["test_ade"] > 0
    ssl = r["test"]["gps"]["models"]["ssl-filtered"]
    for k, control in (("cl-matched", matched["ade"]), ("teacher", teacher["test_ade"])):
        c = r["controls"][k]
        assert c["gain"] == pytest.approx(1 - ssl["ade"] / control)
        assert c["per_city_gain"]["MTV"] == pytest.approx(
            1 - ssl["cities"]["MTV"]["ade"] / (teacher["cities"] if k == "teacher" else matched["cities"])["MTV"]["ade"])
    assert r["targets"]["ssl_filtered_beats_teacher"] == (r["controls"]["teacher"]["gain"] > 0)
    assert r["targets"]["ssl_filtered_ge_10pct_vs_cl_matched"] == (r["controls"]["cl-matched"]["gain"] >= 0.10)
    md = (out / "results" / "ssl.md").read_text()
    assert "compute-matched" in md and "Teacher ensemble" in md
    # the full student's matched control: CL + as many steps as the student's own run (CL taught it)
    full = r["students"]["full"]["pools"]["city"]
    assert full["runs"]["cl-matched"] == "full-cl-matched"
    for s, row in full["matched_steps"].items():
        assert row["control_total"] == row["lineage_total"] and set(row["lineage"]) == {"cl", "student"}, s
    student = json.loads((out / "runs" / "full-ssl-filtered-s0" / "metrics.json").read_text())
    control = json.loads((out / "runs" / "full-cl-matched-s0" / "metrics.json").read_text())
    assert control["epochs_run"] == control["epochs"] == student["epochs_run"] and control["pseudo_labels"] == 0
    assert control["augment"] and control["patience"] == 0 and control["flat"] == 0


def test_no_pool_frame_is_lost_or_labelled_twice(loop):
    out, _ = loop
    pool = json.loads((out / "pool" / "pool.json").read_text())
    truth_ids = [r["id"] for r in _jsonl(out / "pool" / "truth.jsonl")]
    assert len(truth_ids) == len(set(truth_ids)) == sum(pool["counts"].values())
    ds = json.loads((out / "bench" / "dataset.json").read_text())
    factor = SIZES["small"].pool_factor
    assert sum(pool["counts"].values()) == round(factor * sum(ds["counts"]["train"].values()))
    manifest = _jsonl(out / "pool" / "manifest.jsonl")
    assert all("lat" not in m and "lon" not in m for m in manifest), "the default pool has no GPS"
    kept, rejected = _jsonl(out / "pseudo" / "labels.jsonl"), _jsonl(out / "pseudo" / "rejected.jsonl")
    failed = _jsonl(out / "pseudo" / "failed.jsonl")
    assert failed == []
    pairs = [(r["id"], r["command"]) for r in kept + rejected]
    assert len(pairs) == len(set(pairs)) == 3 * len(truth_ids)
    assert {p[0] for p in pairs} == set(truth_ids)
    assert all(r["region_source"] == "city" for r in kept + rejected), "clips without GPS get the city-level id"
    summary = json.loads((out / "pseudo" / "summary.json").read_text())
    assert (summary["frames"], summary["kept"], summary["rejected"]) == (len(truth_ids), len(kept), len(rejected))
    r = json.loads((out / "results" / "ssl.json").read_text())
    assert r["pseudo_labels"]["kept"] == len(kept)
    assert sum(v["kept"] for v in r["pseudo_labels"]["by_city"].values()) == len(kept)


def test_the_calibrated_threshold_is_the_ensembles_default_filter(loop):
    out, _ = loop
    with (out / "models" / "ensemble.toml").open("rb") as f:
        ens = tomllib.load(f)
    cal = json.loads((out / "calib" / "calibrated" / "summary.json").read_text())
    assert ens["calibration"]["max_variance"] == pytest.approx(cal["threshold"])
    assert ens["calibration"]["target_ade"] == cal["filter"]["calibrate"]["target_ade"]
    assert "without GPS" in ens["calibration"]["source"]
    summary = json.loads((out / "pseudo" / "summary.json").read_text())
    assert summary["filter"] == {"max_variance": pytest.approx(cal["threshold"])}
    assert summary["ensemble_calibration"]["max_variance"] == pytest.approx(cal["threshold"])
    # the retrained models saw exactly the labels the filter decided on
    ft = {v: json.loads((out / "runs" / f"{v}-s0" / "metrics.json").read_text()) for v in ("ssl-filtered", "ssl-unfiltered")}
    assert ft["ssl-filtered"]["pseudo_labels"] == summary["kept"]
    assert ft["ssl-unfiltered"]["pseudo_labels"] == summary["labels"]
    assert json.loads((out / "runs" / "cl-continued-s0" / "metrics.json").read_text())["pseudo_labels"] == 0


def test_the_gps_pool_is_labelled_on_the_neighbourhoods_with_its_own_threshold(loop):
    out, _ = loop
    cal = json.loads((out / "calib-gps" / "calibrated" / "summary.json").read_text())
    summary = json.loads((out / "pseudo-gps" / "summary.json").read_text())
    assert summary["filter"] == {"max_variance": pytest.approx(cal["threshold"], rel=1e-6)}
    kept, rejected = _jsonl(out / "pseudo-gps" / "labels.jsonl"), _jsonl(out / "pseudo-gps" / "rejected.jsonl")
    truth_ids = {r["id"] for r in _jsonl(out / "pool" / "truth.jsonl")}
    assert {r["id"] for r in kept + rejected} == truth_ids and len(kept) + len(rejected) == 3 * len(truth_ids)
    assert all(r["region_source"] == "gps" for r in kept + rejected)
    # the ensemble's default filter is still the city pool's
    with (out / "models" / "ensemble.toml").open("rb") as f:
        ens = tomllib.load(f)
    city_cal = json.loads((out / "calib" / "calibrated" / "summary.json").read_text())
    assert ens["calibration"]["max_variance"] == pytest.approx(city_cal["threshold"])
    ft = json.loads((out / "runs" / "ssl-filtered-gps-s0" / "metrics.json").read_text())
    assert ft["pseudo_labels"] == summary["kept"] and ft["pseudo"].endswith("pseudo-gps")


def test_the_full_budget_students_are_augmented_and_keep_their_best_epoch(loop):
    out, _ = loop
    for name in ("full-ssl-filtered", "full-cl-continued", "full-ssl-filtered-gps"):
        mt = json.loads((out / "runs" / f"{name}-s0" / "metrics.json").read_text())
        assert mt["epochs"] == SIZES["small"].epochs and mt["augment"] and mt["best_epoch"] >= 1, name
        assert mt["lr"] == 0.02 and len(mt["val_curve"]) == mt["epochs_run"]
        assert not (out / "runs" / f"{name}-s0" / "resume.pt").exists()
    kept = json.loads((out / "pseudo" / "summary.json").read_text())["kept"]
    assert json.loads((out / "runs" / "full-ssl-filtered-s0" / "metrics.json").read_text())["pseudo_labels"] == kept
    assert json.loads((out / "runs" / "full-cl-continued-s0" / "metrics.json").read_text())["pseudo_labels"] == 0


def test_a_rerun_skips_every_step_and_a_redone_step_gives_the_same_bytes(loop):
    out, _ = loop
    report = (out / "results" / "ssl.json").read_bytes()
    proc = _ssl(out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "running" not in proc.stderr, proc.stderr
    assert (out / "results" / "ssl.json").read_bytes() == report
    # "kill" two steps: their outputs half there, no stamp
    labels = (out / "pseudo" / "labels.jsonl").read_bytes()
    evaluation = (out / "eval-test-gps.json").read_bytes()
    (out / "steps" / "pseudolabel.json").unlink()
    (out / "pseudo" / "labels.jsonl").unlink()
    model_stamp = json.loads((out / "steps" / "ft-ssl-filtered-s1.json").read_text())["outputs"]
    (out / "steps" / "ft-ssl-filtered-s1.json").unlink()
    shutil.rmtree(out / "runs" / "ssl-filtered-s1")
    proc = _ssl(out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "pseudolabel: running" in proc.stderr and "ft-ssl-filtered-s1: running" in proc.stderr
    assert "cl-s0: inputs unchanged, skipped" in proc.stderr
    assert (out / "pseudo" / "labels.jsonl").read_bytes() == labels
    assert json.loads((out / "steps" / "ft-ssl-filtered-s1.json").read_text())["outputs"] == model_stamp
    assert (out / "eval-test-gps.json").read_bytes() == evaluation


def test_a_forked_step_trains_the_same_weights_as_its_command_run_by_hand(loop, tmp_path):
    """The loop forks its Python steps from a process that imported torch once (preload.py); the
    command line its log begins with, run in a fresh interpreter, gives the same weights."""
    import torch

    out, _ = loop
    log = out / "runs" / "ssl-filtered-s0.log"
    cmd = log.read_text().splitlines()[0]
    argv = cmd[2:].split(" ")
    assert cmd.startswith("$ ") and argv[1:3] == ["-m", "anyd_train.finetune"], cmd
    argv[argv.index("--out") + 1] = str(tmp_path / "by-hand")
    env = dict(os.environ, PYTHONPATH=str(REPO / "training"))
    proc = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    forked = torch.load(out / "runs" / "ssl-filtered-s0" / "model.pt", map_location="cpu", weights_only=False)
    by_hand = torch.load(tmp_path / "by-hand" / "model.pt", map_location="cpu", weights_only=False)
    assert forked["state_dict"].keys() == by_hand["state_dict"].keys()
    for k, v in forked["state_dict"].items():
        assert torch.equal(v, by_hand["state_dict"][k]), k


def test_the_conditions_reach_the_generator_only_when_not_same(tmp_path, monkeypatch):
    """``--conditions fleet-web`` is passed to the benchmark and the pool; ``same`` keeps the loop's
    first commands (and so the stamps of a same-distribution run made before the flag)."""
    from anyd_train import ssl

    seen = {}

    def fake_step(self, name, inputs, body, outputs):
        seen[(self.a.conditions, name)] = inputs["cmd"]
        return {"outputs": {}}

    monkeypatch.setattr(ssl.Loop, "step", fake_step)
    for cond in ("same", "fleet-web"):
        a = ssl.parse_args(["--out", str(tmp_path / cond), "--conditions", cond, "--anyd", "/bin/true"])
        loop = ssl.Loop(a)
        (loop.out / "bench").mkdir(parents=True)
        (loop.out / "bench" / "dataset.json").write_text(json.dumps({"counts": {"train": {"PIT": 10}}, "cities": ["PIT"]}))
        loop.bench()
        loop.pool({})
    bench = tmp_path / "same" / "bench"
    assert seen[("same", "bench")] == ["-m", "anyd_bench.generate", "--out", str(bench), "--frames", "30000", "--seed",
                                       "0", "--videos-per-city", "0", "--variant", "hidden", "--overwrite"]
    assert "--conditions" not in seen[("same", "pool")]
    for step in ("bench", "pool"):
        cmd = seen[("fleet-web", step)]
        assert cmd[cmd.index("--conditions") + 1] == "fleet-web", step
    assert ssl.parse_args(["--conditions", "fleet-web"]).out.endswith(".anyd/ssl-fleet-web")
    assert ssl.parse_args([]).out.endswith(".anyd/ssl")
    assert ssl.parse_args([]).students == ["paper", "round2"]  # the default loop (README, issue 22)
    # a benchmark is reused only under its own conditions
    ds = tmp_path / "dataset.json"
    base = {"generator": ssl._generator_version(), "seed": 0, "frames": 30000, "variant": "hidden",
            "videos": {"per_city": 0}, "layout": "splits"}
    ds.write_text(json.dumps(base))
    same, fw = ssl.parse_args([]), ssl.parse_args(["--conditions", "fleet-web"])
    assert ssl._same_benchmark(ds, SIZES["default"], same) and not ssl._same_benchmark(ds, SIZES["default"], fw)
    ds.write_text(json.dumps({**base, "conditions": {"name": "fleet-web"}}))
    assert ssl._same_benchmark(ds, SIZES["default"], fw) and not ssl._same_benchmark(ds, SIZES["default"], same)
    with pytest.raises(SystemExit):
        ssl.parse_args(["--pools", "gps"])


def test_the_added_student_trains_beside_the_shared_control(loop):
    """``--students ...,full-added`` on a finished loop: only its SSL models are trained (the control
    is ``full-cl-continued``, already there), with ``natural_added`` frames added to 64 labelled."""
    from anyd_train.ssl import natural_added

    out, _ = loop
    proc = _ssl(out, "--students", "paper,full,full-added")
    assert proc.returncode == 0, proc.stderr[-4000:]
    for s in range(3):
        assert f"ft-full-cl-continued-s{s}: inputs unchanged, skipped" in proc.stderr
        assert f"ft-full-added-ssl-filtered-s{s}: running" in proc.stderr
    kept = {r["id"] for r in _jsonl(out / "pseudo" / "labels.jsonl")}
    train = len(_jsonl(out / "bench" / "train" / "manifest.jsonl"))
    for variant in ("ssl-filtered", "ssl-unfiltered"):
        m = json.loads((out / "runs" / f"full-added-{variant}-s0" / "metrics.json").read_text())
        assert m["pseudo_added"] == natural_added(64, len(kept), train) and m["labelled_per_step"] == 64
        assert m["labels"] == ("kept" if variant == "ssl-filtered" else "all") and m["augment"]
        control = json.loads((out / "runs" / "full-cl-continued-s0" / "metrics.json").read_text())
        assert m["labelled_per_step"] == control["labelled_per_step"] == control["batch"]  # the control's batch
    r = json.loads((out / "results" / "ssl.json").read_text())
    block = r["students"]["full-added"]["pools"]
    assert set(block) == {"city"} and block["city"]["runs"]["cl-continued"] == "full-cl-continued"
    assert block["city"]["test"]["gps"]["models"]["cl-continued"] == \
        r["students"]["full"]["pools"]["city"]["test"]["gps"]["models"]["cl-continued"]


def test_the_second_round_is_taught_by_the_full_control(loop):
    """``--students ...,round2`` on a finished loop: the control's three seeds are exported as the
    second teacher, calibrated and run on the pool as CL's ensemble was, and each CL seed is
    retrained on those labels with full-added's recipe; the control itself is not trained again."""
    import tomllib

    from anyd_train.ssl import natural_added

    out, _ = loop
    proc = _ssl(out, "--students", "paper,full,round2")
    assert proc.returncode == 0, proc.stderr[-4000:]
    for step in ("export-round2", "calibrate-round2", "pseudolabel-round2"):
        assert f"{step}: running" in proc.stderr
    for s in range(3):
        assert f"ft-full-cl-continued-s{s}: inputs unchanged, skipped" in proc.stderr
        assert f"ft-round2-ssl-filtered-s{s}: running" in proc.stderr
    # the teacher's members are the control's seeds: their validation ADE travels in the ONNX metadata
    import onnx

    toml = tomllib.loads((out / "models-round2" / "ensemble.toml").read_text())
    threshold = json.loads((out / "calib-round2" / "calibrated" / "summary.json").read_text())["threshold"]
    assert toml["calibration"]["max_variance"] == pytest.approx(threshold, rel=1e-6)
    for s in range(3):
        meta = {p.key: p.value for p in onnx.load(out / "models-round2" / f"anyd-seed{s}.onnx").metadata_props}
        control = json.loads((out / "runs" / f"full-cl-continued-s{s}" / "metrics.json").read_text())
        assert meta["anyd.val_ade"] == f"{control['val']['ade']:.4f}"
    kept = {r["id"] for r in _jsonl(out / "pseudo-round2" / "labels.jsonl")}
    assert kept != {r["id"] for r in _jsonl(out / "pseudo" / "labels.jsonl")}  # another teacher, other labels
    train = len(_jsonl(out / "bench" / "train" / "manifest.jsonl"))
    m = json.loads((out / "runs" / "round2-ssl-filtered-s0" / "metrics.json").read_text())
    assert m["pseudo"] == str(out / "pseudo-round2") and m["labels"] == "kept" and m["augment"]
    assert m["pseudo_added"] == natural_added(64, len(kept), train) and m["labelled_per_step"] == 64
    r = json.loads((out / "results" / "ssl.json").read_text())
    block = r["students"]["round2"]["pools"]
    assert set(block) == {"city"} and block["city"]["teacher"] == "full-cl-continued"
    assert block["city"]["runs"]["cl-continued"] == "full-cl-continued"
    assert r["pseudo_labels_round2"]["kept_frames"] == len(kept)
    assert "The second teacher" in (out / "results" / "ssl.md").read_text()
    # round2's compute-matched control: CL + the teacher's retraining + the student's, each counted once
    assert block["city"]["runs"]["cl-matched"] == "round2-cl-matched"
    for s in range(3):
        teacher = json.loads((out / "runs" / f"full-cl-continued-s{s}" / "metrics.json").read_text())
        student = json.loads((out / "runs" / f"round2-ssl-filtered-s{s}" / "metrics.json").read_text())
        control = json.loads((out / "runs" / f"round2-cl-matched-s{s}" / "metrics.json").read_text())
        assert control["epochs_run"] == teacher["epochs_run"] + student["epochs_run"]
        assert control["steps"] == teacher["steps"] + student["steps"]
        row = block["city"]["matched_steps"][str(s)]
        assert set(row["lineage"]) == {"cl", "teacher", "student"} and row["control_total"] == row["lineage_total"]
    assert block["city"]["teacher_test"]["run"] == "full-cl-continued"
    assert (out / "eval-teacher-full-cl-continued-gps.json").is_file()


def test_the_loop_reads_the_recipe_and_a_changed_recipe_re_runs_cl(tmp_path, monkeypatch):
    """The loop's defaults are the recipe's (``anyd_train.recipe``), and CL's stamp holds the arguments
    ``anyd_train.train`` resolves its command to: a recipe value the command leaves to train.py's
    defaults (here the learning rate) still changes the stamp, so the step runs again."""
    import dataclasses

    from anyd_train import ssl, train
    from anyd_train.recipe import DEFAULT, SMALL

    a, small = ssl.parse_args([]), ssl.parse_args(["--small"])
    assert (a.region_dropout, a.full_lr, a.lr, a.steps, a.pseudo_share, a.target_ratio, a.full_epochs) == \
        (DEFAULT.region_dropout, DEFAULT.lr, DEFAULT.ft_lr, DEFAULT.steps, DEFAULT.pseudo_share, DEFAULT.target_ratio,
         DEFAULT.epochs)
    assert (small.steps, small.full_epochs, small.full_patience) == (SMALL.steps, SMALL.epochs, SMALL.patience)
    seen = []
    monkeypatch.setattr(ssl.Loop, "step", lambda self, name, inputs, body, outputs: seen.append(inputs) or {})
    loop = ssl.Loop(ssl.parse_args(["--out", str(tmp_path), "--anyd", "/bin/true"]))
    loop.cl(0, {"outputs": {}}, {"outputs": {}})
    monkeypatch.setattr(train, "RECIPE", dataclasses.replace(DEFAULT, lr=DEFAULT.lr / 2))
    loop.cl(0, {"outputs": {}}, {"outputs": {}})
    assert seen[0]["args"]["lr"] == DEFAULT.lr and seen[1]["args"]["lr"] == DEFAULT.lr / 2
    assert (seen[0]["args"]["epochs"], seen[0]["args"]["embedding_lr_scale"]) == (DEFAULT.epochs, DEFAULT.embedding_lr_scale)
    assert "out" not in seen[0]["args"] and "threads" not in seen[0]["args"]
