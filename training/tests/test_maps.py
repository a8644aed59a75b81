"""Tests of ``anyd_train.maps`` (issue 36): the scores, every map builder of ``anyd regions build``
at ``--small`` size on the patchwork and hidden variants, the report, the figure, and the hook
that trains AnyD on each map (one seed, one epoch).

Needs the ``anyd`` binary: $ANYD_BIN, else the newer of target/debug/anyd and target/release/anyd."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from conftest import REPO, anyd_binary  # noqa: E402

from anyd_train import maps  # noqa: E402
from anyd_train.regions import RegionMap  # noqa: E402


def test_adjusted_rand_is_scikit_learns_and_purity_counts_majorities():
    from sklearn.metrics import adjusted_rand_score

    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.integers(0, 4, 200), rng.integers(0, 6, 200)
        b[:120] = a[:120]  # partly agreeing
        assert maps.adjusted_rand(a, b) == pytest.approx(adjusted_rand_score(a, b), abs=1e-12)
    assert maps.adjusted_rand([1, 1, 2], [1, 1, 2]) == 1.0
    # a region holding 3 frames of one type and 1 of another: 3 of 4 are in their region's type
    assert maps.purity(["r", "r", "r", "r", "s"], ["a", "a", "a", "b", "b"]) == 0.8


def test_a_map_identical_to_an_earlier_builders_is_its_twin():
    builders = {"paper": {"map_version": "sha256:a"}, "kmeans-sweep": {"map_version": "sha256:a"},
                "traffic": {"map_version": "sha256:b"}, "speed-cells": {"map_version": "sha256:a"}}
    # the first builder of each map is the one trained; the later ones share its runs
    assert maps.same_maps(builders) == {"paper": None, "kmeans-sweep": "paper", "traffic": None, "speed-cells": "paper"}
    assert maps.same_maps({}) == {}


def _maps(out: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "anyd_train.maps", "--small", "--anyd", str(anyd_binary()),
                           "--out", str(out), "--results", str(out / "results"), *args],
                          cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(REPO / "training")})


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """Both variants at --small size into one results directory (the second merges into the first)."""
    out = tmp_path_factory.mktemp("maps")
    pw = _maps(out / "patchwork", "--variant", "patchwork", "--figure", str(out / "fig.png"))
    assert pw.returncode == 0, pw.stderr
    hd = _maps(out / "hidden", "--variant", "hidden", "--results", str(out / "patchwork" / "results"))
    assert hd.returncode == 0, hd.stderr
    report = json.loads((out / "patchwork" / "results" / "maps.json").read_text())
    return out, report


def test_every_builder_builds_and_is_scored_on_both_variants(small):
    out, report = small
    assert report["schema"] == "anyd.maps/1" and list(report["variants"]) == ["patchwork", "hidden"]
    for variant, block in report["variants"].items():
        assert list(block["builders"]) == list(maps.BUILDERS), variant
        assert block["benchmark"]["cities"] == ["PIT", "SGP", "MTV"] and block["frames_scored"] > 300
        for name, b in block["builders"].items():
            assert b["command"].startswith("anyd regions build ") and b["wall_s"] > 0, (variant, name)
            assert 0.0 <= b["purity"] <= 1.0 and -1.0 <= b["ari_mean"] <= 1.0 and b["regions"] >= 3
            assert set(b["cities"]) == {"PIT", "SGP", "MTV"}
            assert b["ade"]["status"] == "not yet run" and b["ade"]["gps"] is None
        # anyd regions sweep --maps: every map's speed information, and the pick is the map of the most
        bits = {n: b["speed_bits"] for n, b in block["builders"].items()}
        assert all(isinstance(v, float) for v in bits.values()), bits
        pick = block["speed_information"]["pick"]
        assert pick == max(bits, key=bits.get) and block["summary"]["by_speed_information"] == pick
        assert "anyd regions sweep" in block["speed_information"]["command"]
        assert block["summary"]["paper_ade"] is None and block["summary"]["by_purity"]["builder"] in maps.BUILDERS
    # the paper's map has 3 regions a city; the control has as many as speed-cells (rounded mean)
    pw = report["variants"]["patchwork"]["builders"]
    assert all(c["regions"] <= 3 for c in pw["paper"]["cities"].values())
    assert "--k" in pw["kmeans-matched"]["command"]
    md = (out / "patchwork" / "results" / "maps.md").read_text()
    assert "## patchwork" in md and "## hidden" in md and "not yet run" in md


def test_hidden_variant_paper_map_is_todays_map_and_exact(small):
    out, report = small
    paper = report["variants"]["hidden"]["builders"]["paper"]
    # K-means with K = 3 finds the hidden variant's three areas exactly
    assert paper["purity"] == 1.0 and paper["ari_mean"] == 1.0
    built = RegionMap.load(out / "hidden" / "maps" / "paper.json")
    today = json.loads((REPO / "data" / "regions.json").read_text())
    for code in ("PIT", "SGP", "MTV"):
        want = next(c for c in today["cities"] if c["code"] == code)["regions"]
        got = [(r.id, r.points) for r in built.city(code).regions]
        assert got == [(r["id"], r["points"]) for r in want], code


def test_the_patchwork_is_harder_for_the_papers_map_than_the_hidden_variant(small):
    _, report = small
    pw, hd = report["variants"]["patchwork"], report["variants"]["hidden"]
    assert pw["builders"]["paper"]["ari_mean"] < hd["builders"]["paper"]["ari_mean"]
    # the oracle (one centroid per true patch) scores its own patches well
    assert pw["oracle"]["purity"] >= 0.9 and pw["oracle"]["ari_mean"] > pw["builders"]["paper"]["ari_mean"]


def test_figure_has_a_panel_per_builder(small):
    out, _ = small
    from PIL import Image

    img = Image.open(out / "fig.png")
    # one panel for the truth and one per builder, about 3.2 inches each at 110 dpi
    assert img.size[0] >= (1 + len(maps.BUILDERS)) * 300 and img.size[1] > 300


def test_unknown_builder_and_train_without_bench_are_refused(tmp_path):
    bad = _maps(tmp_path, "--builders", "paper,nope")
    assert bad.returncode == 2 and "unknown builder(s) nope" in bad.stderr
    nobench = _maps(tmp_path, "--builders", "paper", "--train")
    assert nobench.returncode == 2 and "--train needs --bench" in nobench.stderr
    keep = _maps(tmp_path, "--builders", "paper", "--keep-trained")
    assert keep.returncode == 2 and "--keep-trained keeps results beside the ones trained now" in keep.stderr


def test_the_training_hook_trains_anyd_on_each_map(tmp_path):
    from anyd_bench.generate import Config, generate

    bench = tmp_path / "bench"
    generate(Config(out=str(bench), frames=600, seed=0, cities=["PIT", "SGP", "MTV"], videos_per_city=0,
                    variant="patchwork", trace_drives=20), log=None)
    run = _maps(tmp_path / "w", "--builders", "speed-cells,kmeans-matched", "--train", "--bench", str(bench),
                "--train-builders", "speed-cells", "--seeds", "0", "--epochs", "1", "--cache", "",
                "--train-extra", "--input-size 32 56", "--train-oracle")
    assert run.returncode == 0, run.stderr
    assert "maps: training planner" in run.stdout and "maps: training speed-cells-s0" in run.stdout
    block = json.loads((tmp_path / "w" / "results" / "maps.json").read_text())["variants"]["patchwork"]
    ade = block["builders"]["speed-cells"]["ade"]
    assert ade["status"] == "trained" and set(ade["seeds"]) == {"0"}
    # built and scored, not trained: --train-builders left it out
    assert block["builders"]["kmeans-matched"]["ade"]["status"] == "not yet run"
    assert not (tmp_path / "w" / "runs" / "kmeans-matched-s0").exists()
    assert 0 < ade["gps"] < 50 and 0 < ade["city"] < 50 and ade["gps"] == ade["seeds"]["0"]["gps"]
    ckpt = torch_checkpoint(tmp_path / "w" / "runs" / "speed-cells-s0" / "model.pt")
    # the run was conditioned on the speed-cells map: its vocabulary is that map's
    assert ckpt["vocabulary"] == RegionMap.load(tmp_path / "w" / "maps" / "speed-cells.json").vocabulary
    assert 0 < block["planner"]["gps"] < 50
    # what each run cost and why it stopped, from the trainer's metrics.json; two runs, both trained now
    seed0 = ade["seeds"]["0"]
    assert seed0["epochs"] == 1 and seed0["stopped_by"] == "epoch_cap" and seed0["train_s"] > 0
    assert ade["train_s"] == seed0["train_s"]
    tr = block["training"]
    assert (tr["runs"], tr["trained_now"]) == (2, 2) and tr["run_s"] == round(seed0["train_s"]
                                                                               + block["planner"]["train_s"], 1)
    assert "(1, epoch_cap)" in (tmp_path / "w" / "results" / "maps.md").read_text()
    s = block["summary"]
    assert (s["best_builder"], s["best_ade"], s["paper_ade"]) == ("speed-cells", ade["gps"], None)
    # --train-oracle: AnyD on a copy of the benchmark whose positions stand for the frames' true types
    oracle = block["oracle_types"]
    assert oracle["ade"]["status"] == "trained" and set(oracle["ade"]["seeds"]) == {"0"} and oracle["regions"] == 9
    assert 0 < oracle["ade"]["gps"] < 50 and "`oracle-types`" in (tmp_path / "w" / "results" / "maps.md").read_text()
    copy = tmp_path / "w" / "oracle-types" / "bench"
    omap = RegionMap.load(tmp_path / "w" / "oracle-types" / "oracle-types.json")
    assert torch_checkpoint(tmp_path / "w" / "runs" / "oracle-types-s0" / "model.pt")["vocabulary"] == omap.vocabulary
    truth = {r["id"]: r["type"] for r in map(json.loads, (bench / "place_truth.jsonl").read_text().splitlines())}
    pairs = set()
    for split in ("train", "val", "test"):
        frames = [json.loads(x) for x in (copy / split / "manifest.jsonl").read_text().splitlines()]
        originals = [json.loads(x) for x in (bench / split / "manifest.jsonl").read_text().splitlines()]
        assert [f["id"] for f in frames] == [f["id"] for f in originals]  # every frame, in order
        assert all({**f, "lat": 0, "lon": 0} == {**o, "lat": 0, "lon": 0} for f, o in zip(frames, originals))
        pairs |= {(f["city"], truth[f["id"]], omap.region_of(f["city"], f["lat"], f["lon"])) for f in frames}
        assert (copy / split / "labels.jsonl").read_bytes() == (bench / split / "labels.jsonl").read_bytes()
    # one region per (city, type) and one (city, type) per region: the map tells each frame its type
    assert len(pairs) == len({p[:2] for p in pairs}) == len({p[2] for p in pairs})
    assert tr["runs"] == 2  # the builders' training record; the oracle's is its own
    # a benchmark of other arguments is refused before anything trains
    other = _maps(tmp_path / "x", "--builders", "speed-cells", "--train", "--bench", str(bench), "--seed", "1")
    assert other.returncode == 2 and "its seed is 0" in other.stderr
    # --keep-trained: a later invocation trains speed-classes only and keeps speed-cells' results and
    # the planner's, whose maps are the same
    later = _maps(tmp_path / "w", "--builders", "speed-cells,speed-classes", "--train", "--bench", str(bench),
                  "--train-builders", "speed-classes", "--seeds", "0", "--epochs", "1", "--cache", "",
                  "--train-extra", "--input-size 32 56", "--keep-trained")
    assert later.returncode == 0, later.stderr
    assert "maps: training planner" not in later.stdout and "maps: training speed-classes-s0" in later.stdout
    again = json.loads((tmp_path / "w" / "results" / "maps.json").read_text())["variants"]["patchwork"]
    kept = again["builders"]["speed-cells"]["ade"]
    assert kept["status"] == "kept" and kept["seeds"] == ade["seeds"] and kept["made_by"]["command"] == block["command"]
    assert again["builders"]["speed-classes"]["ade"]["status"] == "trained"
    assert again["planner"]["gps"] == block["planner"]["gps"] and again["planner"]["status"] == "kept"
    assert again["oracle_types"] == block["oracle_types"] and again["training"]["runs"] == 1
    assert "kept from `python -m anyd_train.maps" in (tmp_path / "w" / "results" / "maps.md").read_text()
    # speed-classes: one region per speed class, so at most 3 a city, each drawn with its areas' centroids
    classes = RegionMap.load(tmp_path / "w" / "maps" / "speed-classes.json")
    assert all(len(c.regions) <= 3 for c in classes.cities.values())
    assert any(r.sites for c in classes.cities.values() for r in c.regions)
    unbuilt = _maps(tmp_path / "x", "--builders", "speed-cells", "--train", "--bench", str(bench),
                    "--train-builders", "speed-cells,paper")
    assert unbuilt.returncode == 2 and "--train-builders names paper, not among the maps built: speed-cells" \
        in unbuilt.stderr


def torch_checkpoint(path: Path) -> dict:
    import torch

    return torch.load(path, map_location="cpu", weights_only=False)


def test_the_committed_report_is_its_json_rendered():
    results = REPO / "training" / "results"
    report = json.loads((results / "maps.json").read_text())
    assert (results / "maps.md").read_text() == maps.markdown(report)
    pw = report["variants"]["patchwork"]
    assert pw["benchmark"]["frames"] == 30000 and len(pw["benchmark"]["cities"]) == 11
    # trained builders: 3 seeds each, the mean is the seeds' mean, and the summary names the lowest
    trained = {n: b["ade"] for n, b in pw["builders"].items() if b["ade"]["status"] in ("trained", "kept", "same map")}
    assert set(trained) >= {"paper", "speed-cells"}
    for ade in trained.values():
        assert set(ade["seeds"]) == {"0", "1", "2"}
        assert abs(ade["gps"] - sum(s["gps"] for s in ade["seeds"].values()) / 3) < 1e-4
    best = min(trained, key=lambda n: trained[n]["gps"])
    assert (pw["summary"]["best_builder"], pw["summary"]["best_ade"]) == (best, trained[best]["gps"])
    assert pw["summary"]["paper_ade"] == trained["paper"]["gps"]
    # the targets: the best builder's, and every builder that meets both (ADE ≤ 0.9× the paper's, purity ≥ 0.9)
    targets = pw["summary"]["targets"]
    assert targets["best_le_0_9_paper"] == (trained[best]["gps"] <= 0.9 * trained["paper"]["gps"])
    assert targets["meeting_both"] == [n for n, a in trained.items()
                                       if a["gps"] <= 0.9 * trained["paper"]["gps"] and pw["builders"][n]["purity"] >= 0.9]
    # anyd regions sweep --maps' pick is the builder of the most speed information
    bits = {n: b["speed_bits"] for n, b in pw["builders"].items()}
    assert pw["summary"]["by_speed_information"] == max(bits, key=bits.get)
    # the hidden variant, where the paper's map is right: each trained builder against it
    hd = report["variants"]["hidden"]
    hd_trained = {n: b["ade"] for n, b in hd["builders"].items()
                  if b["ade"]["status"] in ("trained", "kept", "same map")}
    # a builder scored by its twin's runs built the very same map
    for variant in report["variants"].values():
        for b in variant["builders"].values():
            if b["ade"]["status"] == "same map":
                twin = variant["builders"][b["ade"]["same_map_as"]]
                assert twin["map_version"] == b["map_version"] and twin["ade"]["seeds"] == b["ade"]["seeds"]
    if hd_trained:
        assert "targets" not in hd["summary"] and hd["summary"]["paper_ade"] == hd_trained["paper"]["gps"]
        assert hd["summary"]["vs_paper"] == {n: round(a["gps"] / hd_trained["paper"]["gps"], 3)
                                             for n, a in hd_trained.items()}
    # the last invocation's runs: the builders trained there, and the planner unless it was kept
    now = [n for n, b in pw["builders"].items() if b["ade"]["status"] == "trained"]
    assert pw["training"]["runs"] == 3 * len(now) + (pw["planner"].get("status") != "kept")
