"""The trainer's region-map adapter (over the `anyd` package): validation, nearest-centroid lookup
with refinements, and agreement with `anyd regions lookup` on the committed map."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train import synthetic  # noqa: E402
from anyd_train.regions import RegionMap, RegionMapError, city_level_map  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture()
def raw(tmp_path):
    return synthetic.write_region_map(tmp_path / "regions.json")


def test_nearest_centroid_in_the_city(raw):
    m = RegionMap(raw)
    lat, lon, _ = synthetic.CITIES["AAA"]
    assert m.vocabulary[m.region_of("AAA", lat, lon - 0.01)] == "AAA-0"
    assert m.vocabulary[m.region_of("AAA", lat, lon + 0.01)] == "AAA-1"
    assert m.vocabulary[m.lookup(lat + 0.01, lon + 0.02)] == "AAA-1"
    assert m.lookup(lat, lon + 1.0) is None  # outside every extent
    assert m.lookup(float("nan"), lon) is None


def test_unknown_position_uses_the_city_level_id(raw):
    m = RegionMap(raw)
    assert m.vocabulary[m.region_of("BBB", None, None)] == "BBB"
    assert m.region_of("AAA", float("nan"), 0.0) == m.city_level("AAA") == m.index["AAA"]


def test_without_city_level_ids_an_unknown_position_uses_the_region_nearest_the_city_origin(tmp_path):
    raw = synthetic.write_region_map(tmp_path / "old.json", city_level=False)
    raw["cities"][1]["regions"][1]["centroid"]["lon"] -= 0.02  # BBB-1 is now nearer the origin
    m = RegionMap(synthetic.seal(raw))
    assert m.city_level("BBB") is None and m.city_levels() == {}
    assert m.vocabulary[m.region_of("BBB", None, None)] == "BBB-1"
    assert m.city_region("BBB") == m.index["BBB-1"]


def test_lookup_descends_into_refinements(raw):
    lat, lon, _ = synthetic.CITIES["AAA"]
    city = raw["cities"][0]
    city["regions"] += [
        {"id": "AAA-1.0", "parent": "AAA-1", "centroid": {"lat": lat + 0.01, "lon": lon + 0.025}, "points": 1},
        {"id": "AAA-1.1", "parent": "AAA-1", "centroid": {"lat": lat - 0.01, "lon": lon + 0.025}, "points": 1},
    ]
    raw["vocabulary"] += ["AAA-1.0", "AAA-1.1"]
    m = RegionMap(synthetic.seal(raw))
    assert m.vocabulary[m.region_of("AAA", lat + 0.005, lon + 0.02)] == "AAA-1.0"
    assert m.vocabulary[m.region_of("AAA", lat - 0.005, lon + 0.02)] == "AAA-1.1"
    # a child that is nearer than its parent's sibling is only reachable through its parent
    assert m.vocabulary[m.region_of("AAA", lat, lon - 0.02)] == "AAA-0"


def test_retired_ids_keep_their_vocabulary_slot(raw):
    raw["vocabulary"].append("AAA-2")
    with pytest.raises(RegionMapError, match='vocabulary id "AAA-2" belongs to no city \\(neither a region, nor retired, nor a city code\\)'):
        RegionMap(raw)
    raw["cities"][0]["retired"] = ["AAA-2"]
    m = RegionMap(synthetic.seal(raw))
    assert len(m) == 7 and m.index["AAA-2"] == 6


def test_a_map_edited_by_hand_or_of_another_schema_is_refused(raw, tmp_path):
    edited = dict(raw, generator="by hand")
    with pytest.raises(RegionMapError, match="content hash mismatch"):
        RegionMap(edited, "edited.json")
    (tmp_path / "future.json").write_text(json.dumps(dict(raw, schema="anyd.regions/2")))
    with pytest.raises(RegionMapError, match=r'future.json: unknown schema "anyd.regions/2" \(this build reads "anyd.regions/1"\)'):
        RegionMap.load(tmp_path / "future.json")
    with pytest.raises(RegionMapError, match="reading region map .*missing.json"):
        RegionMap.load(tmp_path / "missing.json")
    assert RegionMap(synthetic.seal(edited)).content_hash != raw["content_hash"]


def test_checkpoint_vocabulary_mismatch_names_the_first_difference(raw):
    m = RegionMap(raw, "regions.json")
    with pytest.raises(RegionMapError, match=r"first difference at index 2: 'BBB-1' vs 'BBB-0'"):
        m.check_vocabulary(["AAA-0", "AAA-1", "BBB-1", "BBB-0"], "checkpoint x")


def test_city_level_map_has_one_region_per_city(raw):
    cities = RegionMap(city_level_map(RegionMap(raw)))
    assert cities.vocabulary == ["AAA-0", "BBB-0", "AAA", "BBB"]
    lat, lon, _ = synthetic.CITIES["BBB"]
    assert cities.region_of("BBB", lat, lon + 0.04) == 1


def _anyd_binary():
    for p in (REPO / "target" / "debug" / "anyd", REPO / "target" / "release" / "anyd"):
        if p.is_file():
            return p
    return None


def test_lookup_agrees_with_the_anyd_cli_on_the_committed_map():
    map_path = REPO / "data" / "regions.json"
    if not map_path.is_file():
        pytest.skip("data/regions.json is not built yet (anyd regions build --out data/regions.json)")
    exe = _anyd_binary()
    if exe is None:
        pytest.skip("the anyd binary is not built (cargo build -p anyd)")
    m = RegionMap.load(map_path)
    rng = np.random.default_rng(0)
    points = []
    for city in m.cities.values():
        west, south, east, north = city.extent
        points += [(r.lat, r.lon) for r in city.regions]
        points += [(rng.uniform(south, north), rng.uniform(west, east)) for _ in range(8)]
    # one process for all points: `-` reads lat,lon lines from stdin, one JSON answer per line
    proc = subprocess.run([str(exe), "regions", "lookup", "--map", str(map_path), "--json", "-"],
                          input="".join(f"{lat!r},{lon!r}\n" for lat, lon in points), capture_output=True, text=True, timeout=120)
    if "not built yet" in proc.stderr:
        pytest.skip(f"`anyd regions lookup` is not implemented in {exe}: {proc.stderr.strip()}")
    answers = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(answers) == len(points), proc.stderr
    checked = 0
    for (lat, lon), out in zip(points, answers):
        mine = m.lookup(lat, lon)
        if mine is None:
            assert out.get("region") is None, (lat, lon, out)
            continue
        assert (out["region"], out["index"]) == (m.vocabulary[mine], mine), (lat, lon, out)
        checked += 1
    assert checked >= len(m.cities)
