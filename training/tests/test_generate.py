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

    for name in ("cities", "behaviour", "scene", "render", "traces", "generate", "geo_need", "probe", "conditions",
                 "pool", "patchwork"):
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


# -- --conditions fleet-web: the labelled fleets and the wide world (CONDITIONS.md) ------------------

def _fleet_web_pair(tmp_path_factory, **kw):
    base = dict(frames=150, seed=5, cities=["PIT", "SGP", "MTV"], videos_per_city=1, video_seconds=1.0, **kw)
    out_same, out_fw = tmp_path_factory.mktemp("same"), tmp_path_factory.mktemp("fleetweb")
    ds_same = generate(Config(out=str(out_same), **base), log=None)
    ds_fw = generate(Config(out=str(out_fw), conditions="fleet-web", **base), log=None)
    return out_same, ds_same, out_fw, ds_fw


@pytest.fixture(scope="module")
def fleet_web(tmp_path_factory):
    return _fleet_web_pair(tmp_path_factory)


def _without_conditions(recs):
    return [{k: v for k, v in r.items() if k != "conditions"} for r in recs]


def test_fleet_web_changes_the_pixels_and_not_the_truth(fleet_web):
    out_same, ds_same, out_fw, ds_fw = fleet_web
    for rel in ("train/labels.jsonl", "val/labels.jsonl", "test/labels.jsonl", "pool_truth.jsonl",
                "videos/truth.jsonl"):
        assert (out_same / rel).read_bytes() == (out_fw / rel).read_bytes(), rel
    assert ds_same["labels_sha256"] == ds_fw["labels_sha256"]
    assert ds_same["rules"] == ds_fw["rules"] and ds_same["counts"] == ds_fw["counts"]
    assert "conditions" not in ds_same and ds_fw["conditions"]["name"] == "fleet-web"
    differ = total = 0
    for split in ("train", "val", "test", "pool"):
        man_same = read_jsonl(out_same / split / "manifest.jsonl")
        man_fw = read_jsonl(out_fw / split / "manifest.jsonl")
        # the manifests differ by the conditions only (so the image caches, keyed by manifest, differ too)
        assert _without_conditions(man_fw) == man_same
        assert all("conditions" in m for m in man_fw) and not any("conditions" in m for m in man_same)
        for m in man_fw:
            a = np.asarray(Image.open(out_same / split / m["path"]), float)
            b = np.asarray(Image.open(out_fw / split / m["path"]), float)
            total += 1
            differ += np.abs(a - b).mean() > 2.0
    assert differ > 0.95 * total, (differ, total)
    vids = read_jsonl(out_fw / "videos" / "manifest.jsonl")
    assert all(v["conditions"]["fleet"] == "web" for v in vids)
    assert _without_conditions(vids) == read_jsonl(out_same / "videos" / "manifest.jsonl")


def test_fleet_web_same_seed_same_bytes(fleet_web, tmp_path):
    _, _, out_fw, ds_fw = fleet_web
    again = tmp_path / "again"
    cfg = Config(out=str(again), frames=150, seed=5, cities=["PIT", "SGP", "MTV"], videos_per_city=1,
                 video_seconds=1.0, conditions="fleet-web")
    assert generate(cfg, log=None) == ds_fw
    files = sorted(p.relative_to(out_fw) for p in out_fw.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (out_fw / f).read_bytes() == (again / f).read_bytes(), f


def test_fleet_web_labelled_splits_are_narrow_fleets_and_the_rest_the_wide_world():
    from anyd_bench.conditions import FLEET_DRAW, FLEETS, WIDE, fleet_of

    recs = simulate_labels(Config(out="", frames=6000, seed=2, conditions="fleet-web"))
    fields = ("cam_height_m", "cam_pitch_deg", "cam_hfov_deg")
    for split in ("train", "val"):
        for m in recs[split]["manifest"]:
            c, rig = m["conditions"], FLEETS[fleet_of(m["city"])]
            assert c["fleet"] == fleet_of(m["city"]) and (c["light"], c["weather"]) == ("day", "clear")
            assert all(c[f] == rig[f] for f in fields), m
            assert c["traffic"] == 1.0 and c["rain"] == 0.0 and c["haze_m"] == 160.0
            assert FLEET_DRAW["illum"][0] <= c["illum"] <= FLEET_DRAW["illum"][1]
        # one rig per city
        assert len({(m["city"], *(m["conditions"][f] for f in fields)) for m in recs[split]["manifest"]}) \
            == len({m["city"] for m in recs[split]["manifest"]})
    for split in ("test", "pool"):
        conds = [m["conditions"] for m in recs[split]["manifest"]]
        assert all(c["fleet"] == "web" for c in conds)
        for f in fields:
            lo, hi = WIDE[f]
            vals = [c[f] for c in conds]
            assert lo <= min(vals) and max(vals) <= hi and max(vals) - min(vals) > 0.6 * (hi - lo), f
        assert {c["light"] for c in conds} == {"day", "dusk", "night"}
        assert {c["weather"] for c in conds} == {"clear", "haze", "rain"}
        traffic = [c["traffic"] for c in conds]
        assert min(traffic) < 0.5 and max(traffic) > 2.0
        # one draw per drive: the frames of a drive (consecutive timestamps of a city) share it
        by_drive = {}
        for m in recs[split]["manifest"]:
            by_drive.setdefault((m["city"], m["timestamp"] // 600), set()).add(json.dumps(m["conditions"]))
        assert all(len(v) == 1 for v in by_drive.values())
    # every fleet's rig lies inside the wide world: the test split covers the labelled slice too
    for rig in FLEETS.values():
        assert all(WIDE[f][0] <= rig[f] <= WIDE[f][1] for f in fields)
    # the truth is that of the default conditions, frame for frame
    same = simulate_labels(Config(out="", frames=6000, seed=2))
    for split in recs:
        assert recs[split]["truth"] == same[split]["truth"]
        assert _without_conditions(recs[split]["manifest"]) == same[split]["manifest"]


def test_identity_conditions_render_the_default_frame_bit_for_bit():
    """The conditions path only adds effects: at the default camera, daylight 1.0 at 6500 K, clear
    160 m air and the usual traffic it is the default renderer, bit for bit."""
    from anyd_bench.camera import Camera
    from anyd_bench.conditions import HAZE_M, DriveConditions
    from anyd_bench.render import Renderer

    table = load_cities()
    cam = Camera()
    ident = DriveConditions("web", "day", 1.0, 6500.0, "clear", HAZE_M, 0.0, 1.0, cam.height, cam.pitch, cam.hfov)
    for code, variant in (("PIT", "hidden"), ("SGP", "painted")):
        w = CityWorld(table[code], table, variant=variant)
        plain, lit = Renderer(w, cam), Renderer(w, ident.camera(), conditions=ident)
        for i in range(3):
            d = Drive(w, 0, i)
            r0, r1 = np.random.default_rng([i, 1]), np.random.default_rng([i, 1])
            for fr in d.run(4, 10):
                assert np.array_equal(plain.render(d.area, fr, r0), lit.render(d.area, fr, r1))


def test_conditions_show_in_the_pixels():
    """Night is dark, haze lowers the contrast, a wide lens sees more of the road."""
    from dataclasses import replace as dc_replace

    from anyd_bench.camera import Camera
    from anyd_bench.conditions import HAZE_M, DriveConditions
    from anyd_bench.render import Renderer

    table = load_cities()
    w = CityWorld(table["PIT"], table)
    cam = Camera()
    day = DriveConditions("web", "day", 1.0, 6500.0, "clear", HAZE_M, 0.0, 1.0, cam.height, cam.pitch, cam.hfov)
    variants = {"day": day, "night": dc_replace(day, light="night", illum=0.08, kelvin=3500.0),
                "haze": dc_replace(day, weather="haze", haze_m=35.0),
                "rain": dc_replace(day, weather="rain", haze_m=80.0, rain=1.0)}
    imgs = {k: [] for k in variants}
    for i in range(3):
        d = Drive(w, 1, i)
        for fr in d.run(3, 10):
            for k, c in variants.items():
                r = Renderer(w, c.camera(), conditions=c, effects_rng=np.random.default_rng(i))
                imgs[k].append(r.render(d.area, fr, np.random.default_rng([i, 1])).astype(float))
    mean = {k: np.mean(v) for k, v in imgs.items()}
    far = slice(40, 48)  # the rows just below the horizon: the road 20 m and more ahead, where the air shows
    std = {k: np.mean([im[far].std() for im in v]) for k, v in imgs.items()}
    assert mean["night"] < 0.6 * mean["day"]
    assert std["haze"] < 0.7 * std["day"], std
    diff = np.mean([np.abs(a - b).mean() for a, b in zip(imgs["rain"], imgs["day"])])
    assert diff > 5.0


def test_fleet_web_pool_clips_are_the_wide_world_with_the_same_truth(tmp_path):
    from anyd_bench.pool import PoolConfig, generate_pool

    a = generate_pool(PoolConfig(out=str(tmp_path / "same"), frames=12, seed=1, cities=["PIT", "SGP"], seconds=3),
                      log=None)
    b = generate_pool(PoolConfig(out=str(tmp_path / "fw"), frames=12, seed=1, cities=["PIT", "SGP"], seconds=3,
                                 conditions="fleet-web"), log=None)
    assert "conditions" not in a and "conditions" not in a["config"]
    assert b["conditions"]["name"] == "fleet-web" and b["config"]["conditions"] == "fleet-web"
    assert (tmp_path / "same" / "truth.jsonl").read_bytes() == (tmp_path / "fw" / "truth.jsonl").read_bytes()
    for name in ("manifest.jsonl", "manifest-gps.jsonl"):
        fw = read_jsonl(tmp_path / "fw" / name)
        assert all(m["conditions"]["fleet"] == "web" for m in fw)
        assert _without_conditions(fw) == read_jsonl(tmp_path / "same" / name)
    clips = sorted(p.name for p in (tmp_path / "fw").glob("*.mp4"))
    assert clips and any((tmp_path / "same" / c).read_bytes() != (tmp_path / "fw" / c).read_bytes() for c in clips)


def test_unknown_conditions_and_a_fleet_web_sample_are_refused(tmp_path, capsys):
    with pytest.raises(GenerateError, match="unknown --conditions 'dusk'"):
        simulate_labels(Config(out="", frames=100, cities=["PIT"], conditions="dusk"))
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x"), "--frames", "50", "--conditions", "fog"])
    assert "invalid choice: 'fog'" in capsys.readouterr().err
    assert main(["--sample", "--out", str(tmp_path / "s"), "--conditions", "fleet-web"]) == 2
    assert "--sample" in capsys.readouterr().err
