"""Displacement errors and the ensemble's confidence evaluation.

ADE = mean L2 distance over the 5 waypoints, FDE = L2 distance at the last one (metres), always on
the frame's commanded branch. City numbers are means over the city's frames; the balanced average
is the mean of the per-city numbers, so large cities do not dominate.

>>> import numpy as np
>>> pred = np.zeros((2, 5, 2)); truth = np.zeros((2, 5, 2)); truth[1, :, 0] = 3.0
>>> ade(pred, truth).tolist(), fde(pred, truth).tolist()
([0.0, 3.0], [0.0, 3.0])
>>> balanced({"A": [0.0], "B": [3.0, 3.0, 3.0]})
1.5
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

COVERAGES = (0.10, 0.25, 0.50, 0.75, 1.00)


def ade(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """[N,5,2] × [N,5,2] → [N]."""
    return np.linalg.norm(pred - truth, axis=-1).mean(-1)


def fde(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pred[:, -1] - truth[:, -1], axis=-1)


def commanded(x: np.ndarray, command: np.ndarray) -> np.ndarray:
    """[N,3,5,2] → [N,5,2], the branch of each frame's command."""
    return x[np.arange(len(x)), command]


def balanced(by_city: dict[str, list[float]]) -> float:
    return float(np.mean([np.mean(v) for v in by_city.values()]))


def per_city(values: np.ndarray, cities: list[str]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = defaultdict(list)
    for v, c in zip(values, cities):
        out[c].append(float(v))
    return dict(out)


def summary(pred: np.ndarray, truth: np.ndarray, command: np.ndarray, cities: list[str]) -> dict:
    """Per-city, balanced and per-command ADE/FDE of [N,3,5,2] predictions on commanded branches.
    Per-command numbers are balanced over the cities too."""
    return summary_commanded(commanded(pred, command), commanded(truth, command), command, cities)


def summary_commanded(p: np.ndarray, t: np.ndarray, command: np.ndarray, cities: list[str]) -> dict:
    """As ``summary`` for [N,5,2] trajectories already on the commanded branch."""
    a, f = ade(p, t), fde(p, t)
    ca, cf = per_city(a, cities), per_city(f, cities)
    out = {
        "ade": balanced(ca), "fde": balanced(cf),
        "cities": {c: {"ade": float(np.mean(ca[c])), "fde": float(np.mean(cf[c])), "frames": len(ca[c])} for c in sorted(ca)},
        "commands": {},
    }
    from . import COMMANDS

    for k, name in enumerate(COMMANDS):
        sel = command == k
        if sel.any():
            cs = [c for c, s in zip(cities, sel) if s]
            out["commands"][name] = {"ade": balanced(per_city(a[sel], cs)), "fde": balanced(per_city(f[sel], cs)), "frames": int(sel.sum())}
    return out


def ensemble_variance(members: np.ndarray, command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """members [M,N,3,5,2] → (variance [N], ensemble mean [N,5,2]) on each frame's commanded branch.
    Variance = mean over waypoints of (var_x + var_y) across members, population (ddof=0) as the
    pseudo-labeller computes it."""
    sel = members[:, np.arange(members.shape[1]), command]  # [M,N,5,2]
    var = sel.var(axis=0, ddof=0).sum(-1).mean(-1)
    return var, sel.mean(0)


def risk_coverage(variance: np.ndarray, error: np.ndarray, coverages=COVERAGES) -> list[dict]:
    """ADE of the kept frames when keeping the lowest-variance fraction (ties broken by index)."""
    order = np.argsort(variance, kind="stable")
    rows = []
    for c in coverages:
        k = max(1, int(round(c * len(order))))
        kept = error[order[:k]]
        rows.append({"coverage": c, "frames": k, "ade": float(kept.mean()), "max_variance": float(variance[order[k - 1]])})
    return rows


def spearman(variance: np.ndarray, error: np.ndarray) -> float:
    # Imported here: scipy.stats is 0.8 s of every trainer process's start (train, finetune, the
    # loop's steps), and only the evaluations rank variance against error.
    from scipy.stats import spearmanr

    return float(spearmanr(variance, error).statistic)
