"""A tiny synthetic dataset in the benchmark's layout, for tests and examples (not the benchmark:
that is ``anyd_bench``). Waypoints depend on the command, the speed, a road curvature drawn into
the image as a bright stripe, and the region (a lateral offset), so every input carries signal.

>>> import tempfile
>>> root = tempfile.mkdtemp()
>>> m = write_region_map(root + "/regions.json")
>>> m["vocabulary"]
['AAA-0', 'AAA-1', 'BBB-0', 'BBB-1', 'AAA', 'BBB']
"""

from __future__ import annotations

import json
from pathlib import Path

import anyd
import numpy as np
from PIL import Image

from . import COMMANDS

CITIES = {
    # code: (origin lat, lon, lateral offset per region in metres)
    "AAA": (10.0, 20.0, (-1.5, 1.5)),
    "BBB": (-30.0, 140.0, (2.0, -2.0)),
}
SPAN_DEG = 0.05


def write_region_map(path: str | Path, city_level: bool = True) -> dict:
    """Write a two-city, two-regions-per-city map in schema ``anyd.regions/1``, with the cities'
    city-level ids after the regions as ``anyd regions build`` writes them (``city_level=False``:
    without, as maps from before anyd 0.2); returns it. A dict edited afterwards opens as a map
    only once resealed: ``json.loads(anyd.seal(json.dumps(raw)))`` (``seal`` below)."""
    cities, vocab = [], []
    for code, (lat, lon, _) in CITIES.items():
        regions = []
        for i, dlon in enumerate((-SPAN_DEG / 2, SPAN_DEG / 2)):
            rid = f"{code}-{i}"
            vocab.append(rid)
            regions.append({"id": rid, "centroid": {"lat": lat, "lon": lon + dlon}, "points": 100})
        cities.append({
            "code": code, "name": code, "origin": {"lat": lat, "lon": lon},
            "extent": {"west": lon - SPAN_DEG, "south": lat - SPAN_DEG, "east": lon + SPAN_DEG, "north": lat + SPAN_DEG},
            "k": 2, "features": "position", "points": {"read": 200, "used": 200, "outside": 0, "invalid": 0},
            "inertia": 0.0, "regions": regions,
        })
    if city_level:
        vocab += list(CITIES)
    body = {"schema": "anyd.regions/1", "generator": "anyd_train.synthetic", "config": {"seed": 0, "n_runs": 1, "features": "position"},
            "inputs": [], "cities": cities, "vocabulary": vocab, "content_hash": ""}
    # sealed by anyd (the Rust map's rounding and content hash), so it opens like a built map
    text = anyd.seal(json.dumps(body))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)
    return json.loads(text)


def seal(raw: dict) -> dict:
    """``raw`` (a region map edited by hand) with its content hash recomputed by ``anyd.seal``."""
    return json.loads(anyd.seal(json.dumps(raw)))


def trajectory(command: int, speed: float, curvature: float, offset: float) -> np.ndarray:
    """[5,2] waypoints (x right, y forward) at 0.5..2.5 s."""
    t = np.arange(1, 6) * 0.5
    turn = (command - 1) * 1.2 * t**2
    x = turn + curvature * t**2 + offset * (t / 2.5)
    return np.stack([x, speed * t], 1)


def write_split(root: str | Path, split: str, n: int, seed: int, size: tuple[int, int] = (40, 70)) -> None:
    """Write ``<root>/<split>/{manifest,labels}.jsonl`` and ``n`` JPEG frames."""
    rng = np.random.default_rng(seed)
    d = Path(root) / split
    h, w = size
    codes = list(CITIES)
    manifest, labels = [], []
    for i in range(n):
        code = codes[i % len(codes)]
        lat, lon, offsets = CITIES[code]
        r = int(rng.integers(0, 2))
        flon = lon + (-SPAN_DEG / 2 if r == 0 else SPAN_DEG / 2) + rng.uniform(-0.005, 0.005)
        speed = float(rng.uniform(2.0, 12.0))
        curvature = float(rng.uniform(-1.0, 1.0))
        command = int(rng.integers(0, 3))
        img = np.full((h, w, 3), 60, np.uint8)
        col = int((curvature + 1) / 2 * (w - 6))
        img[:, col:col + 6] = (230, 230, 80)
        img[h - 4:, : int(speed / 12 * w)] = (40, 200, 240)
        fid = f"{code}-{split}-{i:05d}"
        (d / code).mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(d / code / f"{fid}.jpg", quality=95)
        manifest.append({"id": fid, "path": f"{code}/{fid}.jpg", "city": code, "lat": lat, "lon": flon,
                         "speed": round(speed, 3), "command": COMMANDS[command]})
        labels.append({"id": fid, "city": code, "command": COMMANDS[command], "waypoints": {
            c: trajectory(b, speed, curvature, offsets[r]).round(3).tolist() for b, c in enumerate(COMMANDS)}})
    (d / "manifest.jsonl").write_text("".join(json.dumps(m) + "\n" for m in manifest))
    (d / "labels.jsonl").write_text("".join(json.dumps(m) + "\n" for m in labels))


def write_benchmark(root: str | Path, n_train: int = 96, n_eval: int = 32, seed: int = 0) -> None:
    """``train``/``val``/``test`` splits under ``root``."""
    write_split(root, "train", n_train, seed)
    write_split(root, "val", n_eval, seed + 1)
    write_split(root, "test", n_eval, seed + 2)
