"""The trainer's region indices did not change when its region lookup moved to the `anyd` package:
the adapter (``anyd_train.regions``) against a pure-Python reference — the trainer's own
nearest-centroid code from before (``Reference`` below, kept only as this test's oracle) — on the
committed map's sample frames, on every trace point it was built from, on the generated benchmark's
frames where ``.anyd/bench`` exists, and on random points in and around every city."""

from __future__ import annotations

import json
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train import regions  # noqa: E402
from anyd_train.regions import RegionMap  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
MAP = REPO / "data" / "regions.json"
EARTH_RADIUS_M = 6_371_008.8


class Reference:
    """anyd_train.regions' lookup as it was (the conventions' equirectangular projection about the
    city origin, nearest centroid per level, ties to the earlier region, the nearest origin among
    overlapping extents), over the raw JSON."""

    def __init__(self, raw: dict):
        self.index = {rid: i for i, rid in enumerate(raw["vocabulary"])}
        self.cities = {c["code"]: c for c in raw["cities"]}

    @staticmethod
    def project(c: dict, lat: float, lon: float) -> tuple[float, float]:
        lat0, lon0 = c["origin"]["lat"], c["origin"]["lon"]
        return (EARTH_RADIUS_M * math.radians(lon - lon0) * math.cos(math.radians(lat0)),
                EARTH_RADIUS_M * math.radians(lat - lat0))

    def descend(self, c: dict, lat: float, lon: float) -> int:
        x, y = self.project(c, lat, lon)

        def d2(r: dict) -> float:
            rx, ry = self.project(c, r["centroid"]["lat"], r["centroid"]["lon"])
            return (rx - x) ** 2 + (ry - y) ** 2

        chosen = min((r for r in c["regions"] if r.get("parent") is None), key=d2)
        while children := [r for r in c["regions"] if r.get("parent") == chosen["id"]]:
            chosen = min(children, key=d2)
        return self.index[chosen["id"]]

    def region_of(self, code: str, lat, lon) -> int:
        c = self.cities[code]
        if lat is None or lon is None or not (math.isfinite(lat) and math.isfinite(lon)):
            if code in self.index:
                return self.index[code]
            return self.descend(c, c["origin"]["lat"], c["origin"]["lon"])
        return self.descend(c, lat, lon)

    def lookup(self, lat: float, lon: float) -> int | None:
        if not (math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
            return None
        best = None
        for c in self.cities.values():
            e = c["extent"]
            if e["south"] <= lat <= e["north"] and e["west"] <= lon <= e["east"]:
                x, y = self.project(c, lat, lon)
                if best is None or x * x + y * y < best[0]:
                    best = (x * x + y * y, c)
        return None if best is None else self.descend(best[1], lat, lon)


@pytest.fixture(scope="module")
def maps():
    return RegionMap.load(MAP), Reference(json.loads(MAP.read_text()))


def frames(manifest: Path) -> list[tuple[str, float | None, float | None]]:
    return [(r["city"], r.get("lat"), r.get("lon")) for r in map(json.loads, manifest.read_text().splitlines())]


def assert_same_regions(maps, points) -> int:
    adapter, ref = maps
    differ = [(p, adapter.region_of(*p), ref.region_of(*p)) for p in points if adapter.region_of(*p) != ref.region_of(*p)]
    assert not differ, f"{len(differ)} of {len(points)} frames get another region, e.g. {differ[:5]}"
    return len(points)


def test_the_sample_frames_keep_their_regions(maps):
    assert assert_same_regions(maps, frames(REPO / "data" / "frames" / "manifest.jsonl")) == 330


def test_every_trace_point_keeps_its_region(maps):
    points = []
    for gpx in sorted((REPO / "data" / "traces").glob("*/*.gpx")):
        code = gpx.parent.name
        if code in maps[0].cities:
            points += [(code, float(el.get("lat")), float(el.get("lon"))) for el in ET.parse(gpx).iter() if el.tag.endswith("trkpt")]
    assert assert_same_regions(maps, points) > 10_000


def test_the_generated_benchmark_keeps_its_regions(maps):
    bench = REPO / ".anyd" / "bench"
    manifests = sorted(bench.glob("*/manifest.jsonl"))
    if not manifests:
        pytest.skip("no generated benchmark in .anyd/bench (training/run_all.sh writes it)")
    points = [p for m in manifests for p in frames(m) if p[0] in maps[0].cities]
    assert assert_same_regions(maps, points) > 0


def test_random_points_keep_their_regions_with_and_without_the_city(maps):
    adapter, ref = maps
    rng = np.random.default_rng(0)
    checked = 0
    for code, c in ref.cities.items():
        e = c["extent"]
        dlat, dlon = (e["north"] - e["south"]) / 4, (e["east"] - e["west"]) / 4
        lats = rng.uniform(e["south"] - dlat, e["north"] + dlat, 2_000).tolist()
        lons = rng.uniform(e["west"] - dlon, e["east"] + dlon, 2_000).tolist()
        pts = [(code, a, b) for a, b in zip(lats, lons)] + [(code, None, None), (code, float("nan"), 0.0)]
        checked += assert_same_regions(maps, pts)
        for a, b in zip(lats, lons):
            assert adapter.lookup(a, b) == ref.lookup(a, b), (a, b)
    assert checked == 14 * 2_002
    assert adapter.lookup(float("nan"), 0.0) is None and adapter.lookup(95.0, 0.0) is None


def test_the_adapter_keeps_the_trainers_names(maps):
    adapter, _ = maps
    for name in ("load", "region_of", "lookup", "city_level", "city_levels", "city_region", "city", "check_vocabulary"):
        assert callable(getattr(adapter, name))
    assert adapter.index == {rid: i for i, rid in enumerate(adapter.vocabulary)} and len(adapter) == 56
    assert adapter.content_hash == adapter.native.version and adapter.source == str(MAP)
    assert set(adapter.cities) == set(adapter.city_levels()) and sum(adapter.points.values()) > 0
    tops = [r for r in adapter.city("MIA").regions if r.parent is None]
    assert [adapter.index[r.id] for r in tops] == [r.index for r in tops]
    assert issubclass(regions.RegionMapError, ValueError)


def test_the_module_example_runs():
    import doctest

    result = doctest.testmod(regions)
    assert result.attempted > 0 and result.failed == 0
