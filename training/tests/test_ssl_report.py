"""`python -m anyd_train.ssl_report --merge`: one report from the committed reports of several runs
of the fleet-web loop, on the real files in training/results (no training here).

What must hold: the committed merged report (training/results/ssl-merged/ssl.{json,md}, the record
of the students compared; the main report is one run of the default loop) is what the merge of
the committed runs writes, the rule picks the student it names, every student's every pool is
kept, and reports whose shared models differ, or that are not of one setting, are refused with an
error that names the report and the field.
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "training"))

from anyd_train import ssl_report  # noqa: E402

RUNS = ["training/results/ssl-paper-full/ssl.json", "training/results/ssl-added/ssl.json",
        "training/results/ssl-round2/ssl.json"]
"""The runs the committed merged report was merged from, in its order (its `merged_from`)."""
MERGED = "training/results/ssl-merged"


def _load(rel: str) -> dict:
    return json.loads((REPO / rel).read_text())


def test_the_committed_merged_report_is_the_merge_of_the_committed_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    assert ssl_report.main(["--merge", *RUNS, "--results", str(tmp_path)]) == 0
    made = json.loads((tmp_path / "ssl.json").read_text())
    committed = _load(f"{MERGED}/ssl.json")
    assert made["command"] == committed["command"].replace(f"--results {MERGED}", f"--results {tmp_path}")
    assert {k: v for k, v in made.items() if k != "command"} == {k: v for k, v in committed.items() if k != "command"}
    md = (tmp_path / "ssl.md").read_text().replace(f"--results {tmp_path}", f"--results {MERGED}")
    assert md == (REPO / MERGED / "ssl.md").read_text()
    assert {p.name for p in tmp_path.iterdir()} >= {"ssl_cities.png", "ssl_risk_coverage.png", "ssl_kept.png"}


def test_the_merge_keeps_every_students_pools_and_picks_by_the_rule():
    reports = [(f, _load(f)) for f in RUNS]
    r = ssl_report.merge(reports, "merge")
    assert list(r["students"]) == ["paper", "full", "full-added", "round2"]
    # paper: its city pool from the last report that holds it, its GPS pool from the only one
    assert r["students"]["paper"]["pools"]["city"]["report"] == RUNS[1]
    assert r["students"]["paper"]["pools"]["gps"]["report"] == RUNS[0]
    val = r["best_student"]["val_ade_ssl_filtered"]
    assert r["best_student"]["name"] == min(val, key=val.get)
    best = r["students"][r["best_student"]["name"]]["pools"]["city"]
    assert r["test"] == best["test"]
    assert r["test"]["gps"]["models"]["ssl-filtered"]["run"] == "round2-ssl-filtered"
    # the table student is round2: the kept-labels target is checked on its teacher's labels
    p2 = r["pseudo_labels_round2"]
    assert r["targets"]["kept_ade_le_0_6_all"] == (p2["kept_ade"] <= 0.6 * p2["all_ade"])
    assert "pseudo_labels_gps" in r and r["wall_time"]["total_s"] is None
    assert [m["report"] for m in r["merged_from"]] == RUNS
    # the order of the reports changes which block a pool keeps, never a number
    back = ssl_report.merge(list(reversed(reports)), "merge")
    assert back["test"] == r["test"] and back["best_student"]["name"] == r["best_student"]["name"]


def test_runs_whose_shared_models_differ_are_refused():
    a, b = (_load(f) for f in RUNS[1:])
    bad = copy.deepcopy(b)
    bad["students"]["round2"]["pools"]["city"]["test"]["gps"]["models"]["cl"]["ade_per_seed"][0] += 0.001
    with pytest.raises(ValueError, match=r"edited\.json and .*ssl-added/ssl\.json differ in the test table of cl"):
        ssl_report.merge([(RUNS[1], a), ("edited.json", bad)], "merge")
    control = copy.deepcopy(b)
    control["students"]["round2"]["pools"]["city"]["test"]["city"]["models"]["cl-continued"]["ade"] += 0.001
    with pytest.raises(ValueError, match=r"edited\.json and .*ssl-added/ssl\.json differ in the test table of "
                                         "full-cl-continued"):
        ssl_report.merge([(RUNS[1], a), ("edited.json", control)], "merge")
    # named against the report that holds the model: the paper runs are not in the first report here
    paper = copy.deepcopy(a)
    paper["students"]["paper"]["pools"]["city"]["test"]["gps"]["models"]["cl-continued"]["ade"] += 0.001
    with pytest.raises(ValueError, match=r"edited\.json and .*ssl-added/ssl\.json differ in the test table of "
                                         r"cl-continued \(gps, student paper\)"):
        ssl_report.merge([(RUNS[2], b), (RUNS[1], a), ("edited.json", paper)], "merge")


def test_a_merged_report_is_not_merged_again():
    with pytest.raises(ValueError, match=f"{MERGED}/ssl.json is itself a merge: name the reports"):
        ssl_report.merge([(RUNS[2], _load(RUNS[2])), (f"{MERGED}/ssl.json", _load(f"{MERGED}/ssl.json"))], "merge")


def test_reports_of_another_setting_are_refused():
    same = "training/results/ssl-same/ssl.json"
    with pytest.raises(ValueError, match=f"{same} and {RUNS[2]} differ in setting"):
        ssl_report.merge([(RUNS[2], _load(RUNS[2])), (same, _load(same))], "merge")


def test_the_command_line_names_a_bad_file(tmp_path, capsys):
    (tmp_path / "broken.json").write_text("{")
    for f, problem in ((tmp_path / "missing.json", "No such file"), (tmp_path / "broken.json", "Expecting")):
        with pytest.raises(SystemExit) as e:
            ssl_report.main(["--merge", str(f), "--results", str(tmp_path / "out")])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert f"--merge {f}" in err and problem in err
    (tmp_path / "other.json").write_text('{"schema": "something else"}')
    with pytest.raises(SystemExit):
        ssl_report.main(["--merge", str(tmp_path / "other.json"), "--results", str(tmp_path / "out")])
    assert "lacks the field" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
