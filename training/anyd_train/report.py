"""The committed learning results: ``results/table2.json``, its Markdown table ``table2.md`` and the
learning curves ``learning_curves.png``, made from the runs and evaluations of ``run_all.sh``.

    python -m anyd_train.report --bench .anyd/bench --runs .anyd/runs \\
        --eval .anyd/eval-test-gps.json --eval-city .anyd/eval-test-city.json --out training/results

``table2.json`` holds, per model and seed, the per-city and balanced ADE/FDE on the test split with
GPS (each frame's neighbourhood) and with the city only (each frame's city-level id), the epochs
run and kept, the training wall time, and the benchmark's variant and generator version; then
the summary the README quotes (AnyD vs the planner and concat, the seeds' spread, the ensemble's
confidence). Nothing in it is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

SEEDED = "anyd"
"""Runs named ``anyd-s<N>`` are the AnyD seeds; the others are single-seed baselines."""


def _run_dir(runs: Path, name: str) -> Path:
    """``<runs>/<name>``, or ``<runs>/<name>-s0`` for the single-seed baselines (``planner``)."""
    return runs / name if (runs / name).is_dir() else runs / f"{name}-s0"


def _run_info(run_dir: Path) -> dict:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines() if line.strip()]
    seconds = [r["seconds"] for r in log]
    return {
        "epochs_run": len(log), "best_epoch": metrics["epoch"], "train_seconds": round(sum(seconds), 1),
        "seconds_per_epoch": round(statistics.median(seconds), 1) if seconds else None,
        "val_ade_best": metrics["val"]["ade"],
        "curve": [{"epoch": r["epoch"], "val_ade": r["val_ade"], "train_bc": r["train"]["bc"]} for r in log],
    }


def _scores(summary: dict) -> dict:
    return {"ade": round(summary["ade"], 4), "fde": round(summary["fde"], 4),
            "cities": {c: {"ade": round(v["ade"], 4), "fde": round(v["fde"], 4)} for c, v in sorted(summary["cities"].items())}}


LOW_SHOT = 2
"""How many of the cities with the fewest labelled training frames the summary reports apart."""


def _confidence(conf: dict) -> dict:
    return {"spearman": round(conf["spearman"], 4), "ade_all": round(conf["ade_all"], 4),
            "ratio_at_50": round(conf["ratio_at_50"], 4), "balanced_ade": round(conf["ensemble"]["ade"], 4),
            "risk_coverage": conf["risk_coverage"]}


def _low_shot(ds: dict, seeds: list[dict], planner: dict) -> dict:
    """AnyD (mean of the seeds) against the planner in the cities with the fewest training frames."""
    train = ds["counts"]["train"]
    out = {}
    for city in sorted(train, key=lambda c: train[c])[:LOW_SHOT]:
        gps = statistics.mean(m["test"]["cities"][city]["ade"] for m in seeds)
        entry = {"train_frames": train[city], "planner_ade": planner["test"]["cities"][city]["ade"],
                 "anyd_ade_mean": round(gps, 4), "anyd_over_planner": round(gps / planner["test"]["cities"][city]["ade"], 4)}
        if all("test_city_only" in m for m in seeds):
            entry["anyd_city_only_ade_mean"] = round(statistics.mean(m["test_city_only"]["cities"][city]["ade"] for m in seeds), 4)
        out[city] = entry
    return out


def _convergence(curve: list[dict], epoch_cap: int) -> dict:
    """How a run ended: by patience (fewer epochs than the cap) or at the cap, with the relative
    change of validation ADE over its last epoch and its last three (a flat curve: both small)."""
    v = [r["val_ade"] for r in curve]
    rel = lambda k: round(v[-1] / v[-1 - k] - 1, 4) if len(v) > k else None  # noqa: E731
    return {"stopped_by": "patience" if len(v) < epoch_cap else "epoch_cap", "epochs_run": len(v), "epoch_cap": epoch_cap,
            "best_val_ade": round(min(v), 4), "last_epoch_change": rel(1), "last_3_epochs_change": rel(3)}


def build(bench: Path, runs: Path, eval_gps: dict, eval_city: dict | None, command: str, epoch_cap: int | None = None) -> dict:
    ds = json.loads((bench / "dataset.json").read_text())
    models = {}
    for name, summ in eval_gps["models"].items():
        info = _run_info(_run_dir(runs, name))
        kind, _, seed = name.partition("-s")
        entry = {"model": kind, "seed": int(seed) if seed.isdigit() else 0, **{k: v for k, v in info.items() if k != "curve"},
                 "test": _scores(summ)}
        if eval_city and name in eval_city.get("models", {}):
            entry["test_city_only"] = _scores(eval_city["models"][name])
        models[name] = entry
    seeds = [m for n, m in models.items() if m["model"] == SEEDED]
    anyd = [m["test"]["ade"] for m in seeds]
    summary = {}
    if anyd:
        mean = statistics.mean(anyd)
        summary["anyd_ade_mean"] = round(mean, 4)
        summary["anyd_ade_seeds"] = anyd
        summary["anyd_ade_spread"] = round(max(anyd) - min(anyd), 4)
        summary["anyd_ade_std"] = round(statistics.stdev(anyd), 4) if len(anyd) > 1 else 0.0
        for base in ("planner", "concat"):
            b = next((m for m in models.values() if m["model"] == base), None)
            if b:
                summary[f"{base}_ade"] = b["test"]["ade"]
                summary[f"anyd_over_{base}"] = round(mean / b["test"]["ade"], 4)
        city = [m["test_city_only"]["ade"] for m in seeds if "test_city_only" in m]
        if city:
            summary["anyd_city_only_ade_mean"] = round(statistics.mean(city), 4)
            summary["city_only_over_gps"] = round(statistics.mean(city) / mean, 4)
    planner = next((m for m in models.values() if m["model"] == "planner"), None)
    if anyd and planner and "anyd_city_only_ade_mean" in summary:
        summary["anyd_city_only_over_planner"] = round(summary["anyd_city_only_ade_mean"] / planner["test"]["ade"], 4)
    if seeds and planner:
        summary["low_shot"] = _low_shot(ds, seeds, planner)
    conf = eval_gps.get("confidence")
    if conf:
        summary["ensemble"] = _confidence(conf)
    conf_city = (eval_city or {}).get("confidence")
    if conf_city:
        summary["ensemble_city_only"] = _confidence(conf_city)
    if epoch_cap:
        summary["convergence"] = {n: _convergence(_run_info(_run_dir(runs, n))["curve"], epoch_cap) for n in models}
    return {
        "schema": "anyd.table2/1",
        "command": command,
        "benchmark": {"variant": ds.get("variant", "painted"), "generator": ds["generator"], "seed": ds["seed"],
                      "frames": ds["frames"], "labels_sha256": ds["labels_sha256"],
                      "test_frames": sum(ds["counts"]["test"].values())},
        "split": "test",
        "models": models,
        "summary": summary,
    }


def markdown(t: dict) -> str:
    names = list(t["models"])
    cities = sorted({c for m in t["models"].values() for c in m["test"]["cities"]})
    b = t["benchmark"]
    lines = [f"# Table 2: test ADE / FDE (m), {b['variant']} benchmark ({b['generator']}, seed {b['seed']}, "
             f"{b['test_frames']} test frames)", "",
             f"Made by `{t['command']}` from `table2.json`; commanded branch, Avg = mean over cities (balanced).", "",
             "| city | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for c in cities:
        lines.append(f"| {c} | " + " | ".join(
            f"{t['models'][n]['test']['cities'][c]['ade']:.3f} / {t['models'][n]['test']['cities'][c]['fde']:.3f}" for n in names) + " |")
    lines.append("| **Avg** | " + " | ".join(f"**{t['models'][n]['test']['ade']:.3f}** / {t['models'][n]['test']['fde']:.3f}" for n in names) + " |")
    if all("test_city_only" in t["models"][n] for n in names):
        lines.append("| Avg, city only (no GPS) | " + " | ".join(
            f"{t['models'][n]['test_city_only']['ade']:.3f} / {t['models'][n]['test_city_only']['fde']:.3f}" for n in names) + " |")
    lines.append("| epochs run (best) | " + " | ".join(f"{t['models'][n]['epochs_run']} ({t['models'][n]['best_epoch']})" for n in names) + " |")
    lines.append("| training s (s/epoch) | " + " | ".join(
        f"{t['models'][n]['train_seconds']:.0f} ({t['models'][n]['seconds_per_epoch']})" for n in names) + " |")
    s = t["summary"]
    lines.append("")
    if "anyd_ade_mean" in s:
        lines.append(f"- AnyD, mean of {len(s['anyd_ade_seeds'])} seeds: balanced ADE **{s['anyd_ade_mean']:.3f}** "
                     f"(seeds {', '.join(f'{v:.3f}' for v in s['anyd_ade_seeds'])}; spread {s['anyd_ade_spread']:.3f}, "
                     f"std {s['anyd_ade_std']:.3f}).")
        for base in ("planner", "concat"):
            if f"anyd_over_{base}" in s:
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
        lines.append(f"- Three-seed ensemble: balanced ADE {e['balanced_ade']:.3f}; Spearman(variance, error) "
                     f"**{e['spearman']:.3f}**; the lowest-variance 50% have **{e['ratio_at_50']:.3f}×** the ADE of all "
                     f"({e['ade_all']:.3f} m over all frames).")
    if "ensemble_city_only" in s:
        e = s["ensemble_city_only"]
        lines.append(f"- The same ensemble with the city only: balanced ADE {e['balanced_ade']:.3f}; Spearman(variance, error) "
                     f"**{e['spearman']:.3f}**; the lowest-variance 50% have {e['ratio_at_50']:.3f}× the ADE of all.")
    if "convergence" in s:
        lines.append("- Convergence (validation ADE): " + "; ".join(
            f"{n} {c['stopped_by'].replace('_', ' ')} after {c['epochs_run']} (last epoch {100 * c['last_epoch_change']:+.1f} %, "
            f"last 3 {100 * (c['last_3_epochs_change'] or 0):+.1f} %)" for n, c in s["convergence"].items()) + ".")
    return "\n".join(lines) + "\n"


def learning_curves(t: dict, runs: Path, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    for name in t["models"]:
        curve = _run_info(_run_dir(runs, name))["curve"]
        ax.plot([r["epoch"] for r in curve], [r["val_ade"] for r in curve], marker="o", ms=3, label=name)
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation ADE, balanced over cities (m)")
    ax.set_title(f"Learning curves, {t['benchmark']['variant']} benchmark ({t['benchmark']['generator']})")
    ax.grid(True, alpha=0.3)
    ax.legend()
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
    a = p.parse_args(argv)
    try:
        t = build(Path(a.bench), Path(a.runs), json.loads(Path(a.eval).read_text()),
                  json.loads(Path(a.eval_city).read_text()) if a.eval_city else None, a.command, a.epoch_cap)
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
