"""`anyd_train.report` (results/table2.json, table2.md) on synthetic runs and evaluations: every
Table 2 model over its seeds (mean, spread, seeds), AnyD against concat and the planner as paired
differences over the seeds, verdicts worded from the numbers (concat better: the table says so),
the summary keys the README and older readers use, and each run's convergence (``stopped_by``).
No training here: the runs are files written by the test.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train import report  # noqa: E402

CITIES = ("MTV", "PIT", "SGP")
TRAIN = {"MTV": 16, "PIT": 300, "SGP": 30}
# the measured seeds (test ADE with GPS): AnyD 0.442 / 0.388 / 0.467, concat 0.446 / 0.388 / 0.405
ADE = {"anyd": (0.442, 0.388, 0.467), "concat": (0.446, 0.388, 0.405), "planner": (0.629, 0.640, 0.618)}
KEYS_BEFORE = {"anyd_ade_mean", "anyd_ade_seeds", "anyd_ade_spread", "anyd_ade_std", "planner_ade", "anyd_over_planner",
               "concat_ade", "anyd_over_concat", "anyd_city_only_ade_mean", "city_only_over_gps",
               "anyd_city_only_over_planner", "low_shot", "ensemble", "ensemble_city_only", "convergence"}
"""``table2.json``'s summary keys before 3-seed baselines (the README and the committed report's readers)."""


def _summary(ade: float, city_offset: float = 0.0) -> dict:
    # balanced = mean of the cities: make the cities average to ``ade``
    cities = {c: {"ade": ade + d + city_offset, "fde": 2 * (ade + d), "frames": 10} for c, d in zip(CITIES, (-0.1, 0.0, 0.1))}
    return {"ade": ade + city_offset, "fde": 2 * ade, "cities": cities}


def _write_run(runs: Path, name: str, curve: list[float], stopped_by: str | None) -> None:
    d = runs / name
    d.mkdir(parents=True)
    metrics = {"epoch": curve.index(min(curve)) + 1, "val": {"ade": min(curve)}}
    if stopped_by:
        metrics["stopped_by"] = stopped_by
    (d / "metrics.json").write_text(json.dumps(metrics))
    (d / "log.jsonl").write_text("".join(json.dumps({"epoch": i + 1, "seconds": 2.0, "val_ade": v, "train": {"bc": 1.0}})
                                         + "\n" for i, v in enumerate(curve)))


@pytest.fixture
def table(tmp_path):
    bench = tmp_path / "bench"
    bench.mkdir()
    (bench / "dataset.json").write_text(json.dumps({"variant": "hidden", "generator": "anyd_bench 2.0.0", "seed": 0,
                                                    "frames": 600, "labels_sha256": "x",
                                                    "counts": {"train": TRAIN, "test": {c: 10 for c in CITIES}}}))
    runs = tmp_path / "runs"
    gps, city = {"models": {}}, {"models": {}}
    for kind, values in ADE.items():
        for seed, v in enumerate(values):
            name = f"{kind}-s{seed}"
            flat = [1.0, 0.8, 0.7, 0.6, 0.601, 0.602, 0.6005]
            _write_run(runs, name, flat if kind != "planner" else [1.0, 0.9, 0.8, 0.7], "flat" if kind != "planner" else None)
            gps["models"][name] = _summary(v)
            city["models"][name] = _summary(v, {"planner": 0.0, "concat": 0.10, "anyd": 0.15}[kind])
    conf = {"members": 3, "spearman": 0.8, "ade_all": 0.4, "ratio_at_50": 0.2, "risk_coverage": [],
            "ensemble": {"ade": 0.41}}
    gps["confidence"], city["confidence"] = conf, conf
    t = report.build(bench, runs, gps, city, "training/run_all.sh", epoch_cap=20,
                     wall_time={"steps_s": {"bench": 10.0}, "total_s": 10.0, "adopted": {}, "unknown": []})
    return t, runs


def test_every_model_has_its_mean_spread_and_seeds(table):
    t, _ = table
    by = t["summary"]["by_model"]
    assert list(by) == ["planner", "concat", "anyd"]
    assert by["concat"]["seeds"] == [0, 1, 2] and by["concat"]["ade_seeds"] == list(ADE["concat"])
    assert by["concat"]["mean"] == pytest.approx(sum(ADE["concat"]) / 3, abs=1e-4)
    assert by["anyd"]["spread"] == pytest.approx(0.467 - 0.388, abs=1e-4)
    assert by["anyd"]["std"] > 0 and by["anyd"]["city_only"]["mean"] == pytest.approx(by["anyd"]["mean"] + 0.15, abs=1e-4)
    assert t["models"]["concat-s1"]["model"] == "concat" and t["models"]["concat-s1"]["seed"] == 1


def test_the_summary_keeps_its_keys_and_the_baselines_are_their_seeds_means(table):
    s = table[0]["summary"]
    assert KEYS_BEFORE <= set(s)
    assert s["concat_ade"] == s["by_model"]["concat"]["mean"] and s["planner_ade"] == s["by_model"]["planner"]["mean"]
    assert s["anyd_over_concat"] == pytest.approx(s["anyd_ade_mean"] / s["concat_ade"], abs=1e-4)
    assert s["anyd_ade_seeds"] == list(ADE["anyd"])
    assert s["low_shot"]["MTV"]["planner_ade"] == pytest.approx(sum(ADE["planner"]) / 3 - 0.1, abs=1e-4)
    assert table[0]["wall_time"]["total_s"] == 10.0


def test_anyd_against_concat_and_the_planner_are_paired_over_the_seeds(table):
    s = table[0]["summary"]
    p = s["paired"]["anyd_vs_concat"]
    assert p["seeds"] == [0, 1, 2] and p["differences"] == [-0.004, 0.0, 0.062]
    assert p["mean"] == pytest.approx(0.0193, abs=1e-4) and p["spread"] == pytest.approx(0.066, abs=1e-4)
    assert p["better"] == "concat" and not p["every_seed"] and not p["significant"]
    assert p["ratio_of_means"] == pytest.approx(0.4323 / 0.413, abs=1e-3)
    assert p["city_only"]["differences"] == [round(a - b + 0.05, 4) for a, b in zip(ADE["anyd"], ADE["concat"])]
    q = s["paired"]["anyd_vs_planner"]
    assert q["better"] == "anyd" and q["every_seed"] and q["significant"]


def test_the_table_says_when_concat_is_better(table):
    md = report.markdown(table[0])
    line = next(x for x in md.splitlines() if x.startswith("- AnyD / concat"))
    assert "concat is better than AnyD on average, by 0.019 m" in line and "not in every seed" in line
    assert "within the seeds' noise" in line
    assert "AnyD is better than planner on average" in md and "in every seed, and beyond the seeds' noise" in md
    # the wording follows the numbers: with AnyD ahead in every seed, it says so
    flipped = report.paired({0: 0.40, 1: 0.38, 2: 0.39}, {0: 0.45, 1: 0.44, 2: 0.46}, "AnyD", "concat")
    assert report.verdict(flipped).startswith("AnyD is better than concat on average, by 0.060 m")
    assert "(mean of 3)" in md and "| concat-s2 |" in md


def test_each_runs_convergence_is_the_engines_record_or_read_from_its_curve(table):
    conv = table[0]["summary"]["convergence"]
    assert conv["anyd-s0"]["stopped_by"] == "flat" and conv["anyd-s0"]["converged"]
    # a run without the record (before the engine wrote it): 4 of 20 epochs, so patience stopped it
    assert conv["planner-s0"]["stopped_by"] == "patience" and conv["planner-s0"]["epochs_run"] == 4
    assert conv["anyd-s0"]["last_3_epochs_change"] == pytest.approx(0.6005 / 0.6 - 1, abs=1e-4)
    md = report.markdown(table[0])
    assert "9 of 9 runs (3 patience, 6 flat)" in md
    # at the cap with a curve still falling: not converged
    c = report._convergence([{"val_ade": v} for v in (1.0, 0.9, 0.8, 0.7)], 4)
    assert c["stopped_by"] == "epoch_cap" and not c["converged"]


def test_paired_uses_only_the_seeds_both_models_have():
    p = report.paired({0: 0.5, 1: 0.4, 2: 0.45}, {1: 0.5, 2: 0.5}, "a", "b")
    assert p["seeds"] == [1, 2] and p["differences"] == [-0.1, -0.05]
    assert report.paired({0: 0.5}, {1: 0.5}, "a", "b") is None
    one = report.paired({0: 0.5}, {0: 0.6}, "a", "b")
    assert one["better"] == "a" and one["t_95"] is None and "too few seeds" in report.verdict(one)
    level = report.paired({0: 0.5, 1: 0.4}, {0: 0.4, 1: 0.5}, "a", "b")
    assert level["better"] is None and report.verdict(level).startswith("a and b are level")


def test_an_older_single_seed_report_still_builds(tmp_path, table):
    """Runs named ``planner`` and ``concat`` (one seed, the layout before issue 37) are seed 0."""
    _, runs = table
    bench = tmp_path / "bench"
    gps = {"models": {"planner": _summary(0.6), "concat": _summary(0.5),
                      **{f"anyd-s{s}": _summary(v) for s, v in enumerate(ADE["anyd"])}}}
    for old, new in (("planner", "planner-s0"), ("concat", "concat-s0")):
        (runs / new).rename(runs / old)
    t = report.build(bench, runs, gps, None, "run_all.sh", epoch_cap=20)
    assert t["summary"]["concat_ade"] == 0.5 and t["summary"]["paired"]["anyd_vs_concat"]["seeds"] == [0]
    assert t["models"]["planner"]["seed"] == 0 and "wall_time" not in t
    report.markdown(t)  # renders
