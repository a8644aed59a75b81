"""Tests of the patchwork variant (training/anyd_bench/patchwork.py, PATCHWORK.md): the layout's
rules in every paper city, the speed law across patch borders, drives that cross them, traffic
that ignores the types, and a --small generation whose place truth and traces the label-only
simulation reproduces."""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_bench import patchwork  # noqa: E402
from anyd_bench.cities import PAPER_CITIES, load_cities, owner  # noqa: E402
from anyd_bench.generate import Config, generate, simulate_places  # noqa: E402
from anyd_bench.patchwork import MIN_PER_TYPE, MIN_SIDE, PATCHES, TYPES, PatchworkWorld, touching  # noqa: E402
from anyd_bench.scene import Drive  # noqa: E402

TABLE = load_cities()


@pytest.fixture(scope="module")
def worlds():
    return {c: PatchworkWorld(TABLE[c], TABLE) for c in PAPER_CITIES}


def test_every_city_is_a_patchwork_by_the_rules(worlds):
    for code, w in worlds.items():
        info, n = w.patch_info, w.grid.half
        assert n == patchwork.HALF_NODES, code  # every paper city holds the full grid
        assert PATCHES[0] <= len(info) <= PATCHES[1], code
        # the patches tile the grid: every intersection in exactly one
        cover = np.zeros((2 * n + 1, 2 * n + 1), int)
        for p in info:
            cover[p.i0 + n:p.i1 + n + 1, p.j0 + n:p.j1 + n + 1] += 1
            assert p.i1 - p.i0 + 1 >= MIN_SIDE and p.j1 - p.j0 + 1 >= MIN_SIDE, (code, p)
        assert (cover == 1).all(), code
        counts = Counter(p.type for p in info)
        assert set(counts) == set(TYPES) and min(counts.values()) >= MIN_PER_TYPE, (code, counts)
        for a in info:
            for b in info:
                if a.index < b.index and touching((a.i0, a.i1, a.j0, a.j1), (b.i0, b.i1, b.j0, b.j1)):
                    assert a.type != b.type, (code, a, b)
        sizes = sorted(p.nodes for p in info)
        assert sizes[-1] >= 2 * sizes[0], (code, sizes)  # unequal sizes
        # the grid's corners are in the city, for the region lookup too
        edge = (n + 0.5) * w.grid.rules.block_m
        for sx in (-1, 1):
            for sy in (-1, 1):
                assert owner(TABLE, *w.city.to_latlon(sx * edge, sy * edge)) == code
    # the layouts differ between cities (a function of the city code)
    assert len({tuple((p.type, p.i0, p.i1, p.j0, p.j1) for p in w.patch_info) for w in worlds.values()}) == len(worlds)


def test_one_look_everywhere(worlds):
    w = worlds["PIT"]
    stop = {p.geo.stop_offset for p in w.patches}
    assert stop == {w.grid.geo.stop_offset}  # one stop-line distance: the image does not tell the type
    assert len({(p.rules.block_m, p.rules.lane_w, p.rules.parked_per_100m, p.rules.light_cycle_s, p.key)
                for p in w.patches}) == 1
    radii = {p.rules.name: p.geo.far_radius for p in w.patches}
    assert radii["downtown"] < radii["residential"] < radii["highway"]  # the rules still differ


def _crossings(w, drives, frames=40):
    """Per drive, the patches its frames (1 s apart) are in, and (speed, patch) per frame."""
    out = []
    for i in range(drives):
        d = Drive(w, 0, i)
        out.append([(fr.speed, w.place_of(fr.xy)[0]) for fr in d.run(frames, 10)])
    return out


def test_drives_cross_borders_and_the_speed_law_follows_the_patch(worlds):
    w = worlds["DTW"]
    drives = _crossings(w, 40)
    crossing = [d for d in drives if len({p for _, p in d}) > 1]
    assert len(crossing) >= 4, len(crossing)
    # each frame's speed is within its patch's norm (a drive starts at up to 1.1x its norm and
    # brakes at 6 m/s²: give the first frame slack); every speed above a patch's norm would be a bug
    norm = {p.index: p.rules.speed_norm for p in w.patches}
    for d in drives:
        for speed, p in d[1:]:
            assert speed <= norm[p] + 0.05, (speed, norm[p])
    by_type = {t: [s for d in drives for s, p in d if w.patches[p].rules.name == t] for t in TYPES}
    assert np.mean(by_type["downtown"]) < np.mean(by_type["highway"]), {t: np.mean(v) for t, v in by_type.items()}


def test_a_slower_patch_ahead_is_braked_for_before_its_border(worlds):
    w = worlds["PHX"]
    found = 0
    for i in range(200):
        d = Drive(w, 0, i)
        last = None
        for _ in range(600):
            here = w.place_of(d.route.pose(d.s)[0])[0]
            if last is not None and here != last:
                slow, fast = w.patches[here].rules.speed_norm, w.patches[last].rules.speed_norm
                if slow < fast - 3.0:
                    assert d.v <= slow + 0.5, (i, d.v, slow, fast)  # at the new norm at the border
                    found += 1
            last = here
            d.step()
        if found >= 3:
            break
    assert found >= 3


def test_where_drives_start_ignores_the_types(monkeypatch):
    code = "ATX"
    first = [Drive(w, 0, i).route.crossings[0].node for w in [PatchworkWorld(TABLE[code], TABLE)] for i in range(50)]
    real = patchwork.layout

    def shuffled(code, half):  # the same patches, their types rotated
        info = real(code, half)
        return [patchwork.PatchInfo(p.index, TYPES[(TYPES.index(p.type) + 1) % 3], p.i0, p.i1, p.j0, p.j1) for p in info]

    monkeypatch.setattr(patchwork, "layout", shuffled)
    other = PatchworkWorld(TABLE[code], TABLE)
    assert [p.rules.name for p in other.patches] != [p.type for p in real(code, other.grid.half)]
    assert [Drive(other, 0, i).route.crossings[0].node for i in range(50)] == first


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("patchwork")
    cfg = Config(out=str(out), frames=150, seed=5, cities=["PIT", "SGP", "MTV"], videos_per_city=1,
                 video_seconds=1.0, variant="patchwork", trace_drives=4)
    return out, cfg, generate(cfg, log=None)


def test_small_generation_has_its_place_truth_and_traces(small, tmp_path):
    out, cfg, ds = small
    assert ds["variant"] == "patchwork" and ds["look"] == "uniform" and ds["patchwork"]["version"] == 1
    truth = [json.loads(line) for line in (out / "place_truth.jsonl").read_text().splitlines()]
    man = [json.loads(line) for s in ("train", "val", "test", "pool") for line in
           (out / s / "manifest.jsonl").read_text().splitlines()]
    assert sorted(t["id"] for t in truth) == sorted(m["id"] for m in man)
    for code in cfg.cities:
        patches = ds["rules"][code]["patches"]
        assert PATCHES[0] <= len(patches) <= PATCHES[1]
        assert {t["patch"] for t in truth if t["city"] == code} <= {p["index"] for p in patches}
    # the label-only simulation gives the same places and writes the same traces
    sim = simulate_places(cfg, traces_out=tmp_path)
    assert [{k: r[k] for k in ("id", "city", "split", "patch", "type")} for r in sim] == truth
    by_id = {m["id"]: m for m in man}
    assert all((r["lat"], r["lon"]) == (by_id[r["id"]]["lat"], by_id[r["id"]]["lon"]) for r in sim)
    for code in cfg.cities:
        rel = f"traces/{code}/sim-drives.gpx"
        assert (tmp_path / rel).read_bytes() == (out / rel).read_bytes(), rel
        # 4 trace-only drives in every city, whatever its size
        assert (out / rel).read_text().count(f"<name>{code}-trace-") == 4


def test_patchwork_frames_lie_in_the_grid_and_hidden_frames_do_not(small, tmp_path):
    out, cfg, ds = small
    half_m = {c: (ds["rules"][c]["half_nodes"] + 0.5) * ds["rules"][c]["block_m"] for c in cfg.cities}
    pw = simulate_places(cfg)
    hidden = simulate_places(Config(out="", frames=150, seed=5, cities=cfg.cities, videos_per_city=0))
    assert [r["id"] for r in hidden] == [r["id"] for r in pw]  # the same plan of drives and frames

    def inside(r):
        x, y = TABLE[r["city"]].to_xy(r["lat"], r["lon"])
        return max(abs(x), abs(y)) <= half_m[r["city"]]

    assert all(inside(r) for r in pw)
    assert sum(not inside(r) for r in hidden) > 0.3 * len(hidden)  # the hidden areas lie 4.5-7 km out
    # a hidden benchmark has neither the place truth nor the patchwork block (its bytes: test_generate.py)
    ds_h = generate(Config(out=str(tmp_path / "h"), frames=150, seed=5, cities=cfg.cities, videos_per_city=0), log=None)
    assert "patchwork" not in ds_h and not (tmp_path / "h" / "place_truth.jsonl").exists()
    assert ds_h["labels_sha256"] != ds["labels_sha256"]
