"""Tests of the benchmark generator (training/anyd_bench): labels, place-dependent rules,
splits, determinism, errors, GPS, videos and the committed sample under data/."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_bench import COMMANDS  # noqa: E402
from anyd_bench.cities import PAPER_CITIES, load_cities, owner  # noqa: E402
from anyd_bench.generate import Config, GenerateError, generate, main, parse_fractions, simulate_labels  # noqa: E402
from anyd_bench.scene import EPOCH, CityWorld, Drive  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "data"


def test_doc_examples():
    import doctest
    import importlib

    for name in ("cities", "behaviour", "scene", "render", "traces", "generate", "geo_need", "probe"):
        mod = importlib.import_module(f"anyd_bench.{name}")
        result = doctest.testmod(mod)
        assert result.attempted > 0 and result.failed == 0, name


def test_executed_turns_are_never_replaced_by_straight():
    table = load_cities()
    world = CityWorld(table["DTW"], table)
    turned = 0
    for i in range(40):
        d = Drive(world, 0, i)
        for _ in range(300):
            k = d.route.next_crossing(d.s)
            c = d.route.crossings[k]
            if c.kind != "straight":
                assert d.feasible(k, c.kind)
                turned += 1
            d.step()
    assert turned > 100


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def labels():
    """Label-only simulation of every paper city (no rendering)."""
    return simulate_labels(Config(out="", frames=4000, seed=3))


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    cfg = Config(out=str(out), frames=150, seed=5, cities=["PIT", "SGP", "MTV"], videos_per_city=1, video_seconds=2.0)
    ds = generate(cfg, log=None)
    return out, ds


def test_label_shapes_and_ranges(labels):
    table = load_cities()
    for split, recs in labels.items():
        assert recs["truth"], split
        for man, tru in zip(recs["manifest"], recs["truth"]):
            assert man["id"] == tru["id"] and man["city"] == tru["city"] and man["command"] == tru["command"]
            assert tru["command"] in COMMANDS
            assert 0.0 <= man["speed"] <= 31.0
            for c in COMMANDS:
                w = np.asarray(tru["waypoints"][c])
                assert w.shape == (5, 2) and np.isfinite(w).all()
                assert (w[:, 1] >= -0.01).all(), (tru["id"], c, w)  # never backwards
                assert (np.abs(w[:, 0]) <= 40.0).all(), (tru["id"], c, w)
                assert np.hypot(*w[-1]) <= 2.5 * 31.0
            fwd = np.asarray(tru["waypoints"]["forward"])
            # forward at speed: the path moves ahead and never comes back
            assert (np.diff(fwd[:, 1]) >= -1e-6).all()
            if man["speed"] > 0.5:
                assert fwd[0, 1] > 0.0
            assert man["city"] in table


def test_commands_roughly_2_20_3(labels):
    n = Counter(t["command"] for recs in labels.values() for t in recs["truth"])
    assert sum(n.values()) >= 4000
    left, right = n["left"] / n["forward"] * 20, n["right"] / n["forward"] * 20
    assert 1.0 <= left <= 3.2, n
    # (hidden variant: turns that start from a full stop keep the command in more frames)
    assert 1.8 <= right <= 5.0, n
    assert left < right  # right turns are more common than left ones, as in the paper's data


def test_city_sizes_uneven(labels):
    per_city = Counter(m["city"] for recs in labels.values() for m in recs["manifest"])
    assert set(per_city) == set(PAPER_CITIES)
    assert min(per_city.values()) < 0.1 * max(per_city.values()), per_city


def test_gps_inside_own_city_and_neighbourhood(labels):
    table = load_cities()
    worlds = {c: CityWorld(table[c], table) for c in PAPER_CITIES}
    for recs in labels.values():
        for m in recs["manifest"]:
            city = table[m["city"]]
            assert city.contains(m["lat"], m["lon"]), m
            # the region lookup picks the nearest origin among overlapping extents (PAO holds MTV's centre)
            assert owner(table, m["lat"], m["lon"]) == m["city"], m
            x, y = city.to_xy(m["lat"], m["lon"])
            areas = worlds[m["city"]].areas
            inside = [a for a in areas if max(abs(x - a.centre[0]), abs(y - a.centre[1])) <= a.rules.half_size_m + a.rules.block_m]
            assert len(inside) == 1, m


def test_left_hand_city_mirrors_right_hand_city():
    table = load_cities()
    lht = CityWorld(table["SGP"], table)
    rht = CityWorld(table["SGP"], table, dataclasses.replace(lht.rules, side=1))
    compared = 0
    for i in range(30):
        a, b = Drive(lht, 0, i), Drive(rht, 0, i)
        fa, fb = a.frame(), b.frame()
        assert fa.speed == fb.speed
        mirror = np.array([-1.0, 1.0])
        np.testing.assert_allclose(fa.truth["left"], fb.truth["right"] * mirror, atol=1e-6)
        np.testing.assert_allclose(fa.truth["right"], fb.truth["left"] * mirror, atol=1e-6)
        np.testing.assert_allclose(fa.truth["forward"], fb.truth["forward"] * mirror, atol=1e-6)
        compared += not np.allclose(fa.truth["left"], fa.truth["right"])
    assert compared > 0  # some frames are close enough to an intersection for the turns to differ


def test_left_hand_traffic_keeps_left_and_turns_right_wide():
    table = load_cities()
    sgp, pit = CityWorld(table["SGP"], table), CityWorld(table["PIT"], table)
    assert sgp.rules.kind_of("right") == "far" and pit.rules.kind_of("right") == "near"
    area = sgp.areas[0]
    assert area.geo.kinds["far"].radius > area.geo.kinds["near"].radius
    # the ego's lane is left of the street centre line in SGP, right of it in PIT
    for world, sign in ((sgp, -1), (pit, 1)):
        d = Drive(world, 0, 0)
        pos, h = d.route.pose(d.s)
        b = d.area.rules.block_m
        node = np.round(pos / b) * b
        axis = 0 if abs(h[1]) > 0.5 else 1  # travelling along y: offset is in x, and vice versa
        offset = (pos - node)[axis]
        right = np.array([h[1], -h[0]])[axis]
        assert np.sign(offset * right) == sign


def _red_near_turn_frames(world, n_drives=60):
    for i in range(n_drives):
        d = Drive(world, 0, i)
        for _ in range(400):
            k = d.route.next_crossing(d.s)
            c = d.route.crossings[k]
            state = d.area.light(c.node[0], c.node[1], c.in_dir, d.t)
            if state == "red" and 0.5 < c.s_stop - d.s < 8.0:
                yield d
                break
            d.step()


def test_turn_on_red_depends_on_city():
    # the mechanism, in the painted variant where the city's rule holds in every neighbourhood
    table = load_cities()
    world = CityWorld(table["PIT"], table, variant="painted")
    allowed = world.rules
    assert allowed.turn_on_red
    banned = dataclasses.replace(allowed, turn_on_red=False)
    n = through = 0
    for d in _red_near_turn_frames(world):
        go = d.plan("right")
        d.rules = banned
        wait = d.plan("right")
        fwd = d.plan("forward")
        d.rules = allowed
        stop = d.route.crossings[d.route.next_crossing(d.s)].s_stop - d.s
        assert np.hypot(*wait[-1]) < stop  # waits before the stop line
        np.testing.assert_allclose(wait[:, 1], fwd[:, 1], atol=1e-6)  # a banned turn stops like forward
        assert go[-1, 1] >= wait[-1, 1] - 1e-6
        through += bool(np.hypot(*go[-1]) > stop and go[-1, 0] > 0.0)  # turns right through the red
        n += 1
    assert n >= 5 and through >= 2, (n, through)
    assert {c: r.turn_on_red for c, r in ((c, CityWorld(table[c], table).rules) for c in ("PIT", "BOS", "SGP"))} == {
        "PIT": True, "BOS": False, "SGP": False}


def test_speed_norms_differ_by_neighbourhood():
    table = load_cities()
    world = CityWorld(table["PHX"], table)
    speeds = {a.rules.name: [] for a in world.areas}
    for i in range(40):
        d = Drive(world, 0, i)
        for fr in d.run(30, 10):
            speeds[d.area.rules.name].append(fr.speed)
    mean = {k: float(np.mean(v)) for k, v in speeds.items()}
    assert mean["downtown"] < mean["residential"] < mean["highway"], mean
    # the same state in a faster neighbourhood plans a longer path: the norm is not in the image
    i = next(i for i in range(100) if Drive(world, 0, i).route.crossings[0].s_stop > 45.0)  # open road ahead
    slow = Drive(world, 0, i)
    fast = Drive(world, 0, i)
    fast.area = dataclasses.replace(slow.area, rules=dataclasses.replace(slow.area.rules, speed_norm=slow.area.rules.speed_norm + 8))
    slow.v = fast.v = slow.area.rules.speed_norm  # cruising at the slow norm: only the fast one speeds up
    assert fast.plan("forward")[-1, 1] > slow.plan("forward")[-1, 1] + 1.0


def test_split_layout_and_pool_truth_separate(bench):
    out, ds = bench
    ids = []
    drives = {}
    for split in ("train", "val", "test", "pool"):
        man = read_jsonl(out / split / "manifest.jsonl")
        assert man, split
        for m in man:
            img = Image.open(out / split / m["path"])
            assert img.size == (160, 96)
            ids.append(m["id"])
            drive = (m["city"], int((m["timestamp"] - EPOCH) // 600))
            assert drives.setdefault(drive, split) == split, f"drive {drive} is in two splits"
        truth_path = out / "pool_truth.jsonl" if split == "pool" else out / split / "labels.jsonl"
        assert [t["id"] for t in read_jsonl(truth_path)] == [m["id"] for m in man]
        assert ds["counts"][split] and sum(ds["counts"][split].values()) == len(man)
    assert not (out / "pool" / "labels.jsonl").exists() and not list((out / "pool").glob("*truth*"))
    assert len(ids) == len(set(ids)) == 150
    files = [out / f for f in ds["label_files"]]
    assert "sha256:" + hashlib.sha256(b"".join(f.read_bytes() for f in files)).hexdigest() == ds["labels_sha256"]
    assert json.loads((out / "dataset.json").read_text()) == ds


def test_videos_and_their_truth(bench):
    out, _ = bench
    man = read_jsonl(out / "videos" / "manifest.jsonl")
    truth = read_jsonl(out / "videos" / "truth.jsonl")
    assert [m["video"] for m in man] == ["PIT-0", "SGP-0", "MTV-0"]
    by_video = Counter(t["id"].split("#")[0] for t in truth)
    for m in man:
        n = by_video[m["video"]]
        assert n == 20 and m["fps"] == 10
        assert len(m["lat"]) == len(m["lon"]) == len(m["speed"]) == n
        assert [t["id"] for t in truth if t["id"].startswith(m["video"] + "#")] == [f"{m['video']}#{k}" for k in range(n)]
        path = out / "videos" / m["path"]
        if shutil.which("ffprobe"):
            probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                                    "stream=codec_name,nb_read_frames,width,height", "-of", "json", str(path)],
                                   capture_output=True, text=True, check=True)
            s = json.loads(probe.stdout)["streams"][0]
            assert (s["codec_name"], int(s["nb_read_frames"]), s["width"], s["height"]) == ("h264", n, 160, 96)
    assert (out / "traces" / "SGP" / "sim-drives.gpx").read_text().count("<trk>") >= 2


def test_same_seed_same_bytes_other_seed_other_labels(bench, tmp_path):
    out, ds = bench
    again = tmp_path / "again"
    cfg = Config(out=str(again), frames=150, seed=5, cities=["PIT", "SGP", "MTV"], videos_per_city=1, video_seconds=2.0)
    assert generate(cfg, log=None) == ds
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (out / f).read_bytes() == (again / f).read_bytes(), f
    other = simulate_labels(dataclasses.replace(cfg, seed=6))
    first = simulate_labels(cfg)
    assert first["train"]["truth"] == read_jsonl(out / "train" / "labels.jsonl")
    assert other["train"]["truth"] != first["train"]["truth"]


def test_refuses_unknown_city_and_empty_splits(tmp_path, capsys):
    with pytest.raises(GenerateError, match="unknown city 'XYZ'"):
        simulate_labels(Config(out="", frames=100, cities=["PIT", "XYZ"]))
    with pytest.raises(GenerateError, match="split '(train|val|test|pool)' would be empty"):
        simulate_labels(Config(out="", frames=3, cities=["PIT", "SGP"]))
    with pytest.raises(GenerateError, match="split 'test' would be empty"):
        parse_fractions("train=0.8,val=0.2,test=0,pool=0")
    with pytest.raises(GenerateError, match="unknown split 'dev'"):
        parse_fractions("train=0.8,dev=0.2")
    assert main(["--out", str(tmp_path / "x"), "--cities", "PIT,NOPE", "--frames", "50"]) == 2
    assert "unknown city 'NOPE'" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "y"), "--frames", "2"]) == 2
    assert "would be empty" in capsys.readouterr().err
    (tmp_path / "z").mkdir()
    (tmp_path / "z" / "keep.txt").write_text("x")
    assert main(["--out", str(tmp_path / "z"), "--frames", "50", "--cities", "PIT"]) == 2
    assert "--overwrite" in capsys.readouterr().err and (tmp_path / "z" / "keep.txt").exists()


def test_committed_sample_is_complete_and_reproducible(tmp_path):
    frames = DATA / "frames"
    man, truth = read_jsonl(frames / "manifest.jsonl"), read_jsonl(frames / "truth.jsonl")
    assert 200 <= len(man) <= 1000 and [m["id"] for m in man] == [t["id"] for t in truth]
    assert {m["city"] for m in man} == set(PAPER_CITIES)
    for m in man:
        assert Image.open(frames / m["path"]).size == (160, 96)
    vman = read_jsonl(DATA / "videos" / "manifest.jsonl")
    assert sorted(m["video"] for m in vman) == sorted(f"{c}-0" for c in PAPER_CITIES)
    vtruth = {t["id"] for t in read_jsonl(DATA / "videos" / "truth.jsonl")}
    for m in vman:
        assert (DATA / "videos" / m["path"]).is_file()
        assert {f"{m['video']}#{k}" for k in range(len(m["lat"]))} <= vtruth
    for c in PAPER_CITIES:
        assert (DATA / "traces" / c / "sim-drives.gpx").is_file()
    size = sum(p.stat().st_size for d in ("frames", "videos") for p in (DATA / d).rglob("*") if p.is_file())
    size += sum(p.stat().st_size for p in DATA.glob("traces/*/sim-drives.gpx"))
    assert size < 10 * 2**20
    # the committed labels are what the generator writes today (images may differ across JPEG libraries)
    assert main(["--sample", "--out", str(tmp_path)]) == 0
    for rel in ("frames/manifest.jsonl", "frames/truth.jsonl", "videos/manifest.jsonl", "videos/truth.jsonl"):
        assert (tmp_path / rel).read_bytes() == (DATA / rel).read_bytes(), rel
    for c in PAPER_CITIES:
        rel = f"traces/{c}/sim-drives.gpx"
        assert (tmp_path / rel).read_bytes() == (DATA / rel).read_bytes(), rel
