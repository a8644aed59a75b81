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
    # Where the region enters the geo transformer (the defaults are the models of anyd ≤ 0.3, so their
    # checkpoints load unchanged; ``anyd_train.train`` builds the new ones):
    # "image": z_h = z_I + Attn_h (the region only steers which image tokens are read);
    # "region": z_h = z_g + Attn_h, a decoder's query-stream residual, so the region reaches the readout.
    geo_residual: str = "image"
    geo_shift: bool = False  # FiLM: F_g = gate ⊗ F + β(e), an additive per-channel shift from the embedding (init 0)
    # Ties between a city's rows of E (``city_mix``, a buffer of the checkpoint; see RegionEmbedding):
    # "mix": the city-level row = its own + the trace-point-weighted mean of its neighbourhoods';
    # "nested": each neighbourhood's row = its own + its city's (a hierarchical embedding).
    city_tie: bool = False
    city_tie_kind: str = "mix"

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


class Fp32Linear(nn.Linear):
    """A linear layer that stays FP32 under CPU autocast (``engine.Speed.bf16``). The waypoint heads
    are one: they regress metres directly (their bias is the mean path, up to 26 m ahead), and BF16's
    8-bit mantissa would round a 26 m output to 0.125 m steps, a quarter of the ADE the runs reach.
    Without autocast (evaluation, export) it is ``nn.Linear``: the same parameters, the same keys."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_autocast_enabled("cpu"):
            with torch.autocast("cpu", enabled=False):
                return super().forward(x.float())
        return super().forward(x)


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


GEO_RESIDUALS = ("image", "region")


CITY_TIES = ("mix", "nested")


class RegionEmbedding(nn.Module):
    """E ∈ R^{G×C}, the region embedding, optionally with a city's rows tied together:
    E_eff = E + M·E with ``city_mix`` M [G,G] from ``city_mix_matrix``. The lookup is E_eff[g] in
    the exported graph too, so every caller that passes the city-level id (the Python evaluation,
    ``anyd pseudolabel``, ``anyd serve``) gets the same answer.

    >>> e = RegionEmbedding(3, 2, tied=True)
    >>> with torch.no_grad():
    ...     _ = e.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]))
    ...     _ = e.city_mix.copy_(torch.tensor([[0, 0, 0], [0, 0, 0], [0.25, 0.75, 0]]))
    >>> e(torch.tensor([2])).tolist()
    [[0.25, 0.75]]
    """

    def __init__(self, n_regions: int, channels: int, tied: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n_regions, channels))  # nn.Embedding's init
        if tied:
            self.register_buffer("city_mix", torch.zeros(n_regions, n_regions))
        else:
            self.city_mix = None

    def forward(self, region: torch.Tensor) -> torch.Tensor:
        table = self.weight if self.city_mix is None else self.weight + self.city_mix @ self.weight
        return F.embedding(region, table)


def city_mix_matrix(region_map, n_regions: int, kind: str = "mix") -> torch.Tensor:
    """M for ``RegionEmbedding``.

    - ``mix``: each city-level id's row holds its top-level neighbourhoods' shares of the city's
      trace points (``points`` in the map; equal shares where none are counted): the city's
      embedding starts from, and moves with, the neighbourhoods it stands for;
    - ``nested``: each region's row holds a 1 at its city-level id: a region's embedding is its
      city's plus its own deviation, so the city's row learns from every frame of the city, and a
      region seen a few hundred times deviates from its city only as far as its frames ask.
    """
    if kind not in CITY_TIES:
        raise ValueError(f"city tie must be one of {', '.join(CITY_TIES)}, got {kind!r}")
    m = torch.zeros(n_regions, n_regions)
    for code, level in region_map.city_levels().items():
        regions = region_map.city(code).regions
        if kind == "nested":
            for r in regions:
                m[region_map.index[r.id], level] = 1.0
            continue
        tops = [r for r in regions if r.parent is None]
        counts = torch.tensor([float(region_map.points.get(r.id, 0)) for r in tops])
        weights = counts / counts.sum() if counts.sum() > 0 else torch.full((len(tops),), 1.0 / len(tops))
        for r, w in zip(tops, weights.tolist()):
            m[level, region_map.index[r.id]] = w
    return m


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

    def __init__(self, channels: int, n_regions: int, d: int, heads: int, mlp_hidden: int, gate_init_std: float = 1e-3,
                 residual: str = "image", shift: bool = False, city_tie: bool = False):
        super().__init__()
        if residual not in GEO_RESIDUALS:
            raise ValueError(f"geo_residual must be one of {', '.join(GEO_RESIDUALS)}, got {residual!r}")
        self.heads, self.d, self.residual = heads, d, residual
        self.embedding = RegionEmbedding(n_regions, channels, city_tie)  # E ∈ R^{G×C}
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
        # FiLM's additive half, β = W·e straight from the region embedding: a region's rules (speed
        # norms, turn rules) shift the trajectory directly, which the gate, reached only through
        # the attention over image tokens, learns slowly. Zero at the start (the gate-only model);
        # W's own gradient, e ⊗ ∂L/∂β, is not small, so it trains at the planner's rate.
        self.shift = nn.Linear(channels, channels) if shift else None
        if self.shift is not None:
            nn.init.zeros_(self.shift.weight)
            nn.init.zeros_(self.shift.bias)

    def tokens(self, values: torch.Tensor) -> torch.Tensor:
        t = values.unsqueeze(-1) * self.token_direction + self.token_position  # [N,C,d]
        return torch.cat([self.alpha.expand(values.shape[0], 1, self.d), t], 1)  # [N,C+1,d]

    def forward(self, feats: torch.Tensor, region: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n, c = feats.shape[:2]
        z_i = self.tokens(self.fc_image(feats.mean((2, 3))))
        e = self.embedding(region)
        z_g = self.tokens(self.fc_region(e))
        t, h, d = c + 1, self.heads, self.d
        # Head-major [H,N,T,d] from the projections on: each head's output projection is then one
        # [H, N·T, d] @ [H, d, d] product (as [N,H,T,d] @ [H,d,d] the broadcast copied W_out N times
        # and its backward summed N copies of its gradient), and nothing is transposed back until
        # the [H,N] head weights. The same values as the [N,H,T,d] order in 0.6× the module's
        # training-step time (``results/history.md``, 2026-12-25).
        q = self.q(self.ln_region(z_g)).view(n, t, h, d).permute(2, 0, 1, 3)  # [H,N,T,d]
        k, v = self.kv(self.ln_image(z_i)).view(n, t, 2, h, d).permute(2, 3, 0, 1, 4).unbind(0)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), -1)  # [H,N,T,T]
        heads_out = ((att @ v).view(h, n * t, d) @ self.out).view(h, n, t, d)
        base = z_g if self.residual == "region" else z_i
        z = base.unsqueeze(0) + heads_out  # [H,N,T,d]
        z = z + self.mlp(self.ln_mlp(z))
        s = self.readout(z).squeeze(-1)  # [H,N,C+1]
        weights = torch.softmax(s[..., 0], 0)  # α̂ [H,N]
        gate = (weights.unsqueeze(-1) * s[..., 1:]).sum(0)  # [N,C]
        out = feats * gate.view(n, c, 1, 1)
        if self.shift is not None:
            out = out + self.shift(e).view(n, c, 1, 1)
        return out, weights.t()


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
            nn.Sequential(nn.Linear(flat, cfg.branch_hidden), nn.ReLU(inplace=True), Fp32Linear(cfg.branch_hidden, N_WAYPOINTS * 2))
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
        self.geo = GeoTransformer(c, cfg.n_regions, cfg.d_model, cfg.heads, cfg.mlp_hidden, cfg.gate_init_std,
                                  cfg.geo_residual, cfg.geo_shift, cfg.city_tie) if cfg.kind == "anyd" else None
        self.embedding = RegionEmbedding(cfg.n_regions, c, cfg.city_tie) if cfg.kind == "concat" else None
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


    def region_embedding(self) -> RegionEmbedding | None:
        return self.geo.embedding if self.geo is not None else self.embedding


def build_model(cfg: ModelConfig, mean_waypoints: torch.Tensor | None = None, city_mix: torch.Tensor | None = None) -> DrivingModel:
    """A new model; ``city_mix`` (``city_mix_matrix``) is required with ``cfg.city_tie`` on a
    region-aware kind (a checkpoint brings its own)."""
    m = DrivingModel(cfg)
    if mean_waypoints is not None:
        m.planner.init_mean(mean_waypoints)
    emb = m.region_embedding()
    if emb is not None and emb.city_mix is not None and city_mix is not None:
        emb.city_mix.copy_(city_mix)
    return m


def count_parameters(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


__all__ = ["ModelConfig", "DrivingModel", "GeoTransformer", "RegionEmbedding", "city_mix_matrix", "CITY_TIES", "Planner", "SmallCNN", "Output", "build_model", "KINDS", "BACKBONES"]
