"""Labelled splits of the benchmark (``<DIR>/<split>/manifest.jsonl`` + ``labels.jsonl``) as tensors.

Images are decoded once, resized to the model's input size and cached as ``uint8`` in a ``.npy``
next to the run outputs (the split directory is never written), so later epochs and runs read
memory only. The region input of each frame comes from the region map (``regions.py``).

>>> import tempfile
>>> from anyd_train import synthetic
>>> root = tempfile.mkdtemp()
>>> rmap = synthetic.write_region_map(root + "/regions.json")
>>> synthetic.write_split(root + "/bench", "train", n=6, seed=0)
>>> split = load_split(root + "/bench", "train", RegionMap.load(root + "/regions.json"), (32, 56))
>>> split.images.shape, split.waypoints.shape, len(split)
((6, 3, 32, 56), (6, 3, 5, 2), 6)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from . import COMMANDS, N_WAYPOINTS
from .regions import RegionMap, RegionMapError


class DataError(ValueError):
    """A split is missing, empty or malformed; the message names the file and the record."""


@dataclass
class Split:
    """One labelled split. Arrays are aligned by frame: ``images`` uint8 [N,3,H,W] RGB, ``command``
    int64 [N] (index into ``COMMANDS``), ``speed`` float32 [N] m/s, ``region`` int64 [N] (vocabulary
    index), ``waypoints`` float32 [N,3,5,2] (truth for all three branches), ``city_level`` int64 [N]
    (vocabulary index of the frame's city-level id, −1 with a map that has none)."""

    name: str
    ids: list[str]
    cities: list[str]
    images: np.ndarray
    command: np.ndarray
    speed: np.ndarray
    region: np.ndarray
    waypoints: np.ndarray
    sha256: str
    city_level: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)


def read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise DataError(f"{path} does not exist")
    out = []
    with path.open() as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as err:
                raise DataError(f"{path}:{n}: not valid JSON: {err}") from None
            if not isinstance(rec, dict) or "id" not in rec:
                raise DataError(f"{path}:{n}: expected a JSON object with an \"id\"")
            out.append(rec)
    return out


def parse_waypoints(rec: dict, where: str) -> np.ndarray:
    wps = rec.get("waypoints")
    if not isinstance(wps, dict):
        raise DataError(f"{where}: \"waypoints\" must be an object with keys {list(COMMANDS)}")
    out = np.zeros((len(COMMANDS), N_WAYPOINTS, 2), np.float32)
    for b, c in enumerate(COMMANDS):
        arr = np.asarray(wps.get(c), dtype=np.float64) if wps.get(c) is not None else None
        if arr is None or arr.shape != (N_WAYPOINTS, 2) or not np.isfinite(arr).all():
            raise DataError(f"{where}: waypoints[{c!r}] must be {N_WAYPOINTS} finite [x, y] pairs")
        out[b] = arr
    return out


def command_index(value, where: str) -> int:
    try:
        return COMMANDS.index(value)
    except ValueError:
        raise DataError(f"{where}: command {value!r} is not one of {list(COMMANDS)}") from None


def _decode(path: Path, size: tuple[int, int], where: str) -> np.ndarray:
    h, w = size
    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            if im.size != (w, h):
                im = im.resize((w, h), Image.BILINEAR)
            return np.asarray(im, dtype=np.uint8).transpose(2, 0, 1)
    except FileNotFoundError:
        raise DataError(f"{where}: image {path} does not exist") from None
    except OSError as err:
        raise DataError(f"{where}: image {path} cannot be decoded: {err}") from None


def load_split(
    root: str | Path,
    split: str,
    region_map: RegionMap,
    size: tuple[int, int],
    cache_dir: str | Path | None = None,
) -> Split:
    """Load ``<root>/<split>``: joins manifest and labels by id, refusing empty splits, unknown
    cities, missing or duplicate labels and bad records with the file and line in the message."""
    d = Path(root) / split
    manifest_path, labels_path = d / "manifest.jsonl", d / "labels.jsonl"
    manifest = read_jsonl(manifest_path)
    labels = read_jsonl(labels_path)
    if not manifest:
        raise DataError(f"split {split!r} is empty: {manifest_path} has no frames")
    by_id: dict[str, dict] = {}
    for n, rec in enumerate(labels, 1):
        if rec["id"] in by_id:
            raise DataError(f"{labels_path}: duplicate label for id {rec['id']!r}")
        by_id[rec["id"]] = rec
    seen: set[str] = set()
    ids, cities, cmds, speeds, regions, wps, paths, levels = [], [], [], [], [], [], [], []
    for n, rec in enumerate(manifest, 1):
        where = f"{manifest_path}:{n} (id {rec['id']!r})"
        fid = rec["id"]
        if fid in seen:
            raise DataError(f"{where}: duplicate frame id")
        seen.add(fid)
        lab = by_id.get(fid)
        if lab is None:
            raise DataError(f"{where}: no label in {labels_path}")
        city = rec.get("city") or lab.get("city")
        if not city:
            raise DataError(f"{where}: no \"city\"")
        try:
            region = region_map.region_of(city, rec.get("lat"), rec.get("lon"))
        except RegionMapError as err:
            raise DataError(f"{where}: {err}") from None
        command = rec.get("command", lab.get("command"))
        speed = rec.get("speed")
        if speed is None or not isinstance(speed, (int, float)) or not math.isfinite(speed) or speed < 0:
            raise DataError(f"{where}: \"speed\" must be a finite non-negative number, got {speed!r}")
        if "path" not in rec:
            raise DataError(f"{where}: no \"path\"")
        ids.append(fid)
        cities.append(city)
        cmds.append(command_index(command, where))
        speeds.append(float(speed))
        regions.append(region)
        level = region_map.city_level(city)
        levels.append(-1 if level is None else level)
        wps.append(parse_waypoints(lab, f"{labels_path} (id {fid!r})"))
        paths.append(d / rec["path"])
    if len(by_id) != len(ids):
        extra = sorted(set(by_id) - seen)[:5]
        raise DataError(f"{labels_path}: {len(by_id) - len(ids)} labels have no frame in the manifest, e.g. {extra}")

    digest = hashlib.sha256()
    digest.update(manifest_path.read_bytes())
    digest.update(labels_path.read_bytes())
    sha = digest.hexdigest()
    images = _load_images(paths, ids, size, sha, split, cache_dir)
    return Split(
        split, ids, cities, images, np.asarray(cmds, np.int64), np.asarray(speeds, np.float32),
        np.asarray(regions, np.int64), np.stack(wps), sha, np.asarray(levels, np.int64),
    )


def _load_images(paths, ids, size, sha, split, cache_dir) -> np.ndarray:
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"{split}-{sha[:16]}-{size[0]}x{size[1]}.npy"
        if cache.is_file():
            arr = np.load(cache)
            if arr.shape == (len(paths), 3, *size):
                return arr
    arr = np.empty((len(paths), 3, *size), np.uint8)
    for i, (p, fid) in enumerate(zip(paths, ids)):
        arr[i] = _decode(p, size, f"frame {fid!r}")
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(f".{os.getpid()}.tmp.npy")  # runs may fill the cache side by side
        np.save(tmp, arr)
        tmp.replace(cache)
    return arr
