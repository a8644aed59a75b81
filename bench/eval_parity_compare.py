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

Distances (metres) are compared by absolute difference; the variances (m²: each risk–coverage
row's largest kept variance, where the issue's "1e-3 m" has no meaning) by relative difference,
both against the one tolerance. Prints one row per number and the largest difference of each kind.
"""
import json
import sys


def rows(rust: dict, py: dict):
    """(name, rust value, python value, kind): kind is "exact", "m" (metres) or "rel" (m²)."""
    r, p = rust["commanded"], py["confidence"]
    pe = p["ensemble"]
    yield "frames", r["frames"], p["frames"], "exact"
    yield "ADE balanced over cities", r["ade"], pe["ade"], "m"
    yield "FDE balanced over cities", r["fde"], pe["fde"], "m"
    yield "ADE mean over frames", r["ade_mean"], p["ade_all"], "m"
    for c in sorted(set(r["cities"]) | set(pe["cities"])):
        rc, pc = r["cities"].get(c), pe["cities"].get(c)
        if rc is None or pc is None:
            yield f"{c} present", rc is not None, pc is not None, "exact"
            continue
        yield f"{c} frames", rc["labels"], pc["frames"], "exact"
        yield f"{c} ADE", rc["ade"], pc["ade"], "m"
        yield f"{c} FDE", rc["fde"], pc["fde"], "m"
    if len(r["risk_coverage"]) != len(p["risk_coverage"]):
        yield "risk-coverage rows", len(r["risk_coverage"]), len(p["risk_coverage"]), "exact"
    for rr, pr in zip(r["risk_coverage"], p["risk_coverage"]):
        k = f"keep {rr['coverage'] * 100:.0f}%"
        yield f"{k} coverage", rr["coverage"], pr["coverage"], "exact"
        yield f"{k} frames", rr["frames"], pr["frames"], "exact"
        yield f"{k} ADE", rr["ade"], pr["ade"], "m"
        yield f"{k} max variance (m²)", rr["max_variance"], pr["max_variance"], "rel"


def difference(a: float, b: float, kind: str) -> float:
    """Absolute for distances, relative for variances."""
    d = abs(float(a) - float(b))
    return d / max(abs(float(b)), 1e-12) if kind == "rel" else d


def main() -> int:
    rust = json.load(open(sys.argv[1]))
    py = json.load(open(sys.argv[2]))
    tol = float(sys.argv[3]) if len(sys.argv) > 3 else 1e-3
    label = sys.argv[4] if len(sys.argv) > 4 else ""
    if rust.get("commanded") is None:
        print(f"{sys.argv[1]}: no commanded-branch numbers (does the truth file give each frame's command?)")
        return 1
    worst = {"m": (0.0, "-"), "rel": (0.0, "-")}
    exact_bad = []
    print(f"{'':<28} {'rust':>12} {'python':>12} {'diff':>14}")
    for name, a, b, kind in rows(rust, py):
        if kind == "exact":
            ok = a == b
            print(f"{name:<28} {a!s:>12} {b!s:>12} {'' if ok else 'DIFFERS':>14}")
            if not ok:
                exact_bad.append(name)
            continue
        d = difference(a, b, kind)
        if d > worst[kind][0]:
            worst[kind] = (d, name)
        print(f"{name:<28} {a:>12.6f} {b:>12.6f} {d:>10.2e} {'m' if kind == 'm' else 'rel'}")
    (dm, nm), (dv, nv) = worst["m"], worst["rel"]
    verdict = "ok" if dm <= tol and dv <= tol and not exact_bad else "FAIL"
    print(f"{label}max |rust - python| = {dm:.2e} m ({nm}), variances {dv:.2e} relative ({nv}); "
          f"tolerance {tol:g}: {verdict}" + (f"; counts differ: {', '.join(exact_bad)}" if exact_bad else ""))
    return 0 if verdict == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
