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


REPO = Path(__file__).resolve().parents[2]


def _committed_map():
    from anyd_train.regions import RegionMap

    return RegionMap.load(REPO / "data" / "regions.json")


def test_mix_tie_gives_each_city_level_row_its_neighbourhoods_trace_shares():
    from anyd_train.model import city_mix_matrix

    rm = _committed_map()
    m = city_mix_matrix(rm, len(rm), "mix")
    for code, level in rm.city_levels().items():
        tops = [r for r in rm.city(code).regions if r.parent is None]
        total = sum(rm.points[r.id] for r in tops)
        for r in tops:
            assert m[level, rm.index[r.id]].item() == pytest.approx(rm.points[r.id] / total)
        assert m[level].sum().item() == pytest.approx(1.0)
    # Only city-level rows mix; a neighbourhood's row is its own.
    neighbourhoods = [rm.index[r.id] for c in rm.cities.values() for r in c.regions]
    assert m[neighbourhoods].abs().sum() == 0


def test_nested_tie_adds_its_city_to_every_region_and_nothing_to_the_city():
    from anyd_train.model import city_mix_matrix

    rm = _committed_map()
    m = city_mix_matrix(rm, len(rm), "nested")
    levels = rm.city_levels()
    for code, city in rm.cities.items():
        for r in city.regions:
            row = m[rm.index[r.id]]
            assert row[levels[code]].item() == 1.0 and row.sum().item() == 1.0
    assert m[list(levels.values())].abs().sum() == 0
    with pytest.raises(ValueError, match="city tie must be one of"):
        city_mix_matrix(rm, len(rm), "other")


@pytest.mark.parametrize("kind", ["mix", "nested"])
def test_a_tied_embedding_is_the_free_one_plus_the_mixture(kind):
    from anyd_train.model import city_mix_matrix

    rm = _committed_map()
    torch.manual_seed(0)
    cfg = ModelConfig(kind="anyd", n_regions=len(rm), input_size=SIZE, geo_residual="region", geo_shift=True,
                      city_tie=True, city_tie_kind=kind)
    model = build_model(cfg, city_mix=city_mix_matrix(rm, len(rm), kind))
    emb = model.geo.embedding
    pit, pit0 = rm.city_levels()["PIT"], rm.index["PIT-0"]
    got = emb(torch.tensor([pit, pit0]))
    w = emb.weight.detach()
    if kind == "mix":
        want_city = w[pit] + sum(emb.city_mix[pit, rm.index[r]] * w[rm.index[r]] for r in ("PIT-0", "PIT-1", "PIT-2"))
        want = torch.stack([want_city, w[pit0]])
    else:
        want = torch.stack([w[pit], w[pit0] + w[pit]])
    assert torch.allclose(got, want, atol=1e-6)
    # The buffer travels with the state dict: a model rebuilt from the config and loaded answers the same.
    again = build_model(ModelConfig.from_dict(cfg.to_dict()))
    again.load_state_dict(model.state_dict())
    x = inputs()
    region = torch.tensor([pit, pit0, rm.city_levels()["SGP"], rm.index["SGP-1"]])
    assert torch.equal(model.eval()(x[0], x[1], region).waypoints, again.eval()(x[0], x[1], region).waypoints)


def test_a_checkpoint_config_from_before_the_new_fields_builds_the_old_model():
    old = {k: v for k, v in ModelConfig(kind="anyd", n_regions=5).to_dict().items()
           if k not in ("geo_residual", "geo_shift", "city_tie", "city_tie_kind")}
    model = build_model(ModelConfig.from_dict(old))
    assert model.geo.residual == "image" and model.geo.shift is None and model.geo.embedding.city_mix is None
    assert set(model.state_dict()) >= {"geo.embedding.weight", "geo.readout.weight"}


def test_the_additive_shift_starts_at_zero_and_depends_on_the_region_once_trained():
    torch.manual_seed(0)
    cfg = ModelConfig(kind="anyd", n_regions=5, input_size=SIZE, geo_residual="region", geo_shift=True)
    model = build_model(cfg).eval()
    plain = build_model(ModelConfig(kind="anyd", n_regions=5, input_size=SIZE, geo_residual="region"))
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("geo.shift.")})
    x = inputs()
    assert torch.equal(model(*x).waypoints, plain.eval()(*x).waypoints)  # β = 0 at the start
    with torch.no_grad():
        model.geo.shift.weight.normal_(0, 1.0)
    a = model(x[0], x[1], torch.zeros(4, dtype=torch.long)).waypoints
    b = model(x[0], x[1], torch.full((4,), 3, dtype=torch.long)).waypoints
    assert (a - b).abs().max() > 1e-3
