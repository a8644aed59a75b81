"""The model's shapes and conditioning, and the losses' values on inputs with known answers."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train.losses import behaviour_cloning, command_contrastive, geo_contrastive  # noqa: E402
from anyd_train.model import KINDS, ModelConfig, build_model  # noqa: E402

SIZE = (48, 80)


def inputs(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, *SIZE, generator=g), torch.rand(n, generator=g) * 15, torch.randint(0, 5, (n,), generator=g)


@pytest.mark.parametrize("kind", KINDS)
def test_every_variant_predicts_three_branches_of_five_waypoints(kind):
    model = build_model(ModelConfig(kind=kind, n_regions=5, input_size=SIZE)).eval()
    out = model(*inputs())
    assert out.waypoints.shape == (4, 3, 5, 2)
    assert torch.isfinite(out.waypoints).all()
    assert (out.head_weights is not None) == (kind == "anyd")


def _randomise_region_parameters(model):
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "embedding" in name or "readout" in name:
                p.normal_(0, 1.0)


@pytest.mark.parametrize("kind", ["anyd", "concat"])
def test_geo_variants_depend_on_the_region(kind):
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind=kind, n_regions=5, input_size=SIZE)).eval()
    _randomise_region_parameters(model)
    image, speed, _ = inputs()
    a = model(image, speed, torch.zeros(4, dtype=torch.long)).waypoints
    b = model(image, speed, torch.full((4,), 3, dtype=torch.long)).waypoints
    assert (a - b).abs().max() > 1e-3


def test_planner_ignores_the_region():
    model = build_model(ModelConfig(kind="planner", n_regions=5, input_size=SIZE)).eval()
    image, speed, _ = inputs()
    a = model(image, speed, torch.zeros(4, dtype=torch.long)).waypoints
    b = model(image, speed, torch.full((4,), 4, dtype=torch.long)).waypoints
    assert torch.equal(a, b)


def test_head_weights_are_a_convex_mixture_over_three_heads():
    model = build_model(ModelConfig(kind="anyd", n_regions=5, input_size=SIZE)).eval()
    _randomise_region_parameters(model)
    w = model(*inputs()).head_weights
    assert w.shape == (4, 3)
    assert torch.allclose(w.sum(1), torch.ones(4), atol=1e-6) and (w >= 0).all()


def test_planner_starts_near_the_mean_trajectory():
    mean = torch.arange(30, dtype=torch.float32).view(3, 5, 2)
    model = build_model(ModelConfig(kind="anyd", n_regions=5, input_size=SIZE), mean).eval()
    out = model(*inputs()).waypoints
    assert (out - mean).abs().mean() < 1.0


def test_model_refuses_an_unknown_kind():
    with pytest.raises(ValueError, match="unknown model kind 'transformer'"):
        build_model(ModelConfig(kind="transformer"))


def test_behaviour_cloning_is_l1_summed_over_a_trajectory():
    pred = torch.zeros(2, 3, 5, 2)
    truth = torch.zeros(2, 3, 5, 2)
    truth[:, 1] = 0.5  # only the forward branch is off, by 0.5 in all 10 coordinates
    cmd = torch.tensor([1, 1])
    assert behaviour_cloning(pred, truth, cmd, "command").item() == pytest.approx(5.0)
    assert behaviour_cloning(pred, truth, cmd, "all").item() == pytest.approx(5.0 / 3)


def test_command_contrastive_prefers_the_commanded_branch_nearest_the_truth():
    truth = torch.zeros(1, 3, 5, 2)
    good = torch.stack([torch.full((5, 2), 3.0), torch.zeros(5, 2), torch.full((5, 2), -3.0)]).unsqueeze(0)
    bad = good[:, [1, 0, 2]]  # the forward branch is now 3 m off and a negative matches the truth
    cmd = torch.tensor([1])
    assert command_contrastive(good, truth, cmd, 1.0) < 0.01
    assert command_contrastive(bad, truth, cmd, 1.0) > 5.0


def test_geo_contrastive_is_lower_when_same_region_weights_agree():
    region = torch.tensor([0, 0, 1, 1])
    clustered = torch.tensor([[0.9, 0.05, 0.05], [0.85, 0.1, 0.05], [0.05, 0.05, 0.9], [0.1, 0.05, 0.85]])
    mixed = clustered[[0, 2, 1, 3]]
    assert geo_contrastive(clustered, region, 0.1) < geo_contrastive(mixed, region, 0.1) - 1.0
    # no anchor has a positive: nothing to contrast
    assert geo_contrastive(clustered, torch.arange(4), 0.1).item() == 0.0
