"""The benchmark's variants: the hidden variant's places cannot be read off the pixels but their
rules change the truth; the look flag changes the pixels and never the truth; the painted
(generator 1.x) variant stays reachable."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_bench import geo_need, probe  # noqa: E402
from anyd_bench.behaviour import city_rules  # noqa: E402
from anyd_bench.generate import Config, GenerateError, generate, main  # noqa: E402

RHT = ("PIT", "MIA", "BOS", "PHX")


def _bench(tmp_path, name, **kw):
    cfg = Config(out=str(tmp_path / name), frames=120, seed=0, cities=["PIT", "SGP"], videos_per_city=0, **kw)
    return Path(cfg.out), generate(cfg, log=None)


def test_look_changes_the_pixels_and_not_the_truth(tmp_path):
    a, ds_a = _bench(tmp_path, "uniform", variant="hidden")
    b, ds_b = _bench(tmp_path, "per-city", variant="hidden", look="per-city")
    assert (ds_a["look"], ds_b["look"]) == ("uniform", "per-city")
    assert ds_a["labels_sha256"] == ds_b["labels_sha256"]
    for split in ("train", "test"):
        assert (a / split / "manifest.jsonl").read_bytes() == (b / split / "manifest.jsonl").read_bytes()
    img = next((a / "train" / "PIT").glob("*.jpg")).name
    assert (a / "train" / "PIT" / img).read_bytes() != (b / "train" / "PIT" / img).read_bytes()


def test_the_variant_changes_the_rules_and_the_truth(tmp_path):
    hidden, ds_h = _bench(tmp_path, "hidden", variant="hidden")
    painted, ds_p = _bench(tmp_path, "painted", variant="painted")
    assert (ds_h["variant"], ds_p["variant"]) == ("hidden", "painted")
    assert ds_h["labels_sha256"] != ds_p["labels_sha256"]
    # hidden: one look and one street layout everywhere; painted: per city and per neighbourhood
    assert city_rules("PIT", "right", "hidden").palette == city_rules("MIA", "right", "hidden").palette
    assert city_rules("PIT", "right", "painted").palette != city_rules("MIA", "right", "painted").palette
    assert len({a["block_m"] for a in ds_h["rules"]["PIT"]["areas"]}) == 1
    assert len({a["block_m"] for a in ds_p["rules"]["PIT"]["areas"]}) == 3
    # hidden: the neighbourhoods' rules differ strongly within a city
    areas = {a["name"]: a for a in ds_h["rules"]["PIT"]["areas"]}
    assert areas["highway"]["speed_norm_mps"] > 2 * areas["downtown"]["speed_norm_mps"]
    assert areas["downtown"]["stop_before_turn"] and not areas["highway"]["stop_before_turn"]


def test_unknown_variant_or_look_is_refused(tmp_path, capsys):
    with pytest.raises(GenerateError, match="unknown --variant"):
        generate(Config(out=str(tmp_path / "x"), frames=60, variant="cartoon"), log=None)
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "y"), "--look", "sepia"])
    assert "invalid choice: 'sepia'" in capsys.readouterr().err


def test_hidden_places_are_invisible_to_a_linear_probe_of_the_pixels():
    hidden = probe.measure("hidden", drives=20, frames_per_drive=3, cities=RHT)
    painted = probe.measure("painted", drives=20, frames_per_drive=3, cities=RHT)
    for name in ("city", "neighbourhood"):
        h, p = hidden[name], painted[name]
        assert h["accuracy"] <= h["chance"] + 0.10, (name, hidden)  # chance + 5 points at full size; small-sample slack
        assert p["accuracy"] >= p["chance"] + 0.25, (name, painted)  # the probe does see what is painted


def test_place_matters_in_the_hidden_variant():
    ade = geo_need.measure(drives=5, frames=20, trees=40, variant="hidden")
    # small sample: the measured ratios (training/results/history.md, "The benchmark generator, measured")
    # are 0.71 and 0.80 at --drives 10, 0.67 and 0.74 at the default 25
    assert ade["city"] < 0.85 * ade["none"] and ade["region"] < 0.95 * ade["city"], ade
