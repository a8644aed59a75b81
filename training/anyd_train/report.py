"""The committed learning results: ``results/table2.json``, its Markdown table ``table2.md`` and the
learning curves ``learning_curves.png``, made from the runs and evaluations of ``run_all.sh``.

    python -m anyd_train.report --bench .anyd/bench --runs .anyd/runs \\
        --eval .anyd/eval-test-gps.json --eval-city .anyd/eval-test-city.json --out training/results

``table2.json`` holds, per model and seed, the per-city and balanced ADE/FDE on the test split with
GPS (each frame's neighbourhood) and with the city only (each frame's city-level id), the epochs
run and kept and why the run stopped, the training wall time, and the benchmark's variant and
generator version; then the summary the README quotes: every model's mean, spread and seeds
(``by_model``), AnyD against concat and against the planner as paired differences over the seeds
(``paired``: the same seed is the same data order, so a seed's difference is the models' own), the
city-only numbers, the low-shot cities, the ensemble's confidence and each run's convergence; and,
when the pipeline (``anyd_train.table2``) made it, its steps' wall time. Nothing in it is typed by
hand, and the verdicts of ``table2.md`` are worded from the numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

MODELS = ("planner", "concat", "anyd")
"""Table 2's models, in the table's order; each is trained with the same seeds (``<model>-s<N>``)."""
SEEDED = "anyd"
"""The model of the main comparisons (``anyd_ade_*``; its seeds are the exported ensemble)."""
BASELINES = ("concat", "planner")
"""What AnyD is compared with, seed by seed (``paired.anyd_vs_<baseline>``)."""
FLAT = 0.005
"""A run is flat when its validation ADE moved less than this over its last three epochs (the
recipe's ``flat``, the issue's definition; used for runs from before ``stopped_by`` was recorded)."""


def _run_dir(runs: Path, name: str) -> Path:
    """``<runs>/<name>``, or ``<runs>/<name>-s0`` for the single-seed baselines of older reports (``planner``)."""
    return runs / name if (runs / name).is_dir() else runs / f"{name}-s0"


def model_and_seed(name: str) -> tuple[str, int]:
    """A run's model and seed from its name: ``anyd-s2`` → (anyd, 2); an older single-seed
    baseline's bare name (``planner``) is seed 0.

    >>> model_and_seed("concat-s1"), model_and_seed("planner")
    (('concat', 1), ('planner', 0))
    """
    kind, _, seed = name.rpartition("-s")
    return (kind, int(seed)) if kind and seed.isdigit() else (name, 0)


def _run_info(run_dir: Path) -> dict:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines() if line.strip()]
    seconds = [r["seconds"] for r in log]
    return {
        "epochs_run": len(log), "best_epoch": metrics["epoch"], "train_seconds": round(sum(seconds), 1),
        "seconds_per_epoch": round(statistics.median(seconds), 1) if seconds else None,
        "val_ade_best": metrics["val"]["ade"], "stopped_by": metrics.get("stopped_by"),
        "curve": [{"epoch": r["epoch"], "val_ade": r["val_ade"], "train_bc": r["train"]["bc"]} for r in log],
    }


def _scores(summary: dict) -> dict:
    return {"ade": round(summary["ade"], 4), "fde": round(summary["fde"], 4),
            "cities": {c: {"ade": round(v["ade"], 4), "fde": round(v["fde"], 4)} for c, v in sorted(summary["cities"].items())}}


LOW_SHOT = 2
"""How many of the cities with the fewest labelled training frames the summary reports apart."""


def _confidence(conf: dict) -> dict:
    return {"members": conf.get("members"), "spearman": round(conf["spearman"], 4), "ade_all": round(conf["ade_all"], 4),
            "ratio_at_50": round(conf["ratio_at_50"], 4), "balanced_ade": round(conf["ensemble"]["ade"], 4),
            "risk_coverage": conf["risk_coverage"]}


def _low_shot(ds: dict, seeds: list[dict], planners: list[dict]) -> dict:
    """AnyD (mean of the seeds) against the planner (mean of its seeds) in the cities with the fewest
    training frames."""
    train = ds["counts"]["train"]
    out = {}
    for city in sorted(train, key=lambda c: train[c])[:LOW_SHOT]:
        gps = statistics.mean(m["test"]["cities"][city]["ade"] for m in seeds)
        planner = statistics.mean(m["test"]["cities"][city]["ade"] for m in planners)
        entry = {"train_frames": train[city], "planner_ade": round(planner, 4),
                 "anyd_ade_mean": round(gps, 4), "anyd_over_planner": round(gps / planner, 4)}
        if all("test_city_only" in m for m in seeds):
            entry["anyd_city_only_ade_mean"] = round(statistics.mean(m["test_city_only"]["cities"][city]["ade"] for m in seeds), 4)
        out[city] = entry
    return out


def _convergence(curve: list[dict], epoch_cap: int, stopped_by: str | None = None) -> dict:
    """How a run ended (``stopped_by``: ``patience``, ``flat`` or ``epoch_cap``, as the engine recorded
    it; for a run from before the record: ``patience`` with fewer epochs than the cap, ``flat`` at the
    cap with a curve that moved under ``FLAT`` over its last three epochs, else ``epoch_cap``), with
    the relative change of validation ADE over its last epoch and its last three.

    >>> c = _convergence([{"val_ade": v} for v in (1.0, 0.8, 0.7, 0.69, 0.68)], 5)
    >>> c["stopped_by"], c["last_3_epochs_change"], c["converged"]
    ('epoch_cap', -0.15, False)
    >>> _convergence([{"val_ade": v} for v in (1.0, 0.8, 0.8, 0.8)], 20, "flat")["converged"]
    True
    """
    v = [r["val_ade"] for r in curve]
    rel = lambda k: round(v[-1] / v[-1 - k] - 1, 4) if len(v) > k else None  # noqa: E731
    if stopped_by is None:
        last3 = rel(3)
        stopped_by = ("patience" if len(v) < epoch_cap else
                      "flat" if last3 is not None and abs(last3) < FLAT else "epoch_cap")
    return {"stopped_by": stopped_by, "converged": stopped_by in ("patience", "flat"), "epochs_run": len(v),
            "epoch_cap": epoch_cap, "best_val_ade": round(min(v), 4), "last_epoch_change": rel(1),
            "last_3_epochs_change": rel(3)}


T_95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}
"""Student's t, two-sided 95 %, by degrees of freedom (more than 10: 1.96)."""


def spread(values: list[float]) -> dict:
    """A model's seeds: mean, spread (max − min), sample std.

    >>> spread([0.442, 0.388, 0.467])
    {'mean': 0.4323, 'spread': 0.079, 'std': 0.0404, 'seeds': [0.442, 0.388, 0.467]}
    """
    return {"mean": round(statistics.mean(values), 4), "spread": round(max(values) - min(values), 4),
            "std": round(statistics.stdev(values), 4) if len(values) > 1 else 0.0, "seeds": values}


def paired(a: dict[int, float], b: dict[int, float], a_name: str, b_name: str) -> dict | None:
    """``a`` − ``b`` seed by seed, over the seeds both have (the same seed: the same data order, the
    same region dropout draws), with the mean, std, spread and a paired t-test of the differences,
    and a verdict from the numbers: which is better on average, whether in every seed, and whether
    the mean difference stands out of the seeds' noise (|t| above the two-sided 95 % value).

    >>> r = paired({0: 0.442, 1: 0.388, 2: 0.467}, {0: 0.446, 1: 0.388, 2: 0.405}, "anyd", "concat")
    >>> r["differences"], r["mean"], r["better"], r["every_seed"], r["significant"]
    ([-0.004, 0.0, 0.062], 0.0193, 'concat', False, False)
    >>> r["ratio_of_means"]
    1.0468
    >>> paired({0: 0.44, 1: 0.45, 2: 0.46}, {0: 0.64, 1: 0.63, 2: 0.66}, "anyd", "planner")["significant"]
    True
    """
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    d = [round(a[s] - b[s], 4) for s in seeds]
    mean = statistics.mean(d)
    std = statistics.stdev(d) if len(d) > 1 else 0.0
    t = mean / (std / math.sqrt(len(d))) if std > 0 else (math.inf if mean else 0.0)
    crit = T_95.get(len(d) - 1, 1.96) if len(d) > 1 else math.inf
    better = a_name if mean < 0 else b_name if mean > 0 else None
    mean_a, mean_b = statistics.mean(a[s] for s in seeds), statistics.mean(b[s] for s in seeds)
    return {"a": a_name, "b": b_name, "seeds": seeds, "differences": d, "mean": round(mean, 4), "std": round(std, 4),
            "spread": round(max(d) - min(d), 4), "min": min(d), "max": max(d),
            "t": round(t, 3) if math.isfinite(t) else None, "t_95": crit if math.isfinite(crit) else None,
            "ratio_of_means": round(mean_a / mean_b, 4), "better": better,
            "every_seed": better is not None and all((x < 0) == (mean < 0) and x != 0 for x in d),
            "significant": better is not None and abs(t) > crit}


def verdict(p: dict, unit: str = "m") -> str:
    """``paired``'s result in words, every claim made from its numbers.

    >>> r = paired({0: 0.442, 1: 0.388, 2: 0.467}, {0: 0.446, 1: 0.388, 2: 0.405}, "AnyD", "concat")
    >>> print(verdict(r))  # doctest: +NORMALIZE_WHITESPACE
    concat is better than AnyD on average, by 0.019 m (AnyD − concat per seed 0, 1, 2: -0.004, +0.000, +0.062 m;
    std 0.037 m), but not in every seed, and within the seeds' noise (paired t = 0.91, |t| < 4.30 for 95 % at 2
    degrees of freedom)
    """
    per_seed = ", ".join(f"{x:+.3f}" for x in p["differences"])
    seeds = ", ".join(map(str, p["seeds"]))
    numbers = (f"{p['a']} − {p['b']} per seed {seeds}: {per_seed} {unit}; std {p['std']:.3f} {unit}")
    if p["better"] is None:
        return f"{p['a']} and {p['b']} are level on average ({numbers})"
    worse = p["b"] if p["better"] == p["a"] else p["a"]
    out = f"{p['better']} is better than {worse} on average, by {abs(p['mean']):.3f} {unit} ({numbers})"
    out += ", in every seed" if p["every_seed"] else ", but not in every seed"
    if p["t"] is None or p["t_95"] is None:
        return out + (", with too few seeds for a test" if p["t_95"] is None else ", the same difference in every seed")
    df = len(p["seeds"]) - 1
    dof = f"{df} degree{'s' if df != 1 else ''} of freedom"
    if p["significant"]:
        return out + f", and beyond the seeds' noise (paired t = {abs(p['t']):.2f}, above {p['t_95']:.2f} for 95 % at {dof})"
    return out + f", and within the seeds' noise (paired t = {abs(p['t']):.2f}, |t| < {p['t_95']:.2f} for 95 % at {dof})"


def _by_seed(models: dict, kind: str, key: str = "test") -> dict[int, float]:
    return {m["seed"]: m[key]["ade"] for m in models.values() if m["model"] == kind and key in m}


def build(bench: Path, runs: Path, eval_gps: dict, eval_city: dict | None, command: str, epoch_cap: int | None = None,
          wall_time: dict | None = None) -> dict:
    ds = json.loads((bench / "dataset.json").read_text())
    models = {}
    for name, summ in eval_gps["models"].items():
        info = _run_info(_run_dir(runs, name))
        kind, seed = model_and_seed(name)
        entry = {"model": kind, "seed": seed, **{k: v for k, v in info.items() if k != "curve" and v is not None},
                 "test": _scores(summ)}
        if eval_city and name in eval_city.get("models", {}):
            entry["test_city_only"] = _scores(eval_city["models"][name])
        models[name] = entry
    kinds = [k for k in MODELS if any(m["model"] == k for m in models.values())]
    kinds += sorted({m["model"] for m in models.values()} - set(kinds))
    by_model = {}
    for kind in kinds:
        gps = _by_seed(models, kind)
        block = {"seeds": sorted(gps), **{k: v for k, v in spread([gps[s] for s in sorted(gps)]).items() if k != "seeds"},
                 "ade_seeds": [gps[s] for s in sorted(gps)]}
        city = _by_seed(models, kind, "test_city_only")
        if city:
            block["city_only"] = {k: v for k, v in spread([city[s] for s in sorted(city)]).items() if k != "seeds"}
            block["city_only"]["ade_seeds"] = [city[s] for s in sorted(city)]
        by_model[kind] = block
    seeds = [m for m in models.values() if m["model"] == SEEDED]
    anyd = [m["test"]["ade"] for m in sorted(seeds, key=lambda m: m["seed"])]
    summary = {}
    if anyd:
        mean = statistics.mean(anyd)
        summary["anyd_ade_mean"] = round(mean, 4)
        summary["anyd_ade_seeds"] = anyd
        summary["anyd_ade_spread"] = round(max(anyd) - min(anyd), 4)
        summary["anyd_ade_std"] = round(statistics.stdev(anyd), 4) if len(anyd) > 1 else 0.0
        for base in ("planner", "concat"):  # the mean over the baseline's seeds (one seed in older reports)
            if base in by_model:
                summary[f"{base}_ade"] = by_model[base]["mean"]
                summary[f"anyd_over_{base}"] = round(mean / by_model[base]["mean"], 4)
        city = [m["test_city_only"]["ade"] for m in sorted(seeds, key=lambda m: m["seed"]) if "test_city_only" in m]
        if city:
            summary["anyd_city_only_ade_mean"] = round(statistics.mean(city), 4)
            summary["city_only_over_gps"] = round(statistics.mean(city) / mean, 4)
    planners = [m for m in models.values() if m["model"] == "planner"]
    if anyd and planners and "anyd_city_only_ade_mean" in summary:
        summary["anyd_city_only_over_planner"] = round(summary["anyd_city_only_ade_mean"] / by_model["planner"]["mean"], 4)
    if seeds and planners:
        summary["low_shot"] = _low_shot(ds, seeds, planners)
    summary["by_model"] = by_model
    pairs = {}
    for base in BASELINES:
        if SEEDED in by_model and base in by_model:
            pair = paired(_by_seed(models, SEEDED), _by_seed(models, base), SEEDED, base)
            city_pair = paired(_by_seed(models, SEEDED, "test_city_only"), _by_seed(models, base, "test_city_only"),
                               SEEDED, base)
            if pair:
                pairs[f"{SEEDED}_vs_{base}"] = {**pair, **({"city_only": city_pair} if city_pair else {})}
    if pairs:
        summary["paired"] = pairs
    conf = eval_gps.get("confidence")
    if conf:
        summary["ensemble"] = _confidence(conf)
    conf_city = (eval_city or {}).get("confidence")
    if conf_city:
        summary["ensemble_city_only"] = _confidence(conf_city)
    if epoch_cap:
        conv = {}
        for n in models:
            info = _run_info(_run_dir(runs, n))
            conv[n] = _convergence(info["curve"], epoch_cap, info["stopped_by"])
        summary["convergence"] = conv
    out = {
        "schema": "anyd.table2/1",
        "command": command,
        "benchmark": {"variant": ds.get("variant", "painted"), "generator": ds["generator"], "seed": ds["seed"],
                      "frames": ds["frames"], "labels_sha256": ds["labels_sha256"],
                      "test_frames": sum(ds["counts"]["test"].values())},
        "split": "test",
        "models": models,
        "summary": summary,
    }
    if wall_time is not None:
        out["wall_time"] = wall_time
    return out


NAMES = {"anyd": "AnyD", "concat": "concat", "planner": "planner"}


def _name(kind: str) -> str:
    return NAMES.get(kind, kind)


def markdown(t: dict) -> str:
    names = list(t["models"])
    s = t["summary"]
    by = s.get("by_model") or {}
    kinds = list(by)
    cities = sorted({c for m in t["models"].values() for c in m["test"]["cities"]})
    b = t["benchmark"]

    def mean_city(kind: str, key: str, c: str, what: str) -> float:
        vals = [m[key]["cities"][c][what] for m in t["models"].values() if m["model"] == kind and key in m]
        return statistics.mean(vals)

    def mean_all(kind: str, key: str, what: str) -> float | None:
        vals = [m[key][what] for m in t["models"].values() if m["model"] == kind and key in m]
        return statistics.mean(vals) if vals else None

    lines = [f"# Table 2: test ADE / FDE (m), {b['variant']} benchmark ({b['generator']}, seed {b['seed']}, "
             f"{b['test_frames']} test frames)", "",
             f"Made by `{t['command']}` from `table2.json`; commanded branch, Avg = mean over cities (balanced); "
             "each model is the mean of its seeds (" + "; ".join(f"{_name(k)}: {', '.join(map(str, v['seeds']))}"
                                                          for k, v in by.items()) + ").", "",
             "| city | " + " | ".join(f"{_name(k)} (mean of {len(by[k]['seeds'])})" for k in kinds) + " |",
             "|---|" + "---|" * len(kinds)]
    for c in cities:
        lines.append(f"| {c} | " + " | ".join(f"{mean_city(k, 'test', c, 'ade'):.3f} / {mean_city(k, 'test', c, 'fde'):.3f}"
                                             for k in kinds) + " |")
    lines.append("| **Avg** | " + " | ".join(f"**{mean_all(k, 'test', 'ade'):.3f}** / {mean_all(k, 'test', 'fde'):.3f}"
                                             for k in kinds) + " |")
    if all("test_city_only" in t["models"][n] for n in names):
        lines.append("| Avg, city only (no GPS) | " + " | ".join(
            f"{mean_all(k, 'test_city_only', 'ade'):.3f} / {mean_all(k, 'test_city_only', 'fde'):.3f}" for k in kinds) + " |")
    conv = s.get("convergence", {})
    lines += ["", "Every run:", "", "| run | ADE / FDE (GPS) | city only | epochs run (best) | stopped by | "
              "training s (s/epoch) |", "|---|---|---|---|---|---|"]
    for n in names:
        m = t["models"][n]
        city = f"{m['test_city_only']['ade']:.3f} / {m['test_city_only']['fde']:.3f}" if "test_city_only" in m else ""
        stop = conv.get(n, {}).get("stopped_by", m.get("stopped_by", ""))
        lines.append(f"| {n} | {m['test']['ade']:.3f} / {m['test']['fde']:.3f} | {city} | {m['epochs_run']} "
                     f"({m['best_epoch']}) | {stop.replace('_', ' ')} | {m['train_seconds']:.0f} ({m['seconds_per_epoch']}) |")
    lines.append("")
    for k, v in by.items():
        lines.append(f"- {_name(k)}, mean of {len(v['seeds'])} seeds: balanced ADE **{v['mean']:.3f}** (seeds "
                     f"{', '.join(f'{x:.3f}' for x in v['ade_seeds'])}; spread {v['spread']:.3f}, std {v['std']:.3f})"
                     + (f"; city only {v['city_only']['mean']:.3f} (spread {v['city_only']['spread']:.3f})"
                        if "city_only" in v else "") + ".")
    if "anyd_ade_mean" in s and not by:  # a report from before by_model
        lines.append(f"- AnyD, mean of {len(s['anyd_ade_seeds'])} seeds: balanced ADE **{s['anyd_ade_mean']:.3f}** "
                     f"(seeds {', '.join(f'{v:.3f}' for v in s['anyd_ade_seeds'])}; spread {s['anyd_ade_spread']:.3f}, "
                     f"std {s['anyd_ade_std']:.3f}).")
    for base in ("concat", "planner"):
        pr = s.get("paired", {}).get(f"anyd_vs_{base}")
        if pr:
            named = {**pr, "a": "AnyD", "b": base, "better": _name(pr["better"]) if pr["better"] else None}
            lines.append(f"- AnyD / {base}: **{pr['ratio_of_means']:.3f}×** (means {s['anyd_ade_mean']:.3f} / "
                         f"{s[f'{base}_ade']:.3f}). Paired over the seeds: " + verdict(named) + ".")
            cp = pr.get("city_only")
            if cp and base == "concat":
                named = {**cp, "a": "AnyD", "b": base, "better": _name(cp["better"]) if cp["better"] else None}
                lines.append(f"- With the city only, AnyD / {base}: {cp['ratio_of_means']:.3f}×; " + verdict(named) + ".")
        elif f"anyd_over_{base}" in s:
            lines.append(f"- AnyD / {base}: **{s[f'anyd_over_{base}']:.3f}×** ({base} {s[f'{base}_ade']:.3f}).")
    if "city_only_over_gps" in s:
        lines.append(f"- AnyD with the city only (every frame on its city-level id, as without GPS): "
                     f"{s['anyd_city_only_ade_mean']:.3f}, {s['city_only_over_gps']:.3f}× the ADE with GPS"
                     + (f", **{s['anyd_city_only_over_planner']:.3f}×** the planner's." if "anyd_city_only_over_planner" in s else "."))
    for city, e in s.get("low_shot", {}).items():
        lines.append(f"- Low-shot {city} ({e['train_frames']} training frames): AnyD {e['anyd_ade_mean']:.3f} with GPS"
                     + (f", {e['anyd_city_only_ade_mean']:.3f} city only" if "anyd_city_only_ade_mean" in e else "")
                     + f"; planner {e['planner_ade']:.3f} ({e['anyd_over_planner']:.3f}×).")
    if "ensemble" in s:
        e = s["ensemble"]
        lines.append(f"- {_ensemble(e.get('members'))}: balanced ADE {e['balanced_ade']:.3f}; Spearman(variance, error) "
                     f"**{e['spearman']:.3f}**; the lowest-variance 50% have **{e['ratio_at_50']:.3f}×** the ADE of all "
                     f"({e['ade_all']:.3f} m over all frames).")
    if "ensemble_city_only" in s:
        e = s["ensemble_city_only"]
        lines.append(f"- The same ensemble with the city only: balanced ADE {e['balanced_ade']:.3f}; Spearman(variance, error) "
                     f"**{e['spearman']:.3f}**; the lowest-variance 50% have {e['ratio_at_50']:.3f}× the ADE of all.")
    if conv:
        stopped = [c["stopped_by"] for c in conv.values()]
        n_conv = sum(c["converged"] for c in conv.values())
        lines.append(f"- Convergence (validation ADE; a run converges by patience or a flat curve, under "
                     f"{FLAT:.1%} over its last three epochs): {n_conv} of {len(conv)} runs ("
                     + ", ".join(f"{stopped.count(k)} {k.replace('_', ' ')}" for k in ("patience", "flat", "epoch_cap")
                                 if k in stopped) + "); " + "; ".join(
            f"{n} {c['stopped_by'].replace('_', ' ')} after {c['epochs_run']} (last epoch {_pct(c['last_epoch_change'])}, "
            f"last 3 {_pct(c['last_3_epochs_change'])})" for n, c in conv.items()) + ".")
    if t.get("wall_time"):
        w = t["wall_time"]
        lines.append(f"- Wall time: {w['total_s'] / 60:.1f} min for the whole pipeline (steps side by side counted once); "
                     + ", ".join(f"{k} {v:.0f} s" for k, v in w["steps_s"].items() if v is not None)
                     + (f" (reused: {', '.join(w['adopted'])})" if w.get("adopted") else "") + ".")
    return "\n".join(lines) + "\n"


def _ensemble(n: int | None) -> str:
    """``Three-seed ensemble`` of AnyD, by its members' count (reports from before it: ``The AnyD ensemble``)."""
    words = {2: "Two", 3: "Three", 4: "Four", 5: "Five"}
    return f"{words.get(n, n)}-seed ensemble of AnyD" if n else "The AnyD ensemble"


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:+.1f} %"


def learning_curves(t: dict, runs: Path, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    colours = {k: f"C{i}" for i, k in enumerate(t["summary"].get("by_model") or MODELS)}
    styles = ("-", "--", ":", "-.")
    for name in t["models"]:
        kind, seed = model_and_seed(name)
        curve = _run_info(_run_dir(runs, name))["curve"]
        ax.plot([r["epoch"] for r in curve], [r["val_ade"] for r in curve], marker="o", ms=3, label=name,
                color=colours.get(kind), ls=styles[seed % len(styles)])
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation ADE, balanced over cities (m)")
    ax.set_title(f"Learning curves, {t['benchmark']['variant']} benchmark ({t['benchmark']['generator']})")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.report", description=__doc__.split("\n\n")[0])
    p.add_argument("--bench", required=True)
    p.add_argument("--runs", required=True)
    p.add_argument("--eval", required=True, help="evaluate --json of the runs with GPS")
    p.add_argument("--eval-city", help="evaluate --json of the runs with --region-source city")
    p.add_argument("--out", default="training/results")
    p.add_argument("--command", default="training/run_all.sh", help="the command recorded as the numbers' origin")
    p.add_argument("--epoch-cap", type=int, help="the runs' --epochs: says whether each stopped by patience or at the cap")
    p.add_argument("--wall-time", help="a JSON file of the pipeline's step times (anyd_train.table2 writes it)")
    a = p.parse_args(argv)
    try:
        t = build(Path(a.bench), Path(a.runs), json.loads(Path(a.eval).read_text()),
                  json.loads(Path(a.eval_city).read_text()) if a.eval_city else None, a.command, a.epoch_cap,
                  json.loads(Path(a.wall_time).read_text()) if a.wall_time else None)
    except (OSError, KeyError, json.JSONDecodeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table2.json").write_text(json.dumps(t, indent=2) + "\n")
    (out / "table2.md").write_text(markdown(t))
    learning_curves(t, Path(a.runs), out / "learning_curves.png")
    print(markdown(t))
    return 0


if __name__ == "__main__":
    sys.exit(main())
