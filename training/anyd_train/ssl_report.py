"""The report of ``anyd_train.ssl``: ``ssl.json`` (every number), ``ssl.md`` (made from it) and the
plots, from the files the loop's steps wrote (it runs nothing itself).

    python -m anyd_train.ssl_report --out .anyd/ssl --results training/results
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from . import COMMANDS

MODELS = ("cl", "cl-continued", "ssl-unfiltered", "ssl-filtered")
LABELS = {"cl": "CL (supervised)", "cl-continued": "CL + same steps, labelled only",
          "ssl-unfiltered": "SSL-unfiltered (all pseudo-labels)", "ssl-filtered": "SSL-filtered (kept pseudo-labels)"}


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def _models_table(eval_json: dict, seeds: list[int]) -> dict:
    out = {}
    for m in MODELS:
        runs = [eval_json["models"].get(f"{m}-s{s}") for s in seeds]
        if any(r is None for r in runs):
            continue
        cities = sorted(runs[0]["cities"])
        out[m] = {
            "ade": float(np.mean([r["ade"] for r in runs])),
            "fde": float(np.mean([r["fde"] for r in runs])),
            "ade_per_seed": [r["ade"] for r in runs],
            "fde_per_seed": [r["fde"] for r in runs],
            "cities": {c: {"ade": float(np.mean([r["cities"][c]["ade"] for r in runs])),
                           "fde": float(np.mean([r["cities"][c]["fde"] for r in runs])),
                           "frames": runs[0]["cities"][c]["frames"]} for c in cities},
        }
    return out


def build(out: Path, args, run_names: list[str]) -> dict:
    """Gather the loop's outputs under ``out`` into the report object."""
    out = Path(out)
    seeds = list(args.seeds)
    ds = json.loads((out / "bench" / "dataset.json").read_text())
    pool = json.loads((out / "pool" / "pool.json").read_text())
    summary = json.loads((out / "pseudo" / "summary.json").read_text())
    pl_eval = json.loads((out / "pseudo-eval.json").read_text())
    cal = json.loads((out / "calib" / "calibrated" / "summary.json").read_text())
    cal_all = json.loads((out / "calib" / "all-eval.json").read_text()) if (out / "calib" / "all-eval.json").is_file() else None
    evals = {src: json.loads((out / f"eval-test-{src}.json").read_text()) for src in ("gps", "city")}
    kept = _jsonl(out / "pseudo" / "labels.jsonl")
    rejected = _jsonl(out / "pseudo" / "rejected.jsonl")
    failed = _jsonl(out / "pseudo" / "failed.jsonl")
    steps = {p.stem: json.loads(p.read_text()) for p in sorted((out / "steps").glob("*.json"))}

    tables = {src: _models_table(e, seeds) for src, e in evals.items()}
    cl = tables["gps"]["cl"]["ade"]
    gains = {src: {m: 1.0 - t[m]["ade"] / t["cl"]["ade"] for m in t if m != "cl"} for src, t in tables.items()}
    train_counts = ds["counts"]["train"]
    per_city_gain = {c: 1.0 - tables["gps"]["ssl-filtered"]["cities"][c]["ade"] / v["ade"]
                     for c, v in tables["gps"]["cl"]["cities"].items()}

    by_city = {c: {"kept": 0, "rejected": 0} for c in pool["counts"]}
    by_command = {c: {"kept": 0, "rejected": 0} for c in COMMANDS}
    for recs, key in ((kept, "kept"), (rejected, "rejected")):
        for r in recs:
            by_city.setdefault(r["city"], {"kept": 0, "rejected": 0})[key] += 1
            by_command[r["command"]][key] += 1
    for d in (*by_city.values(), *by_command.values()):
        d["kept_fraction"] = d["kept"] / max(1, d["kept"] + d["rejected"])
    kept_frames = len({r["id"] for r in kept})
    ft = {}
    for m in ("ssl-filtered", "ssl-unfiltered", "cl-continued"):
        p = out / "runs" / f"{m}-s{seeds[0]}" / "metrics.json"
        if p.is_file():
            mt = json.loads(p.read_text())
            ft[m] = {k: mt[k] for k in ("steps", "batch", "lr", "pseudo_share", "pseudo_frames", "pseudo_labels")}

    wall = {k: v["seconds"] for k, v in steps.items()}
    # steps ran side by side: the run's time is the union of their intervals, plus the recorded
    # time of outputs adopted from an earlier run of the same command
    adopted = {k: v["adopted"] for k, v in steps.items() if v.get("adopted")}
    spans = [(v["started"], v["finished"]) for v in steps.values() if "started" in v and not v.get("adopted")]
    spans += [(a["finished"] - a["seconds"], a["finished"]) for a in adopted.values()
              if a.get("seconds") is not None and a.get("finished") is not None]
    total, end = 0.0, float("-inf")
    for a, b in sorted(spans):
        total += max(0.0, b - max(a, end))
        end = max(end, b)
    report = {
        "schema": "anyd.ssl-report/1",
        "command": args.command,
        "settings": {"size": args.size, "seed": args.seed, "seeds": seeds, "variant": args.variant,
                     "region_dropout": args.region_dropout, "target_ratio": args.target_ratio, "steps": args.steps,
                     "lr": args.lr, "pseudo_share": args.pseudo_share},
        "benchmark": {"generator": ds["generator"], "labels_sha256": ds["labels_sha256"], "train": train_counts,
                      "train_frames": sum(train_counts.values()), "test_frames": sum(ds["counts"]["test"].values())},
        "pool": {"frames": sum(pool["counts"].values()), "per_city": pool["counts"], "clips": sum(pool["clips"].values()),
                 "fps": pool["config"]["fps"], "gps": pool["config"]["gps"],
                 "times_train_split": sum(pool["counts"].values()) / sum(train_counts.values())},
        "calibration": {"target_ade": cal["filter"]["calibrate"]["target_ade"], "threshold": cal["threshold"],
                        "labels": cal["labels"], "kept": cal["kept"],
                        "all_labels_ade": cal_all["all_labels"]["ade"] if cal_all else None,
                        "kept_ade": (cal.get("calibration") or {}).get("chosen", {}).get("ade"),
                        "score_p50": cal["score_quantiles"].get("p50"), "score_p90": cal["score_quantiles"].get("p90")},
        "pseudo_labels": {
            "frames": summary["frames"], "labels": summary["labels"], "kept": summary["kept"],
            "rejected": summary["rejected"], "failed": summary["failed"], "failed_records": len(failed),
            "kept_frames": kept_frames, "threshold": summary["threshold"], "filter": summary["filter"],
            "warnings": summary.get("warnings", []), "score_quantiles": summary["score_quantiles"],
            "kept_ade": pl_eval["overall"]["ade"], "kept_fde": pl_eval["overall"]["fde"],
            "all_ade": pl_eval["all_labels"]["ade"], "all_fde": pl_eval["all_labels"]["fde"],
            "kept_over_all_ade": pl_eval["overall"]["ade"] / pl_eval["all_labels"]["ade"],
            "by_city": by_city, "by_command": by_command,
            "kept_ade_per_city": {c: m["ade"] for c, m in pl_eval["per_city"].items()},
            "risk_coverage": pl_eval["risk_coverage"],
        },
        "retraining": ft,
        "test": {src: {"models": t, "gain_over_cl": gains[src]} for src, t in tables.items()},
        "per_city_gain_ssl_filtered": per_city_gain,
        "targets": {
            "ssl_filtered_gain_ge_8pct": gains["gps"].get("ssl-filtered", 0.0) >= 0.08,
            "ssl_filtered_beats_unfiltered": tables["gps"]["ssl-filtered"]["ade"] < tables["gps"]["ssl-unfiltered"]["ade"],
            "kept_ade_le_0_6_all": pl_eval["overall"]["ade"] <= 0.6 * pl_eval["all_labels"]["ade"],
        },
        "cl_ade": cl,
        "wall_time": {"steps_s": wall, "total_s": round(total, 1), "adopted": adopted,
                      "unknown": sorted(k for k, v in adopted.items() if v.get("seconds") is None)},
        "runs": run_names,
    }
    return report


def _fmt_gain(g: float) -> str:
    return f"{g * 100:+.1f} %"


def markdown(r: dict) -> str:
    t, g = r["test"]["gps"]["models"], r["test"]["gps"]["gain_over_cl"]
    tc, gc = r["test"]["city"]["models"], r["test"]["city"]["gain_over_cl"]
    pl, cal, pool = r["pseudo_labels"], r["calibration"], r["pool"]
    lines = [
        "# Semi-supervised AnyD: CL vs SSL on the benchmark",
        "",
        f"Made by `{r['command']}` ({r['wall_time']['total_s'] / 60:.0f} min wall time); every number "
        "is in [`ssl.json`](ssl.json). Test split, ADE / FDE (m) of the commanded branch, balanced over the cities, "
        f"mean of {len(r['settings']['seeds'])} seeds (each SSL model is retrained on top of the CL model of its seed).",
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
    lines += ["", "Per city (ADE, GPS), with the labelled training frames and the pool frames per city:", "",
              "| city | train | pool | kept labels | CL | CL+steps | SSL-unfiltered | SSL-filtered | gain |",
              "|---|---|---|---|---|---|---|---|---|"]
    train = r["benchmark"]["train"]
    for c in sorted(t["cl"]["cities"], key=lambda c: train.get(c, 0)):
        row = [t[m]["cities"][c]["ade"] for m in MODELS]
        bc = pl["by_city"].get(c, {"kept_fraction": 0.0})
        lines.append(f"| {c} | {train.get(c, 0)} | {pool['per_city'].get(c, 0)} | {bc['kept_fraction']:.0%} | "
                     + " | ".join(f"{v:.3f}" for v in row) + f" | {_fmt_gain(r['per_city_gain_ssl_filtered'][c])} |")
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
    ft = r["retraining"].get("ssl-filtered", {})
    if ft:
        lines += ["", "## Retraining", "",
                  f"{ft['steps']} steps of {ft['batch']} frames, lr {ft['lr']} (cosine to 0), on top of each CL seed; "
                  f"{ft['pseudo_share']:.0%} of each batch pseudo-labelled for the SSL models "
                  f"(filtered: {ft['pseudo_frames']} frames, {ft['pseudo_labels']} labels; unfiltered: "
                  f"{r['retraining'].get('ssl-unfiltered', {}).get('pseudo_labels', 0)} labels); a branch whose label "
                  "the filter rejected is masked out of the loss."]
    lines += ["", "## Targets", ""]
    lines += [f"- {k}: {'met' if v else 'NOT met'}" for k, v in r["targets"].items()]
    lines += ["", "## Wall time", "", "| step | s |", "|---|---|"]
    lines += [f"| {k} | {'(reused, time unknown)' if v is None else f'{v:.0f}'}"
              f"{' (reused)' if k in r['wall_time']['adopted'] and v is not None else ''} |"
              for k, v in r["wall_time"]["steps_s"].items()]
    lines += [f"| **whole run** (steps side by side counted once) | {r['wall_time']['total_s']:.0f} |", "",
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
    w = 0.8 / len(MODELS)
    for i, m in enumerate(m for m in MODELS if m in t):
        ax.bar(np.arange(len(cities)) + (i - 1.5) * w, [t[m]["cities"][c]["ade"] for c in cities], w, label=LABELS[m])
    ax.set_xticks(np.arange(len(cities)), [f"{c}\n{train.get(c, 0)}" for c in cities])
    ax.set_xlabel("city (labelled training frames), fewest first")
    ax.set_ylabel("test ADE (m), mean of seeds")
    ax.set_title("CL vs SSL per city (commanded branch, with GPS)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(results / "ssl_cities.png")
    plt.close(fig)

    pl = r["pseudo_labels"]
    rows = pl["risk_coverage"]
    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=110)
    ax.plot([x["coverage"] for x in rows], [x["ade"] for x in rows], marker=".", label="pool labels, lowest score first")
    cov = pl["kept"] / max(1, pl["labels"])
    ax.axvline(cov, color="tab:red", ls="--", label=f"calibrated threshold {pl['threshold']:.4g} m² ({cov:.0%} kept)")
    ax.axhline(pl["all_ade"], color="grey", ls=":", label=f"all labels: ADE {pl['all_ade']:.3f} m")
    ax.axhline(r["calibration"]["target_ade"], color="tab:orange", ls="-.",
               label=f"calibration target ADE {r['calibration']['target_ade']:.3f} m (validation frames)")
    ax.plot([cov], [pl["kept_ade"]], "o", color="tab:red", label=f"kept: ADE {pl['kept_ade']:.3f} m")
    ax.set_xlabel("coverage (fraction of labels kept)")
    ax.set_ylabel("ADE of kept labels vs held-back truth (m)")
    ax.set_title("Risk–coverage of the pool's pseudo-labels")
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
    ax.set_title(f"Kept pseudo-labels per city (threshold {pl['threshold']:.4g} m²)")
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
    p.add_argument("--out", required=True, help="the loop's --out (its settings.json says how it ran)")
    p.add_argument("--results", required=True)
    a = p.parse_args(argv)
    settings = argparse.Namespace(**json.loads((Path(a.out) / "settings.json").read_text()))
    from .ssl import VARIANTS

    names = [f"{v}-s{s}" for v in ("cl", *VARIANTS) for s in settings.seeds]
    write(build(Path(a.out), settings, names), Path(a.results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
