"""The report of ``anyd_train.ssl``: ``ssl.json`` (every number), ``ssl.md`` (made from it) and the
plots, from the files the loop's steps wrote (it runs nothing itself).

    python -m anyd_train.ssl_report --out .anyd/ssl --results training/results
    python -m anyd_train.ssl_report --merge A/ssl.json B/ssl.json --results training/results/ssl-merged

``--merge`` puts the reports of several runs of one setting (different students, the same CL)
into one, checking that the models they share are the same.

Beside CL and the control trained like the student without pseudo-labels (``cl-continued``), two
honest baselines for SSL-filtered, when the loop made them: the compute-matched control
(``test.<source>.models["cl-matched"]``: labelled frames only, as many optimiser steps as the
teacher and the student together, ``ssl_names.MATCHED``) and the teacher ensemble itself
(``teacher.test_ade``: its seeds' averaged prediction on the test split, with GPS, per city), which
a student that merely distils it would not beat. ``controls`` compares SSL-filtered with both,
balanced and per city, and the targets check them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from . import COMMANDS
from .ssl_names import DEFAULT_STUDENTS, MATCHED, STUDENTS_BEFORE_THE_FLAG, TEACHER, model_name, run_names
from .steps import wall_time

MODELS = ("cl", "cl-continued", MATCHED, "ssl-unfiltered", "ssl-filtered")
LABELS = {"cl": "CL (supervised)", "cl-continued": "CL + same steps, labelled only",
          MATCHED: "CL + the teacher's and the student's steps, labelled only (compute-matched)",
          "ssl-unfiltered": "SSL-unfiltered (all pseudo-labels)", "ssl-filtered": "SSL-filtered (kept pseudo-labels)"}
CITY_TABLE = ("cl", "cl-continued", "ssl-unfiltered", "ssl-filtered")
"""The per-city table's columns (the compute-matched control and the teacher have their own table)."""


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def _models_table(eval_json: dict, seeds: list[int], names: dict[str, str] | None = None) -> dict:
    """Mean over the seeds per model; ``names`` maps the table's roles (``MODELS``) to run names
    (default: the roles themselves, the paper student on the city-tagged pool)."""
    names = names or {m: m for m in MODELS}
    out = {}
    for m in MODELS:
        if m not in names:
            continue
        runs = [eval_json["models"].get(f"{names[m]}-s{s}") for s in seeds]
        if any(r is None for r in runs):
            continue
        cities = sorted(runs[0]["cities"])
        out[m] = {
            "run": names[m],
            "ade": float(np.mean([r["ade"] for r in runs])),
            "fde": float(np.mean([r["fde"] for r in runs])),
            "ade_per_seed": [r["ade"] for r in runs],
            "fde_per_seed": [r["fde"] for r in runs],
            "cities": {c: {"ade": float(np.mean([r["cities"][c]["ade"] for r in runs])),
                           "fde": float(np.mean([r["cities"][c]["fde"] for r in runs])),
                           "frames": runs[0]["cities"][c]["frames"]} for c in cities},
        }
    return out


def _pseudo_block(out: Path, pseudo: str, eval_name: str, pool: dict) -> dict:
    """What one pool's pseudo-labelling gave (``pseudo/`` or ``pseudo-gps/``)."""
    summary = json.loads((out / pseudo / "summary.json").read_text())
    pl_eval = json.loads((out / eval_name).read_text())
    kept = _jsonl(out / pseudo / "labels.jsonl")
    rejected = _jsonl(out / pseudo / "rejected.jsonl")
    failed = _jsonl(out / pseudo / "failed.jsonl")
    by_city = {c: {"kept": 0, "rejected": 0} for c in pool["counts"]}
    by_command = {c: {"kept": 0, "rejected": 0} for c in COMMANDS}
    for recs, key in ((kept, "kept"), (rejected, "rejected")):
        for r in recs:
            by_city.setdefault(r["city"], {"kept": 0, "rejected": 0})[key] += 1
            by_command[r["command"]][key] += 1
    for d in (*by_city.values(), *by_command.values()):
        d["kept_fraction"] = d["kept"] / max(1, d["kept"] + d["rejected"])
    return {
        "frames": summary["frames"], "labels": summary["labels"], "kept": summary["kept"],
        "rejected": summary["rejected"], "failed": summary["failed"], "failed_records": len(failed),
        "kept_frames": len({r["id"] for r in kept}), "threshold": summary["threshold"], "filter": summary["filter"],
        "warnings": summary.get("warnings", []), "score_quantiles": summary["score_quantiles"],
        "kept_ade": pl_eval["overall"]["ade"], "kept_fde": pl_eval["overall"]["fde"],
        "all_ade": pl_eval["all_labels"]["ade"], "all_fde": pl_eval["all_labels"]["fde"],
        "kept_over_all_ade": pl_eval["overall"]["ade"] / pl_eval["all_labels"]["ade"],
        "by_city": by_city, "by_command": by_command,
        "kept_ade_per_city": {c: m["ade"] for c, m in pl_eval["per_city"].items()},
        "risk_coverage": pl_eval["risk_coverage"],
    }


def _labels_of(student: str, cl: dict, round2: dict | None) -> dict:
    """The block (pseudo-labels, calibration) of the teacher a student learnt from: the second
    teacher's for ``round2``, else CL's."""
    return round2 if student == "round2" and round2 else cl


def _calibration_block(d: Path) -> dict:
    cal = json.loads((d / "calibrated" / "summary.json").read_text())
    cal_all = json.loads((d / "all-eval.json").read_text()) if (d / "all-eval.json").is_file() else None
    return {"target_ade": cal["filter"]["calibrate"]["target_ade"], "threshold": cal["threshold"],
            "labels": cal["labels"], "kept": cal["kept"],
            "all_labels_ade": cal_all["all_labels"]["ade"] if cal_all else None,
            "kept_ade": (cal.get("calibration") or {}).get("chosen", {}).get("ade"),
            "score_p50": cal["score_quantiles"].get("p50"), "score_p90": cal["score_quantiles"].get("p90")}


def _val_ade(out: Path, name: str, seeds) -> float | None:
    vals = []
    for s in seeds:
        p = out / "runs" / f"{name}-s{s}" / "metrics.json"
        if not p.is_file():
            return None
        vals.append(json.loads(p.read_text())["val"]["ade"])
    return float(np.mean(vals))


def _retraining(out: Path, names: dict, seed) -> dict:
    ft = {}
    for m, name in names.items():
        p = out / "runs" / f"{name}-s{seed}" / "metrics.json"
        if m != "cl" and p.is_file():
            mt = json.loads(p.read_text())
            ft[m] = {k: mt.get(k) for k in ("steps", "batch", "lr", "pseudo_share", "pseudo_frames", "pseudo_labels",
                                            "pseudo_added", "labelled_per_step", "epochs", "epochs_run", "best_epoch", "last_epoch_change", "augment")}
            if mt.get("stopped_by"):  # recorded since the engine's stopping rule (absent in older runs)
                ft[m]["stopped_by"] = mt["stopped_by"]
    return ft


def _steps_of(out: Path, run: str) -> int | None:
    """A run's optimiser steps from its metrics.json (``steps``: a retraining's, or a CL run's since
    the engine records them; None for an older CL run)."""
    p = out / "runs" / run / "metrics.json"
    return json.loads(p.read_text()).get("steps") if p.is_file() else None


def _matched_steps(out: Path, names: dict, teacher: str, seeds) -> dict | None:
    """Per seed, the optimiser steps the compute-matched control ran (CL's plus its own) against those
    of the SSL-filtered model's lineage, each run once: CL's, the teacher's beyond CL, the student's."""
    if MATCHED not in names:
        return None
    rows = {}
    for s in seeds:
        cl = _steps_of(out, f"cl-s{s}")
        lineage = {"cl": cl, "student": _steps_of(out, f"{names['ssl-filtered']}-s{s}")}
        if teacher != "cl":
            lineage["teacher"] = _steps_of(out, f"{teacher}-s{s}")
        control = _steps_of(out, f"{names[MATCHED]}-s{s}")
        if None in lineage.values() or control is None:
            return None
        rows[str(s)] = {"lineage": lineage, "lineage_total": sum(lineage.values()), "control_total": cl + control}
    return rows


def _teacher_test(out: Path, teacher: str, seeds) -> dict | None:
    """The teacher ensemble's test numbers (``eval-teacher-<teacher>-{gps,city}.json``), when the loop made them."""
    block = {"run": teacher, "seeds": list(seeds)}
    for src in ("gps", "city"):
        p = out / f"eval-teacher-{teacher}-{src}.json"
        if not p.is_file():
            return None
        e = json.loads(p.read_text())["confidence"]["ensemble"]
        block[src] = {"ade": e["ade"], "fde": e["fde"],
                      "cities": {c: {"ade": v["ade"], "fde": v["fde"], "frames": v["frames"]} for c, v in sorted(e["cities"].items())}}
    return block


def _student_pool(evals, out: Path, seeds, student: str, pool: str, available: set[str]) -> dict | None:
    names = {"cl": "cl", "cl-continued": model_name(student, None, "cl-continued")}
    if pool == "city":  # the compute-matched control is the city-tagged pool's (the main table's)
        names[MATCHED] = model_name(student, None, MATCHED)
    for v in ("ssl-filtered", "ssl-unfiltered"):
        names[v] = model_name(student, pool, v)
    names = {m: n for m, n in names.items() if n in available}
    if "ssl-filtered" not in names:
        return None
    tables = {src: _models_table(e, seeds, names) for src, e in evals.items()}
    gains = {src: {m: 1.0 - t[m]["ade"] / t["cl"]["ade"] for m in t if m != "cl"} for src, t in tables.items()}
    per_city = {c: 1.0 - tables["gps"]["ssl-filtered"]["cities"][c]["ade"] / v["ade"]
                for c, v in tables["gps"]["cl"]["cities"].items()}
    teacher = TEACHER.get(student, "cl")
    block = {"runs": names, "teacher": teacher,
             "test": {src: {"models": t, "gain_over_cl": gains[src]} for src, t in tables.items()},
             "per_city_gain_ssl_filtered": per_city,
             "val_ade": {m: _val_ade(out, n, seeds) for m, n in names.items()},
             "retraining": _retraining(out, names, seeds[0])}
    teacher_test = _teacher_test(out, teacher, seeds) if pool == "city" else None
    if teacher_test is not None:
        block["teacher_test"] = teacher_test
    matched = _matched_steps(out, names, teacher, seeds) if MATCHED in tables["gps"] else None
    if matched is not None:
        block["matched_steps"] = matched
    return block


def _best_student(per_student: dict, order: list[str]) -> tuple[str, dict]:
    """The report's main student: the lower mean validation ADE of its ssl-filtered model on the
    city-tagged pool (labelled data only, a rule fixed before any result; ties: the first of
    ``order``). Returns it and every student's measure."""
    val_of = {st: v["pools"]["city"]["val_ade"].get("ssl-filtered") for st, v in per_student.items()
              if "city" in v["pools"]}
    best = min((st for st in order if val_of.get(st) is not None), key=lambda st: val_of[st], default=order[0])
    return best, val_of


def _main_table(per_student: dict, order: list[str], pseudo: dict, pseudo_round2: dict | None) -> dict:
    """The report's top-level blocks, in the layout every ``ssl.json`` keeps: the main student
    (``_best_student``), its city-tagged pool's tables, and its targets, the kept-labels one on its
    teacher's labels (CL's ``pseudo`` or ``pseudo_round2``)."""
    best, val_of = _best_student(per_student, order)
    main_block = per_student[best]["pools"]["city"]
    main_pseudo = _labels_of(best, pseudo, pseudo_round2)
    out = {
        "best_student": {"name": best, "pool": "city",
                         "rule": "the lower mean validation ADE (over the seeds) of the student's ssl-filtered "
                                 "model on the city-tagged pool",
                         "val_ade_ssl_filtered": val_of},
        "retraining": main_block["retraining"],
        "test": main_block["test"],
        "per_city_gain_ssl_filtered": main_block["per_city_gain_ssl_filtered"],
        "targets": _targets(main_block, main_pseudo),
        "cl_ade": main_block["test"]["gps"]["models"]["cl"]["ade"],
    }
    tt = main_block.get("teacher_test")
    if tt is not None:
        out["teacher"] = {"name": tt["run"], "runs": [f"{tt['run']}-s{s}" for s in tt["seeds"]],
                          "what": "the teacher ensemble: its seeds' averaged prediction, test split",
                          "test_ade": tt["gps"]["ade"], "test_fde": tt["gps"]["fde"], "cities": tt["gps"]["cities"],
                          "city_only": {"test_ade": tt["city"]["ade"], "test_fde": tt["city"]["fde"],
                                        "cities": tt["city"]["cities"]}}
    controls = _controls(main_block)
    if controls:
        out["controls"] = controls
    if main_block.get("matched_steps"):
        out["matched_steps"] = main_block["matched_steps"]
    return out


def gain(ssl: float, control: float) -> float:
    """SSL-filtered's gain on a control: 1 − its ADE / the control's (positive: SSL-filtered is better).

    >>> round(gain(1.068, 1.195), 4)
    0.1063
    """
    return 1.0 - ssl / control


def _controls(block: dict) -> dict:
    """SSL-filtered against the compute-matched control and the teacher ensemble, with GPS, balanced
    and per city (and with the city only, balanced), for whichever of the two the block holds."""
    t, tc = block["test"]["gps"]["models"], block["test"]["city"]["models"]
    ssl = t["ssl-filtered"]
    against = {}
    if MATCHED in t:
        against[MATCHED] = {"run": t[MATCHED]["run"], "ade": t[MATCHED]["ade"], "cities": t[MATCHED]["cities"],
                            "city_only_ade": tc[MATCHED]["ade"], "city_only_ssl_filtered_ade": tc["ssl-filtered"]["ade"],
                            "per_seed_gain": [gain(a, b) for a, b in zip(ssl["ade_per_seed"], t[MATCHED]["ade_per_seed"])]}
    tt = block.get("teacher_test")
    if tt is not None:
        against["teacher"] = {"run": tt["run"], "ade": tt["gps"]["ade"], "cities": tt["gps"]["cities"],
                              "city_only_ade": tt["city"]["ade"], "city_only_ssl_filtered_ade": tc["ssl-filtered"]["ade"]}
    out = {}
    for k, v in against.items():
        out[k] = {"run": v["run"], "ssl_filtered_ade": ssl["ade"], "control_ade": v["ade"], "gain": gain(ssl["ade"], v["ade"]),
                  "per_city_gain": {c: gain(ssl["cities"][c]["ade"], v["cities"][c]["ade"]) for c in ssl["cities"]
                                    if c in v["cities"]},
                  "city_only_gain": gain(v["city_only_ssl_filtered_ade"], v["city_only_ade"])}
        if "per_seed_gain" in v:
            out[k]["per_seed_gain"] = v["per_seed_gain"]
    return out


def _targets(main_block: dict, main_pseudo: dict) -> dict:
    """The issue's targets that one report can check, on its main student's block."""
    t = main_block["test"]["gps"]["models"]
    gain = main_block["test"]["gps"]["gain_over_cl"]
    return {
        "ssl_filtered_gain_ge_8pct": gain.get("ssl-filtered", 0.0) >= 0.08,
        "ssl_filtered_beats_unfiltered": "ssl-unfiltered" in t and t["ssl-filtered"]["ade"] < t["ssl-unfiltered"]["ade"],
        "kept_ade_le_0_6_all": main_pseudo["kept_ade"] <= 0.6 * main_pseudo["all_ade"],
        "ssl_filtered_beats_cl_continued": "cl-continued" in t and t["ssl-filtered"]["ade"] < t["cl-continued"]["ade"],
        **_control_targets(main_block),
    }


def _control_targets(block: dict) -> dict:
    """The honest controls' targets, for a report that has them: SSL-filtered ≥ 10 % better than the
    compute-matched control (15 %: the next mark) and better than the teacher ensemble."""
    c = _controls(block)
    out = {}
    if MATCHED in c:
        out["ssl_filtered_ge_10pct_vs_cl_matched"] = c[MATCHED]["gain"] >= 0.10
        out["ssl_filtered_ge_15pct_vs_cl_matched"] = c[MATCHED]["gain"] >= 0.15
    if "teacher" in c:
        out["ssl_filtered_beats_teacher"] = c["teacher"]["gain"] > 0
    return out


def build(out: Path, args, run_names: list[str]) -> dict:
    """Gather the loop's outputs under ``out`` into the report object."""
    out = Path(out)
    seeds = list(args.seeds)
    students = list(getattr(args, "students", None) or DEFAULT_STUDENTS)
    pools = list(getattr(args, "pools", ["city"]))
    ds = json.loads((out / "bench" / "dataset.json").read_text())
    pool = json.loads((out / "pool" / "pool.json").read_text())
    evals = {src: json.loads((out / f"eval-test-{src}.json").read_text()) for src in ("gps", "city")}
    steps = {p.stem: json.loads(p.read_text()) for p in sorted((out / "steps").glob("*.json"))}
    available = {n.rsplit("-s", 1)[0] for n in run_names}

    per_student = {}
    for st in students:
        per_student[st] = {"pools": {}}
        for pl in pools:
            block = _student_pool(evals, out, seeds, st, pl, available)
            if block is not None:
                per_student[st]["pools"][pl] = block
    train_counts = ds["counts"]["train"]

    pseudo = _pseudo_block(out, "pseudo", "pseudo-eval.json", pool)
    pseudo_gps = _pseudo_block(out, "pseudo-gps", "pseudo-gps-eval.json", pool) if "gps" in pools else None
    pseudo_round2 = (_pseudo_block(out, "pseudo-round2", "pseudo-round2-eval.json", pool)
                     if "round2" in per_student and (out / "pseudo-round2" / "summary.json").is_file() else None)

    wall = wall_time(steps)  # steps ran side by side: the union of their intervals (anyd_train.steps)
    conditions = (ds.get("conditions") or {}).get("name", "same")
    slices_path = out / "slices-test.json"
    report = {
        "schema": "anyd.ssl-report/1",
        "command": args.command,
        "setting": {"conditions": conditions,
                    "what": ("labelled splits from three fleets' narrow slices (one camera rig per city, daylight, "
                             "clear air, the usual traffic), the pool and the test split from the wide world "
                             "(training/anyd_bench/CONDITIONS.md)") if conditions == "fleet-web" else
                            "every split and the pool from one distribution (the same-distribution setting)",
                    "conditions_version": (ds.get("conditions") or {}).get("version")},
        "settings": {"size": args.size, "seed": args.seed, "seeds": seeds, "variant": args.variant,
                     "conditions": conditions, "region_dropout": args.region_dropout,
                     "target_ratio": args.target_ratio, "steps": args.steps, "lr": args.lr,
                     "pseudo_share": args.pseudo_share, "students": students, "pools": pools,
                     "full_epochs": getattr(args, "full_epochs", None), "full_patience": getattr(args, "full_patience", None),
                     "full_lr": getattr(args, "full_lr", None), "full_flat": getattr(args, "full_flat", None)},
        "benchmark": {"generator": ds["generator"], "conditions": conditions, "labels_sha256": ds["labels_sha256"],
                      "train": train_counts, "train_frames": sum(train_counts.values()),
                      "test_frames": sum(ds["counts"]["test"].values())},
        "pool": {"frames": sum(pool["counts"].values()), "per_city": pool["counts"], "clips": sum(pool["clips"].values()),
                 "fps": pool["config"]["fps"], "gps": pool["config"]["gps"],
                 "conditions": pool["config"].get("conditions", "same"),
                 "times_train_split": sum(pool["counts"].values()) / sum(train_counts.values())},
        "calibration": _calibration_block(out / "calib"),
        "pseudo_labels": pseudo,
        "students": per_student,
        **_main_table(per_student, students, pseudo, pseudo_round2),
        "wall_time": wall,
        "runs": run_names,
    }
    if pseudo_gps is not None:
        report["calibration_gps"] = _calibration_block(out / "calib-gps")
        report["pseudo_labels_gps"] = pseudo_gps
    if pseudo_round2 is not None:
        report["calibration_round2"] = _calibration_block(out / "calib-round2")
        report["pseudo_labels_round2"] = pseudo_round2
    if slices_path.is_file():
        report["slices"] = json.loads(slices_path.read_text())
    return report


# What every merged report must share: the same benchmark, pool, calibration and recipe, so that its
# CL seeds (and any run two reports both hold) are the same models.
_SHARED = ("setting", "benchmark", "pool", "calibration")
_SHARED_SETTINGS = ("size", "seed", "seeds", "variant", "conditions", "region_dropout", "target_ratio",
                    "steps", "lr", "pseudo_share", "full_epochs", "full_patience", "full_lr", "full_flat")


def _without_paths(pl: dict) -> dict:
    """A pseudo-label block without its warnings, which name the run's own directory."""
    return {k: v for k, v in pl.items() if k != "warnings"}


def merge(reports: list[tuple[str, dict]], command: str) -> dict:
    """One report from the reports of several loop runs of one setting (``--merge``): every student
    and pool beside each other, the main table chosen by the same rule as ``build``.

    Refuses (``ValueError`` naming the field and the two reports) unless the runs share the
    benchmark, the pool, the calibration and the recipe's settings, CL's pseudo-labels, and every
    model that two of them hold has the same test table in both: the runs are deterministic, so
    this holds when they trained the same models. A student's pool held by several reports keeps
    the block of the last one named (``report`` in the block says which).
    """
    if not reports:
        raise ValueError("--merge needs at least one ssl.json")
    first_name, first = reports[0]

    def same(what: str, a, b, name: str, other: str = first_name) -> None:
        if a != b:
            raise ValueError(f"{name} and {other} differ in {what}: they are not runs of one setting "
                             "with the same models, and cannot be merged")

    per_student: dict[str, dict] = {}
    order: list[str] = []
    pools: list[str] = []
    tables: dict[tuple[str, str], tuple[str, dict]] = {}  # (region source, run) -> (report, table)
    extra: dict[str, dict] = {}
    extra_from: dict[str, str] = {}
    slices: dict[str, tuple[str, dict]] = {}  # run -> (report, its condition slices)
    sources = []
    for name, r in reports:
        if r.get("merged_from"):
            raise ValueError(f"{name} is itself a merge: name the reports it was made of "
                             f"({', '.join(m['report'] for m in r['merged_from'])})")
        for k in _SHARED:
            same(k, r[k], first[k], name)
        for k in _SHARED_SETTINGS:
            same(f"settings.{k}", r["settings"].get(k), first["settings"].get(k), name)
        same("pseudo_labels", _without_paths(r["pseudo_labels"]), _without_paths(first["pseudo_labels"]), name)
        for st, sv in r["students"].items():
            for pname, pv in sv["pools"].items():
                for src, block in pv["test"].items():
                    for m, t in block["models"].items():
                        key = (src, t["run"])  # a run's name is unique over the students and pools
                        if key in tables:
                            same(f"the test table of {t['run']} ({src}, student {st})", t, tables[key][1], name,
                                 tables[key][0])
                        tables[key] = (name, t)
                pools += [pname] if pname not in pools else []
            order += [st] if st not in order else []
            merged = per_student.setdefault(st, {"pools": {}})
            merged.update({k: v for k, v in sv.items() if k != "pools"})
            merged["pools"].update({pname: {**pv, "report": name} for pname, pv in sv["pools"].items()})
        for k in ("calibration_gps", "pseudo_labels_gps", "calibration_round2", "pseudo_labels_round2"):
            if k in r:
                if k in extra:
                    same(k, _without_paths(r[k]), _without_paths(extra[k]), name, extra_from[k])
                extra[k], extra_from[k] = r[k], name
        for run, v in r.get("slices", {}).get("models", {}).items():
            if run in slices:
                same(f"the condition slices of {run}", v, slices[run][1], name, slices[run][0])
            slices[run] = (name, v)
        sources.append({"report": name, "command": r["command"], "total_s": r["wall_time"]["total_s"],
                        "students": {st: list(sv["pools"]) for st, sv in r["students"].items()}})

    report = {
        "schema": first["schema"],
        "command": command,
        "merged_from": sources,
        "setting": first["setting"],
        "settings": {**first["settings"], "students": order, "pools": pools},
        "benchmark": first["benchmark"],
        "pool": first["pool"],
        "calibration": first["calibration"],
        "pseudo_labels": first["pseudo_labels"],
        "students": per_student,
        **_main_table(per_student, order, first["pseudo_labels"], extra.get("pseudo_labels_round2")),
        # each run's own steps are in its report; their times are not one run's
        "wall_time": {"steps_s": {}, "total_s": None, "adopted": {}, "unknown": []},
        "runs": sorted({run for _, r in reports for run in r["runs"]}),
        **extra,
    }
    if slices:
        report["slices"] = {**first.get("slices", {}), "models": {run: v for run, (_, v) in slices.items()}}
    return report


def _change(ft: dict) -> str:
    c = ft.get("last_epoch_change")
    return "n/a" if c is None else f"{c * 100:+.1f} % val ADE"


def _controls_md(r: dict) -> list[str]:
    """``ssl.md``'s section on the honest controls (nothing for a report without them)."""
    c = r.get("controls")
    if not c:
        return []
    t = r["test"]["gps"]["models"]
    names = {MATCHED: "the compute-matched control", "teacher": "the teacher ensemble"}
    lines = ["", "## SSL-filtered against the compute-matched control and the teacher", ""]
    if MATCHED in c:
        m = c[MATCHED]
        steps = r.get("matched_steps") or {}
        row = next(iter(steps.values()), None)
        how = (f" (seed {next(iter(steps))}: {row['control_total']} steps against "
               + " + ".join(f"{v} {k}" for k, v in row["lineage"].items()) + f" = {row['lineage_total']})"
               if row else "")
        lines.append(f"- The compute-matched control (`{m['run']}`): labelled frames only, as many optimiser steps as "
                     f"CL, the teacher and the student together{how}: {m['control_ade']:.3f} m; SSL-filtered "
                     f"{m['ssl_filtered_ade']:.3f} m, **{_fmt_gain(m['gain'])}** "
                     f"(per seed {', '.join(_fmt_gain(g) for g in m.get('per_seed_gain', []))}; city only "
                     f"{_fmt_gain(m['city_only_gain'])}).")
    if "teacher" in c:
        te = c["teacher"]
        lines.append(f"- The teacher ensemble (`{te['run']}`, its seeds' averaged prediction, one model): "
                     f"{te['control_ade']:.3f} m; SSL-filtered {te['ssl_filtered_ade']:.3f} m, "
                     f"**{_fmt_gain(te['gain'])}** (city only {_fmt_gain(te['city_only_gain'])})"
                     + ("; the student beats its teacher." if te["gain"] > 0 else
                        "; the student does not beat its teacher: it may be distilling the ensemble."))
    cols = [k for k in (MATCHED, "teacher") if k in c]
    lines += ["", "Per city (ADE, GPS; gain = 1 − SSL-filtered / control):", "",
              "| city | " + " | ".join(names[k] for k in cols) + " | SSL-filtered | "
              + " | ".join(f"gain vs {names[k].split()[-1]}" for k in cols) + " |",
              "|---|" + "---|" * (2 * len(cols) + 1)]
    train = r["benchmark"]["train"]
    for city in sorted(t["ssl-filtered"]["cities"], key=lambda x: train.get(x, 0)):
        ctrl = [r["teacher"]["cities"][city]["ade"] if k == "teacher" else t[MATCHED]["cities"][city]["ade"] for k in cols]
        lines.append(f"| {city} | " + " | ".join(f"{v:.3f}" for v in ctrl)
                     + f" | {t['ssl-filtered']['cities'][city]['ade']:.3f} | "
                     + " | ".join(_fmt_gain(c[k]["per_city_gain"][city]) for k in cols) + " |")
    return lines


def _kept_vs_all(p: dict, frames: bool = False) -> str:
    """One pool's kept labels against all of them, for ``ssl.md``; the caller closes the bracket."""
    share = f"{p['kept'] / max(1, p['labels']):.1%}" + (f", {p['kept_frames']} frames" if frames else "")
    return (f"{p['kept']} of {p['labels']} labels kept ({share}), kept ADE {p['kept_ade']:.4f} m "
            f"vs {p['all_ade']:.4f} m for all ({p['kept_over_all_ade']:.2f}×")


def _fmt_gain(g: float) -> str:
    return f"{g * 100:+.1f} %"


def markdown(r: dict) -> str:
    t, g = r["test"]["gps"]["models"], r["test"]["gps"]["gain_over_cl"]
    tc, gc = r["test"]["city"]["models"], r["test"]["city"]["gain_over_cl"]
    pl, cal, pool = r["pseudo_labels"], r["calibration"], r["pool"]
    setting = r.get("setting", {"conditions": "same", "what": "every split and the pool from one distribution"})
    best = r.get("best_student", {"name": "paper"})
    lines = [
        "# Semi-supervised AnyD: CL vs SSL on the benchmark",
        "",
        f"Setting **{setting['conditions']}**: {setting['what']}.",
        "",
        (f"Assembled by `{r['command']}` from the reports of {len(r['merged_from'])} runs of the loop (each "
         "run's command and wall time are at the end)" if r.get("merged_from") else
         f"Made by `{r['command']}` ({r['wall_time']['total_s'] / 60:.0f} min wall time)")
        + "; every number is in [`ssl.json`](ssl.json). Test split, ADE / FDE (m) of the commanded branch, "
        "balanced over the cities, "
        f"mean of {len(r['settings']['seeds'])} seeds (each SSL model is retrained on top of the CL model of its seed). "
        f"The table is the **{best['name']}** student's on the city-tagged pool (no GPS)"
        + (f", chosen by {best['rule']}" if "rule" in best else "") + "; the other students and pools follow.",
        "",
        "| model | balanced ADE / FDE (GPS) | gain vs CL | per seed | city only (no GPS) | gain |",
        "|---|---|---|---|---|---|",
    ]
    for m in MODELS:
        if m not in t:
            continue
        lines.append(f"| {LABELS[m]} | {t[m]['ade']:.3f} / {t[m]['fde']:.3f} | "
                     f"{'' if m == 'cl' else _fmt_gain(g[m])} | {' / '.join(f'{v:.3f}' for v in t[m]['ade_per_seed'])} | "
                     f"{tc[m]['ade']:.3f} | {'' if m == 'cl' else _fmt_gain(gc[m])} |")
    te = r.get("teacher")
    if te:
        lines.append(f"| Teacher ensemble (`{te['name']}`: its {len(te['runs'])} seeds' averaged prediction) | "
                     f"{te['test_ade']:.3f} / {te['test_fde']:.3f} | {_fmt_gain(1 - te['test_ade'] / t['cl']['ade'])} | "
                     f"(one model) | {te['city_only']['test_ade']:.3f} | "
                     f"{_fmt_gain(1 - te['city_only']['test_ade'] / tc['cl']['ade'])} |")
    if r.get("students"):
        lines += ["", "## Students and pools", "",
                  "| student | pool | model | run | val ADE | test ADE (GPS) | gain vs CL | city only | gain |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for st, sv in r["students"].items():
            for pname, pv in sv["pools"].items():
                for m in MODELS:
                    tm = pv["test"]["gps"]["models"].get(m)
                    if tm is None:
                        continue
                    tcm = pv["test"]["city"]["models"][m]
                    gm, gcm = pv["test"]["gps"]["gain_over_cl"], pv["test"]["city"]["gain_over_cl"]
                    va = pv["val_ade"].get(m)
                    lines.append(f"| {st} | {pname} | {m} | `{tm['run']}` | {'' if va is None else f'{va:.3f}'} | "
                                 f"{tm['ade']:.3f} | {'' if m == 'cl' else _fmt_gain(gm[m])} | {tcm['ade']:.3f} | "
                                 f"{'' if m == 'cl' else _fmt_gain(gcm[m])} |")
    lines += ["", "Per city (ADE, GPS), with the labelled training frames and the pool frames per city:", "",
              "| city | train | pool | kept labels | CL | CL+steps | SSL-unfiltered | SSL-filtered | gain |",
              "|---|---|---|---|---|---|---|---|---|"]
    train = r["benchmark"]["train"]
    main_pl = _labels_of(best["name"], pl, r.get("pseudo_labels_round2"))
    for c in sorted(t["cl"]["cities"], key=lambda c: train.get(c, 0)):
        row = [t[m]["cities"][c]["ade"] if m in t else float("nan") for m in CITY_TABLE]
        bc = main_pl["by_city"].get(c, {"kept_fraction": 0.0})
        lines.append(f"| {c} | {train.get(c, 0)} | {pool['per_city'].get(c, 0)} | {bc['kept_fraction']:.0%} | "
                     + " | ".join(f"{v:.3f}" for v in row) + f" | {_fmt_gain(r['per_city_gain_ssl_filtered'][c])} |")
    lines += _controls_md(r)
    lines += [
        "",
        "## The pseudo-labels",
        "",
        f"- Pool: {pool['frames']} frames ({pool['times_train_split']:.1f}× the train split) in {pool['clips']} "
        f"city-tagged clips at {pool['fps']:g} frames/s, {'with' if pool['gps'] else 'without'} GPS, the same number "
        "of frames per city.",
        f"- Calibration (the validation split without GPS, {cal['labels']} labels): target ADE {cal['target_ade']} m "
        f"(= {r['settings']['target_ratio']} × the {cal['all_labels_ade']:.4f} m of all its labels) → threshold "
        f"{cal['threshold']:.6g} m², keeping {cal['kept']} labels at ADE {cal['kept_ade']:.4f} m; written into the "
        "ensemble's `ensemble.toml` as its default filter.",
        f"- The pool with that default filter: {pl['labels']} labels of {pl['frames']} frames, **{pl['kept']} kept** "
        f"({pl['kept'] / max(1, pl['labels']):.1%}, {pl['kept_frames']} frames with at least one kept branch), "
        f"{pl['failed']} failed.",
        f"- Against the pool's held-back truth: kept labels' ADE **{pl['kept_ade']:.4f} m**, all labels "
        f"{pl['all_ade']:.4f} m: **{pl['kept_over_all_ade']:.2f}×** (target ≤ 0.6×).",
        "- Kept fraction by command: " + ", ".join(f"{c} {v['kept_fraction']:.0%}" for c, v in pl["by_command"].items())
        + "; by city: " + ", ".join(f"{c} {v['kept_fraction']:.0%}" for c, v in sorted(pl["by_city"].items())) + ".",
    ]
    if pl["warnings"]:
        lines.append("- Warnings of the run: " + "; ".join(pl["warnings"]))
    pg = r.get("pseudo_labels_gps")
    if pg:
        cg = r["calibration_gps"]
        lines += [f"- The same clips **with GPS** (each frame on its neighbourhood): threshold {cg['threshold']:.6g} m² "
                  f"calibrated on the validation split with GPS (target ADE {cg['target_ade']} m); "
                  + _kept_vs_all(pg) + ")."]
    p2 = r.get("pseudo_labels_round2")
    if p2:
        c2 = r["calibration_round2"]
        lines += [f"- The second teacher (the `round2` student's: the three `full-cl-continued` seeds), the same "
                  f"pool and calibration rule: target ADE {c2['target_ade']} m → threshold {c2['threshold']:.6g} m²; "
                  + _kept_vs_all(p2, frames=True) + "; with `round2` as the table's student, this is the ratio "
                  "the target below checks and the plots show)."]
        if p2["warnings"]:
            lines.append("- Warnings of the second teacher's run: " + "; ".join(p2["warnings"]))
    for st, sv in (r.get("students") or {"paper": {"pools": {"city": {"retraining": r["retraining"]}}}}).items():
        ft = sv["pools"].get("city", {}).get("retraining", {})
        f1 = ft.get("ssl-filtered")
        if not f1:
            continue
        if not f1.get("epochs"):
            what = f"{f1['steps']} steps of {f1['batch']} frames, lr {f1['lr']} (cosine to 0)"
        else:
            runs = ", ".join(f"{m} {v['epochs_run']} epochs (best {v['best_epoch']}, last epoch {_change(v)})"
                             for m, v in ft.items())
            # With added pseudo-labels the batch is the control's labelled one, and the SSL steps are larger.
            step = f"{f1['batch']} labelled frames a step" if f1.get("pseudo_added") else f"{f1['batch']} frames a step"
            what = (f"up to {f1['epochs']} epochs of CL's length ({step}), lr {f1['lr']} with "
                    f"warm-up and cosine, the best validation epoch kept, inputs augmented; seed {r['settings']['seeds'][0]}: "
                    + runs)
        share = (f"{f1['pseudo_added']} pseudo-labelled frames added to each of the control's batches of "
                 f"{f1['batch']} labelled ones ({f1['pseudo_share']:.0%} of the batch) for the SSL models"
                 if f1.get("pseudo_added") else f"{f1['pseudo_share']:.0%} of each batch pseudo-labelled for the SSL models")
        teacher = sv["pools"].get("city", {}).get("teacher", "cl")
        taught = "" if teacher == "cl" else f", on the labels of the `{teacher}` ensemble"
        lines += ["", f"## Retraining: the {st} student", "",
                  f"{what}; on top of each CL seed{taught}; {share} "
                  f"(filtered: {f1['pseudo_frames']} frames, {f1['pseudo_labels']} labels; unfiltered: "
                  f"{ft.get('ssl-unfiltered', {}).get('pseudo_labels', 0)} labels); a branch whose label the filter "
                  "rejected is masked out of the loss."]
    sl = r.get("slices")
    if sl:
        names = [n for n in sl["models"] if n.endswith(f"-s{r['settings']['seeds'][0]}")]
        lines += ["", f"## The test split by condition (seed {r['settings']['seeds'][0]}, ADE with GPS)", "",
                  "| condition | bin | frames | " + " | ".join(n.rsplit("-s", 1)[0] for n in names) + " |",
                  "|---|---|---|" + "---|" * len(names)]
        first = sl["models"][names[0]]["slices"] if names else {}
        for cond, bins in first.items():
            for b, v in bins.items():
                lines.append(f"| {cond} | {b} | {v['frames']} | "
                             + " | ".join(f"{sl['models'][n]['slices'][cond][b]['ade']:.3f}" for n in names) + " |")
    lines += ["", "## Targets", ""]
    lines += [f"- {k}: {'met' if v else 'NOT met'}" for k, v in r["targets"].items()]
    if r.get("merged_from"):
        lines += ["", "## The runs merged", "",
                  "The CL seeds, CL's pseudo-labels and every model two runs both hold are checked to be the same "
                  "in each (the merge refuses otherwise); each run's step times are in its own report.", "",
                  "| report | command | students (pools) | wall time |", "|---|---|---|---|"]
        lines += [f"| `{m['report']}` | `{m['command']}` | "
                  + ", ".join(f"{st} ({', '.join(p)})" for st, p in m["students"].items())
                  + f" | {m['total_s'] / 60:.0f} min |" for m in r["merged_from"]]
    else:
        lines += ["", "## Wall time", "", "| step | s |", "|---|---|"]
        lines += [f"| {k} | {'(reused, time unknown)' if v is None else f'{v:.0f}'}"
                  f"{' (reused)' if k in r['wall_time']['adopted'] and v is not None else ''} |"
                  for k, v in r["wall_time"]["steps_s"].items()]
        lines += [f"| **whole run** (steps side by side counted once) | {r['wall_time']['total_s']:.0f} |"]
    lines += ["",
              "Plots: [per-city ADE](ssl_cities.png), [pool risk–coverage](ssl_risk_coverage.png), "
              "[kept fraction per city](ssl_kept.png).", ""]
    return "\n".join(lines)


def plots(r: dict, results: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = r["test"]["gps"]["models"]
    train = r["benchmark"]["train"]
    cities = sorted(t["cl"]["cities"], key=lambda c: train.get(c, 0))
    fig, ax = plt.subplots(figsize=(10, 4.2), dpi=110)
    shown = [m for m in MODELS if m in t]
    w = 0.8 / len(shown)
    for i, m in enumerate(shown):
        ax.bar(np.arange(len(cities)) + (i - (len(shown) - 1) / 2) * w, [t[m]["cities"][c]["ade"] for c in cities], w,
               label=LABELS[m])
    ax.set_xticks(np.arange(len(cities)), [f"{c}\n{train.get(c, 0)}" for c in cities])
    ax.set_xlabel("city (labelled training frames), fewest first")
    ax.set_ylabel("test ADE (m), mean of seeds")
    ax.set_title("CL vs SSL per city (commanded branch, with GPS)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(results / "ssl_cities.png")
    plt.close(fig)

    # the table student's teacher: its labels, its calibration
    best = r["best_student"]["name"]
    pl = _labels_of(best, r["pseudo_labels"], r.get("pseudo_labels_round2"))
    calibration = _labels_of(best, r["calibration"], r.get("calibration_round2"))
    teacher = r["students"][best]["pools"]["city"].get("teacher", "cl")
    rows = pl["risk_coverage"]
    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=110)
    ax.plot([x["coverage"] for x in rows], [x["ade"] for x in rows], marker=".", label="pool labels, lowest score first")
    cov = pl["kept"] / max(1, pl["labels"])
    ax.axvline(cov, color="tab:red", ls="--", label=f"calibrated threshold {pl['threshold']:.4g} m² ({cov:.0%} kept)")
    ax.axhline(pl["all_ade"], color="grey", ls=":", label=f"all labels: ADE {pl['all_ade']:.3f} m")
    ax.axhline(calibration["target_ade"], color="tab:orange", ls="-.",
               label=f"calibration target ADE {calibration['target_ade']:.3f} m (validation frames)")
    ax.plot([cov], [pl["kept_ade"]], "o", color="tab:red", label=f"kept: ADE {pl['kept_ade']:.3f} m")
    ax.set_xlabel("coverage (fraction of labels kept)")
    ax.set_ylabel("ADE of kept labels vs held-back truth (m)")
    ax.set_title(f"Risk–coverage of the pool's pseudo-labels (teacher: {teacher})")
    ax.set_xlim(0, 1)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(results / "ssl_risk_coverage.png")
    plt.close(fig)

    by = pl["by_city"]
    cs = sorted(by, key=lambda c: train.get(c, 0))
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=110)
    ax.bar(cs, [by[c]["kept_fraction"] for c in cs], color="tab:green")
    ax.set_ylim(0, 1)
    ax.set_xlabel("city (fewest labelled frames first)")
    ax.set_ylabel("fraction of pool labels kept")
    ax.set_title(f"Kept pseudo-labels per city (teacher: {teacher}, threshold {pl['threshold']:.4g} m²)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(results / "ssl_kept.png")
    plt.close(fig)


def write(r: dict, results: Path) -> None:
    results = Path(results)
    results.mkdir(parents=True, exist_ok=True)
    (results / "ssl.json").write_text(json.dumps(r, indent=2) + "\n")
    (results / "ssl.md").write_text(markdown(r))
    plots(r, results)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.ssl_report", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--out", help="the loop's --out (its settings.json says how it ran)")
    src.add_argument("--merge", nargs="+", metavar="SSL_JSON",
                     help="instead: the ssl.json of several runs of one setting, merged into one report (a "
                          "student's pool in several keeps the last one's block; refused unless the models they "
                          "share agree)")
    p.add_argument("--results", required=True, help="the folder for ssl.json, ssl.md and the plots")
    a = p.parse_args(argv)
    if a.merge:
        reports = []
        for f in a.merge:
            try:
                reports.append((f, json.loads(Path(f).read_text())))
            except (OSError, json.JSONDecodeError) as e:
                p.error(f"--merge {f}: {e}")
        command = " ".join(["python -m anyd_train.ssl_report --merge", *a.merge, "--results", a.results])
        try:
            report = merge(reports, command)
        except ValueError as e:
            p.error(f"--merge: {e}")
        except KeyError as e:
            p.error(f"--merge: a report lacks the field {e} of an ssl.json (anyd.ssl-report/1)")
        write(report, Path(a.results))
        return 0
    settings = argparse.Namespace(**json.loads((Path(a.out) / "settings.json").read_text()))
    # a run from before --students trained the paper's student alone (its settings.json names none)
    settings.students = getattr(settings, "students", None) or list(STUDENTS_BEFORE_THE_FLAG)
    settings.pools = getattr(settings, "pools", ["city"])
    write(build(Path(a.out), settings, run_names(settings)), Path(a.results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
