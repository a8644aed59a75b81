#!/usr/bin/env python3
"""Compares `anyd pseudolabel eval --json` with `python -m anyd_train.evaluate --json` on the same
frames, number by number, and fails when any differs by more than the tolerance.

usage: eval_parity_compare.py RUST.json PYTHON.json [TOL=1e-3] [LABEL]

Both sides are compared on the definitions of the training code's evaluation (anyd_train.metrics),
which the Rust report carries under `commanded` (kept and rejected labels: run with `--keep 1.0` or
not, the whole set is scored): ADE/FDE on each frame's commanded branch, per city (frame-weighted
within a city) and their balanced mean (mean of the per-city numbers), the plain frame-weighted
mean ADE, and the risk–coverage rows (lowest ensemble variance first, ties by manifest order,
k = round-half-even(coverage · N)) with their ADE and largest kept variance. The Rust report's
all-branch numbers (`overall`, `per_city`, `risk_coverage`) have no Python counterpart and are not
compared. Frame counts must be equal exactly.

Prints one row per number and the largest absolute difference (metres; m² for variances).
"""
import json
import sys


def rows(rust: dict, py: dict):
    r, p = rust["commanded"], py["confidence"]
    pe = p["ensemble"]
    yield "frames", r["frames"], p["frames"], True
    yield "ADE balanced over cities", r["ade"], pe["ade"], False
    yield "FDE balanced over cities", r["fde"], pe["fde"], False
    yield "ADE mean over frames", r["ade_mean"], p["ade_all"], False
    cities = sorted(set(r["cities"]) | set(pe["cities"]))
    for c in cities:
        rc, pc = r["cities"].get(c), pe["cities"].get(c)
        if rc is None or pc is None:
            yield f"{c} present", rc is not None, pc is not None, True
            continue
        yield f"{c} frames", rc["labels"], pc["frames"], True
        yield f"{c} ADE", rc["ade"], pc["ade"], False
        yield f"{c} FDE", rc["fde"], pc["fde"], False
    if len(r["risk_coverage"]) != len(p["risk_coverage"]):
        yield "risk-coverage rows", len(r["risk_coverage"]), len(p["risk_coverage"]), True
    for rr, pr in zip(r["risk_coverage"], p["risk_coverage"]):
        k = f"keep {rr['coverage'] * 100:.0f}%"
        yield f"{k} coverage", rr["coverage"], pr["coverage"], True
        yield f"{k} frames", rr["frames"], pr["frames"], True
        yield f"{k} ADE", rr["ade"], pr["ade"], False
        yield f"{k} max variance (m²)", rr["max_variance"], pr["max_variance"], False


def main() -> int:
    rust = json.load(open(sys.argv[1]))
    py = json.load(open(sys.argv[2]))
    tol = float(sys.argv[3]) if len(sys.argv) > 3 else 1e-3
    label = sys.argv[4] if len(sys.argv) > 4 else ""
    if rust.get("commanded") is None:
        print(f"{sys.argv[1]}: no commanded-branch numbers (does the truth file give each frame's command?)")
        return 1
    worst, worst_name, exact_bad = 0.0, "", []
    print(f"{'':<28} {'rust':>12} {'python':>12} {'|diff|':>10}")
    for name, a, b, exact in rows(rust, py):
        if exact:
            ok = a == b
            print(f"{name:<28} {a!s:>12} {b!s:>12} {'' if ok else 'DIFFERS':>10}")
            if not ok:
                exact_bad.append(name)
            continue
        d = abs(float(a) - float(b))
        if d > worst:
            worst, worst_name = d, name
        print(f"{name:<28} {a:>12.6f} {b:>12.6f} {d:>10.2e}")
    verdict = "ok" if worst <= tol and not exact_bad else "FAIL"
    print(f"{label}max |rust - python| = {worst:.3e} ({worst_name}); tolerance {tol:g}: {verdict}"
          + (f"; counts differ: {', '.join(exact_bad)}" if exact_bad else ""))
    return 0 if verdict == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
