"""AnyD's training objective: L = L_BC + λc·L_cmd-ct + λg·L_g-ct (AnyD §3.3).

>>> import torch
>>> pred = torch.zeros(4, 3, 5, 2); truth = torch.ones(4, 3, 5, 2)
>>> float(behaviour_cloning(pred, truth, torch.tensor([0, 1, 2, 1])))
10.0
>>> truth[:, 1:] = 2.0  # the masked-out branches are far off: a mask on branch 0 ignores them
>>> mask = torch.tensor([[1.0, 0.0, 0.0]] * 4)
>>> round(float(behaviour_cloning(pred, truth, None, "all")), 3), float(behaviour_cloning(pred, truth, None, "all", mask))
(16.667, 10.0)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

LAMBDA_CMD = 1e-3  # λc, as in the paper
LAMBDA_GEO = 1e-4  # λg, as in the paper


@dataclass
class LossConfig:
    lambda_cmd: float = LAMBDA_CMD
    lambda_geo: float = LAMBDA_GEO
    tau_cmd: float = 1.0  # metres: similarity is −L2 between 10-dim trajectories
    tau_geo: float = 0.1  # on L2-normalised head-weight vectors
    supervise: str = "all"  # "all": L1 on every branch (the benchmark labels all three); "command": the paper's


def _commanded(x: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
    return x[torch.arange(x.shape[0]), command]


def behaviour_cloning(pred: torch.Tensor, truth: torch.Tensor, command: torch.Tensor, supervise: str = "command",
                      mask: torch.Tensor | None = None) -> torch.Tensor:
    """L1 on the waypoints, summed over a trajectory's 10 coordinates and averaged over samples (and
    branches): on the commanded branch (``command``) or on all three branches (``all``). With
    ``all``, ``mask`` [N,3] (1 = labelled) averages over the labelled branches only: a pseudo-labelled
    frame whose filter kept some of its three labels."""
    if supervise == "all":
        per = (pred - truth).abs().sum((-1, -2))
        if mask is None:
            return per.mean()
        return (per * mask).sum() / mask.sum().clamp(min=1.0)
    if supervise == "command":
        return (_commanded(pred, command) - _commanded(truth, command)).abs().sum((-1, -2)).mean()
    raise ValueError(f"supervise must be 'all' or 'command', got {supervise!r}")


def command_contrastive(pred: torch.Tensor, truth: torch.Tensor, command: torch.Tensor, tau: float) -> torch.Tensor:
    """InfoNCE with the true trajectory as anchor: the commanded branch is the positive, the other
    two branches of the same sample are the negatives; similarity = −L2 distance, temperature τ."""
    anchor = _commanded(truth, command).flatten(1)  # [N,10]
    dist = (pred.flatten(2) - anchor.unsqueeze(1)).norm(dim=-1)  # [N,3]
    return F.cross_entropy(-dist / tau, command)


def geo_contrastive(weights: torch.Tensor, region: torch.Tensor, tau: float) -> torch.Tensor:
    """Supervised contrastive loss (Khosla et al. 2020) over the head weights α̂: samples of the same
    region are positives. Anchors without a positive in the batch are skipped (0 if none has one)."""
    z = F.normalize(weights, dim=-1)
    n = z.shape[0]
    sim = z @ z.T / tau
    eye = torch.eye(n, dtype=torch.bool, device=z.device)
    sim = sim.masked_fill(eye, float("-inf"))
    log_prob = sim - torch.logsumexp(sim, dim=1, keepdim=True)
    pos = (region.unsqueeze(0) == region.unsqueeze(1)) & ~eye
    n_pos = pos.sum(1)
    has = n_pos > 0
    if not has.any():
        return weights.sum() * 0.0
    mean_log_prob = torch.where(pos, log_prob, torch.zeros_like(log_prob)).sum(1)[has] / n_pos[has]
    return -mean_log_prob.mean()


def total_loss(out, truth: torch.Tensor, command: torch.Tensor, region: torch.Tensor, cfg: LossConfig,
               mask: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """The weighted sum and its parts (floats, for the log); ``mask`` as in ``behaviour_cloning``."""
    if mask is not None and cfg.supervise != "all":
        raise ValueError("a label mask needs supervise='all'")
    bc = behaviour_cloning(out.waypoints, truth, command, cfg.supervise, mask)
    cmd = command_contrastive(out.waypoints, truth, command, cfg.tau_cmd)
    loss = bc + cfg.lambda_cmd * cmd
    parts = {"bc": bc.item(), "cmd_ct": cmd.item()}
    if out.head_weights is not None:
        geo = geo_contrastive(out.head_weights, region, cfg.tau_geo)
        loss = loss + cfg.lambda_geo * geo
        parts["geo_ct"] = geo.item()
    parts["loss"] = loss.item()
    return loss, parts
