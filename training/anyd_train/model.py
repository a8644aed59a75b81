"""The AnyD model (backbone φ → geo-conditional transformer → planner) and its two baselines.

All three variants share the backbone and the planner and take the same inputs, so they are
trained and evaluated the same way:

- ``anyd``: the geo-conditional transformer modulates the image features channel-wise per region;
- ``concat``: the region embedding is tiled and concatenated to the image features;
- ``planner``: no geo input (the ``region`` argument is ignored).

>>> import torch
>>> m = build_model(ModelConfig(kind="anyd", n_regions=4, input_size=(32, 56)))
>>> out = m(torch.rand(2, 3, 32, 56), torch.tensor([4.0, 9.0]), torch.tensor([0, 3]))
>>> tuple(out.waypoints.shape), tuple(out.head_weights.shape)
((2, 3, 5, 2), (2, 3))
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from . import COMMANDS, N_WAYPOINTS
from .mobilenet import MobileNetV2Backbone

# ImageNet statistics: the normalisation happens inside the model (inputs are RGB in [0, 1]).
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
SPEED_SCALE = 10.0  # m/s → order 1 for the planner's speed plane
KINDS = ("anyd", "concat", "planner")
BACKBONES = ("small-cnn", "mobilenet_v2")


@dataclass
class ModelConfig:
    """Everything needed to rebuild a model from a checkpoint."""

    kind: str = "anyd"
    n_regions: int = 1
    input_size: tuple[int, int] = (48, 80)
    backbone: str = "small-cnn"  # or "mobilenet_v2" (ImageNet-pretrained, projected to C)
    channels: int = 16  # C: channels of the backbone's features F (small: the transformer has C+1 tokens)
    d_model: int = 128  # d: width of the transformer tokens
    heads: int = 3  # H
    mlp_hidden: int = 128
    planner_channels: int = 64
    branch_hidden: int = 128
    gate_init_std: float = 1e-3  # std of the geo readout's initial weights (bias 1: the gate starts at ≈ 1)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        d["input_size"] = tuple(d["input_size"])
        return cls(**d)

    @property
    def architecture(self) -> str:
        name = {"anyd": "anyd-geo-transformer", "concat": "anyd-concat", "planner": "anyd-planner"}[self.kind]
        return f"{name}/{self.backbone}"


class Output(NamedTuple):
    waypoints: torch.Tensor  # [N,3,5,2] metres, branches in COMMANDS order
    head_weights: torch.Tensor | None  # [N,H] α̂ (anyd only), the input of the geo contrastive loss


def conv_bn(cin: int, cout: int, k: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SmallCNN(nn.Module):
    """Backbone φ: four stride-2 stages, so a 48×80 frame gives F of C×3×5. Sized so that three
    models label a batch of 32 frames in a fraction of a second on two CPU cores."""

    def __init__(self, channels: int):
        super().__init__()
        self.layers = nn.Sequential(
            conv_bn(3, 16, 3, 2), conv_bn(16, 32, 3, 2), conv_bn(32, 64, 3, 2), conv_bn(64, channels, 3, 2),
        )
        self.channels = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


def build_backbone(cfg: ModelConfig) -> nn.Module:
    """The backbone φ named by ``cfg.backbone``, randomly initialised (``mobilenet_v2``: call
    ``load_imagenet_weights()`` on it for the ImageNet weights)."""
    if cfg.backbone == "small-cnn":
        return SmallCNN(cfg.channels)
    if cfg.backbone == "mobilenet_v2":
        return MobileNetV2Backbone(cfg.channels)
    raise ValueError(f"unknown backbone {cfg.backbone!r} (available: {', '.join(BACKBONES)})")


class GeoTransformer(nn.Module):
    """Geo-conditional transformer module (AnyD §3.2).

    Tokens: each of the C values of FC(Pool(F)) (image) or FC(e) (region, e = gᵀE) becomes a
    d-dim token (value × learned direction + learned channel position), preceded by the learned
    region token α: z_I, z_g ∈ R^{(C+1)×d}. Each of the H heads is a full-width attention with
    queries from LN(z_g) and keys/values from LN(z_I); heads stay separate:
    z_h = z_I + Attn_h, ẑ_h = z_h + MLP(LN(z_h)), read out to C+1 scalars per head. The first
    scalar is the head's weight α̂_h (softmax over heads, so the mixture is convex), the other C
    modulate F channel-wise: F_g = Σ_h α̂_h ẑ_{h,2:C+1} ⊗ F.
    """

    def __init__(self, channels: int, n_regions: int, d: int, heads: int, mlp_hidden: int, gate_init_std: float = 1e-3):
        super().__init__()
        self.heads, self.d = heads, d
        self.embedding = nn.Embedding(n_regions, channels)  # E ∈ R^{G×C}
        self.fc_image = nn.Linear(channels, channels)
        self.fc_region = nn.Linear(channels, channels)
        self.alpha = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.token_direction = nn.Parameter(torch.randn(channels, d) * 0.02)
        self.token_position = nn.Parameter(torch.randn(channels, d) * 0.02)
        self.ln_image = nn.LayerNorm(d)
        self.ln_region = nn.LayerNorm(d)
        self.q = nn.Linear(d, heads * d)
        self.kv = nn.Linear(d, 2 * heads * d)
        self.out = nn.Parameter(torch.randn(heads, d, d) / math.sqrt(d))
        self.ln_mlp = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, mlp_hidden), nn.GELU(), nn.Linear(mlp_hidden, d))
        self.readout = nn.Linear(d, 1)
        # Start near the identity modulation (every channel × 1, heads equal) so training begins
        # from the plain planner and learns the regional deviations. The weights' std sets how
        # much gradient reaches the region path (E, FC(e), the queries) at the start: ∝ the weights.
        nn.init.normal_(self.readout.weight, std=gate_init_std)
        nn.init.ones_(self.readout.bias)

    def tokens(self, values: torch.Tensor) -> torch.Tensor:
        t = values.unsqueeze(-1) * self.token_direction + self.token_position  # [N,C,d]
        return torch.cat([self.alpha.expand(values.shape[0], 1, self.d), t], 1)  # [N,C+1,d]

    def forward(self, feats: torch.Tensor, region: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n, c = feats.shape[:2]
        z_i = self.tokens(self.fc_image(feats.mean((2, 3))))
        z_g = self.tokens(self.fc_region(self.embedding(region)))
        t, h, d = c + 1, self.heads, self.d
        q = self.q(self.ln_region(z_g)).view(n, t, h, d).transpose(1, 2)  # [N,H,T,d]
        kv = self.kv(self.ln_image(z_i)).view(n, t, 2, h, d).permute(2, 0, 3, 1, 4)  # [2,N,H,T,d]
        k, v = kv[0], kv[1]
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), -1)  # [N,H,T,T]
        z = z_i.unsqueeze(1) + (att @ v) @ self.out  # per-head output projection, [N,H,T,d]
        z = z + self.mlp(self.ln_mlp(z))
        s = self.readout(z).squeeze(-1)  # [N,H,C+1]
        weights = torch.softmax(s[..., 0], -1)  # α̂ [N,H]
        gate = (weights.unsqueeze(-1) * s[..., 1:]).sum(1)  # [N,C]
        return feats * gate.view(n, c, 1, 1), weights


class Planner(nn.Module):
    """A 3×3 conv fuses the (conditioned) features with a speed plane; three command branches each
    regress 5 BEV waypoints directly. The last layer's bias starts at the training set's mean
    trajectory per branch so that SGD starts from a sensible plan."""

    def __init__(self, cin: int, spatial: tuple[int, int], cfg: ModelConfig):
        super().__init__()
        self.fuse = nn.Sequential(
            nn.Conv2d(cin + 1, cfg.planner_channels, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cfg.planner_channels), nn.ReLU(inplace=True),
        )
        flat = cfg.planner_channels * spatial[0] * spatial[1]
        self.branches = nn.ModuleList(
            nn.Sequential(nn.Linear(flat, cfg.branch_hidden), nn.ReLU(inplace=True), nn.Linear(cfg.branch_hidden, N_WAYPOINTS * 2))
            for _ in COMMANDS
        )

    def init_mean(self, mean_waypoints: torch.Tensor) -> None:
        with torch.no_grad():
            for b, branch in enumerate(self.branches):
                branch[-1].bias.copy_(mean_waypoints[b].reshape(-1))
                branch[-1].weight.mul_(0.1)

    def forward(self, feats: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        n, _, hh, ww = feats.shape
        plane = (speed / SPEED_SCALE).view(n, 1, 1, 1).expand(n, 1, hh, ww)
        x = self.fuse(torch.cat([feats, plane], 1)).flatten(1)
        return torch.stack([br(x).view(n, N_WAYPOINTS, 2) for br in self.branches], 1)


class DrivingModel(nn.Module):
    """image [N,3,H,W] RGB in [0,1], speed [N] m/s, region [N] int64 → ``Output``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.kind not in KINDS:
            raise ValueError(f"unknown model kind {cfg.kind!r} (available: {', '.join(KINDS)})")
        if cfg.n_regions < 1:
            raise ValueError("a model needs at least one region")
        self.cfg = cfg
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1))
        self.backbone = build_backbone(cfg)
        with torch.no_grad():
            spatial = tuple(self.backbone(torch.zeros(1, 3, *cfg.input_size)).shape[2:])
        c = cfg.channels
        self.geo = GeoTransformer(c, cfg.n_regions, cfg.d_model, cfg.heads, cfg.mlp_hidden, cfg.gate_init_std) if cfg.kind == "anyd" else None
        self.embedding = nn.Embedding(cfg.n_regions, c) if cfg.kind == "concat" else None
        self.planner = Planner(2 * c if cfg.kind == "concat" else c, spatial, cfg)

    def forward(self, image: torch.Tensor, speed: torch.Tensor, region: torch.Tensor) -> Output:
        feats = self.backbone((image - self.mean) / self.std)
        weights = None
        if self.geo is not None:
            feats, weights = self.geo(feats, region)
        elif self.embedding is not None:
            e = self.embedding(region)[:, :, None, None].expand(-1, -1, *feats.shape[2:])
            feats = torch.cat([feats, e], 1)
        return Output(self.planner(feats, speed), weights)


def build_model(cfg: ModelConfig, mean_waypoints: torch.Tensor | None = None) -> DrivingModel:
    m = DrivingModel(cfg)
    if mean_waypoints is not None:
        m.planner.init_mean(mean_waypoints)
    return m


def count_parameters(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


__all__ = ["ModelConfig", "DrivingModel", "GeoTransformer", "Planner", "SmallCNN", "Output", "build_model", "KINDS", "BACKBONES"]
