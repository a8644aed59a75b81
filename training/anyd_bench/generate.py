"""Generate the benchmark: labelled splits, the unlabelled pool, pool videos and GPS traces.

Run from ``training/``::

    python -m anyd_bench.generate --out /tmp/bench --frames 30000 --seed 0
    python -m anyd_bench.generate --sample          # the small sample committed under data/

Layout of ``--out`` (``--sample`` writes ``frames/``, ``videos/`` and ``traces/`` of the same kind into ``data/``)::

    train/ val/ test/   manifest.jsonl, labels.jsonl, <CITY>/<id>.jpg
    pool/               manifest.jsonl, <CITY>/<id>.jpg   (no labels here)
    pool_truth.jsonl    the pool's labels, for evaluating pseudo-labels only
    videos/             <CITY>-<n>.mp4 (H.264, 10 fps), manifest.jsonl, truth.jsonl
    traces/<CITY>/sim-drives.gpx
    dataset.json        seed, generator version, cities, counts, sha256 of every label file

Everything is a pure function of the seed (and the city table): the same seed gives the same bytes.

>>> import tempfile
>>> out = tempfile.mkdtemp()
>>> ds = generate(Config(out=out, frames=60, seed=1, cities=["PIT", "SGP"], videos_per_city=0), log=None)
>>> sum(ds["counts"]["train"].values()) > 0, sorted(ds["counts"])
(True, ['pool', 'test', 'train', 'val'])
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from . import COMMANDS, GENERATOR_VERSION, N_WAYPOINTS, WAYPOINT_STEP_S
from .behaviour import DEFAULT_VARIANT, LOOKS, VARIANT_LOOK, VARIANTS
from .camera import Camera
from .cities import PAPER_CITIES, CityTableError, default_cities_path, load_cities, select
from .conditions import CONDITIONS, DEFAULT_CONDITIONS, describe, drive_rng
from .conditions import draw as draw_conditions
from .render import Renderer
from .scene import DT, CityWorld, Drive, Frame
from .patchwork import TRACE_DRIVES
from .traces import write_gpx
from .worlds import make_world

SPLITS = ("train", "val", "test", "pool")
DEFAULT_FRACTIONS = {"train": 0.6, "val": 0.1, "test": 0.1, "pool": 0.2}
FRAME_EVERY = 10
"""Simulation steps between frames of a split (1 s of driving): consecutive frames stay distinct."""
TRACE_EVERY = 20
"""Simulation steps between GPX trackpoints (2 s)."""
FPS = round(1 / DT)
VIDEO_DRIVE_BASE = 10_000
TRACE_DRIVE_BASE = 20_000
"""Drive indices of videos and trace-only drives start here, so they never repeat a split's drive."""


class GenerateError(ValueError):
    """The request cannot give a valid benchmark (unknown city, empty split, bad option)."""


@dataclass
class Config:
    """What to generate; the CLI flags mirror its fields (``--sample`` also sets the sample's defaults)."""

    out: str
    frames: int = 30_000
    seed: int = 0
    cities: list = field(default_factory=lambda: list(PAPER_CITIES))
    fractions: dict = field(default_factory=lambda: dict(DEFAULT_FRACTIONS))
    videos_per_city: int = 2
    video_seconds: float = 10.0
    cities_file: str | None = None
    jpeg_quality: int = 90
    trace_drives: int = 0  # extra unrendered drives per (largest; patchwork: every) city, only for the traces
    sample: bool = False  # one flat frame set (data/frames layout) instead of splits
    min_frames_per_city: int = 1
    variant: str = DEFAULT_VARIANT  # see behaviour.VARIANTS
    look: str | None = None  # behaviour.LOOKS; None: the variant's own
    conditions: str = DEFAULT_CONDITIONS  # conditions.CONDITIONS: pixels only, never the truth


def parse_fractions(text: str) -> dict:
    """``train=0.6,val=0.1,test=0.1,pool=0.2`` → dict; every split must appear, fractions sum to 1."""
    out = {}
    for part in text.split(","):
        name, _, value = part.partition("=")
        name = name.strip()
        if name not in SPLITS:
            raise GenerateError(f"--splits: unknown split {name!r} (expected {', '.join(SPLITS)})")
        try:
            out[name] = float(value)
        except ValueError:
            raise GenerateError(f"--splits: fraction of {name!r} is not a number: {value!r}") from None
        if not 0.0 <= out[name] <= 1.0:
            raise GenerateError(f"--splits: fraction of {name!r} must be in [0, 1], got {value}")
    for name in SPLITS:
        if out.get(name, 0.0) == 0.0:
            raise GenerateError(f"--splits: split {name!r} would be empty (fraction 0 or missing); every split needs frames")
    if abs(sum(out.values()) - 1.0) > 1e-6:
        raise GenerateError(f"--splits: fractions must sum to 1, got {sum(out.values()):.4f}")
    return out


def _largest_remainder(weights, total: int, minimum: int = 0) -> list[int]:
    w = np.asarray(weights, float)
    if total < minimum * len(w):
        minimum = 0
    rest = total - minimum * len(w)
    raw = w / w.sum() * rest
    base = np.floor(raw).astype(int)
    order = np.argsort(-(raw - base), kind="stable")
    base[order[: rest - base.sum()]] += 1
    return [int(b) + minimum for b in base]


def plan_city(n_frames: int, fractions: dict, rng: np.random.Generator) -> list[tuple[str, int]]:
    """Drives of one city as ``(split, n_frames)``: splits are assigned per drive (never per frame)
    so no drive leaks from train into a test split."""
    if n_frames <= 0:
        return []
    per_drive = int(np.clip(n_frames // 12, 4, 40))
    n_drives = math.ceil(n_frames / per_drive)
    names = list(fractions)
    quota = _largest_remainder([fractions[s] for s in names], n_drives, minimum=1 if n_drives >= len(names) else 0)
    labels = [s for s, q in zip(names, quota) for _ in range(q)]
    labels = [labels[i] for i in rng.permutation(len(labels))]
    sizes = [per_drive] * (n_drives - 1) + [n_frames - per_drive * (n_drives - 1)]
    return list(zip(labels, sizes))


def _round_wps(wps: np.ndarray) -> list:
    return [[round(float(x), 3), round(float(y), 3)] for x, y in wps]


def _truth(fid: str, code: str, fr: Frame) -> dict:
    return {"id": fid, "city": code, "command": fr.command,
            "waypoints": {c: _round_wps(fr.truth[c]) for c in COMMANDS}}


class _Jsonl:
    """A JSONL file written to ``<name>.partial`` and renamed when complete: a crash never leaves a
    half-written file that looks finished."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = path.with_name(path.name + ".partial")
        self.f = self.tmp.open("w")
        self.n = 0

    def write(self, rec: dict):
        self.f.write(json.dumps(rec, separators=(", ", ": ")) + "\n")
        self.n += 1

    def close(self):
        self.f.close()
        self.tmp.replace(self.path)


class _Video:
    """An MP4 written by piping raw RGB frames to ffmpeg (libx264, yuv420p, bit-exact flags)."""

    def __init__(self, path: Path, cam: Camera, fps: float = FPS):
        ffmpeg = shutil.which("ffmpeg")
        if ffmpeg is None:
            raise GenerateError("ffmpeg not found on PATH: install it (scripts/setup.sh) or pass --videos-per-city 0")
        self.path = path
        self.proc = subprocess.Popen(
            [ffmpeg, "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{cam.w}x{cam.h}",
             "-r", f"{fps:g}", "-i", "-", "-c:v", "libx264", "-preset", "medium", "-crf", "18", "-pix_fmt", "yuv420p",
             "-threads", "1", "-map_metadata", "-1", "-fflags", "+bitexact", "-flags:v", "+bitexact",
             "-movflags", "+faststart", str(path)],
            stdin=subprocess.PIPE, stderr=subprocess.PIPE)

    def write(self, img: np.ndarray):
        self.proc.stdin.write(np.ascontiguousarray(img).tobytes())

    def close(self):
        _, err = self.proc.communicate()
        if self.proc.returncode != 0:
            raise GenerateError(f"ffmpeg failed writing {self.path}: {err.decode(errors='replace').strip()}")


def _sha256(path: Path) -> str:
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


def _prepare(cfg: Config):
    """Validate ``cfg`` and plan every city's drives; the one place that refuses bad requests."""
    table = load_cities(cfg.cities_file)
    try:
        cities = select(table, cfg.cities)
    except CityTableError as err:
        raise GenerateError(str(err)) from None
    if cfg.look is not None and cfg.look not in LOOKS:
        raise GenerateError(f"unknown --look {cfg.look!r}: expected one of {', '.join(LOOKS)}")
    if cfg.variant not in VARIANTS:
        raise GenerateError(f"unknown --variant {cfg.variant!r}: expected one of {', '.join(VARIANTS)}")
    if cfg.conditions not in CONDITIONS:
        raise GenerateError(f"unknown --conditions {cfg.conditions!r}: expected one of {', '.join(CONDITIONS)}")
    if cfg.sample and cfg.conditions != DEFAULT_CONDITIONS:
        raise GenerateError(f"--sample writes the committed sample, which has no --conditions {cfg.conditions}")
    if cfg.frames <= 0:
        raise GenerateError(f"--frames must be positive, got {cfg.frames}")
    fractions = {"sample": 1.0} if cfg.sample else dict(cfg.fractions)
    if not cfg.sample:
        for name in SPLITS:
            if fractions.get(name, 0.0) <= 0.0:
                raise GenerateError(f"split {name!r} would be empty: its fraction is {fractions.get(name, 0.0)}")
    try:
        worlds = [make_world(c, table, variant=cfg.variant, look=cfg.look) for c in cities]
    except ValueError as err:  # a city too small for its neighbourhoods
        raise GenerateError(str(err)) from None
    budgets = _largest_remainder([w.rules.size for w in worlds], cfg.frames, cfg.min_frames_per_city)
    plans = {}
    for w, n in zip(worlds, budgets):
        plans[w.city.code] = plan_city(n, fractions, np.random.default_rng([cfg.seed, w.key, 7]))
    totals = {s: sum(n for p in plans.values() for sp, n in p if sp == s) for s in fractions}
    for s, n in totals.items():
        if n == 0:
            raise GenerateError(
                f"split {s!r} would be empty: {cfg.frames} frames over {len(cities)} cities are too few "
                f"(each split gets whole drives); ask for more --frames or a larger {s} fraction")
    return cities, worlds, plans, fractions


def _city_frames(w: CityWorld, plan, seed: int, trace: list | None = None):
    """Yield ``(split, frame id, drive, frame)`` for a city's planned drives, in a fixed order."""
    n_id = 0
    for d_idx, (split, nf) in enumerate(plan):
        drive = Drive(w, seed, d_idx)
        pts = []
        for fr in drive.run(nf, FRAME_EVERY, TRACE_EVERY, pts):
            yield split, f"{w.city.code}-{n_id:06d}", drive, fr
            n_id += 1
        if trace is not None:
            trace.append((f"{w.city.code}-drive-{d_idx:05d}", pts))


def manifest_record(fid: str, w: CityWorld, fr: Frame, conditions=None) -> dict:
    """The frame's manifest line (conventions: id, path, city, lat, lon, speed, command, timestamp;
    with ``--conditions`` other than ``same``, the drive's ``conditions`` too)."""
    code = w.city.code
    lat, lon = w.city.to_latlon(*fr.xy)
    rec = {"id": fid, "path": f"{code}/{fid}.jpg", "city": code, "lat": round(float(lat), 7),
           "lon": round(float(lon), 7), "speed": round(fr.speed, 3), "command": fr.command,
           "timestamp": round(fr.t, 1)}
    if conditions is not None:
        rec["conditions"] = conditions.as_dict()
    return rec


def drive_conditions(cfg_conditions: str, split: str, w: CityWorld, seed: int, drive_index: int):
    """A drive's conditions (None for ``same``) and the renderer that shows them (None: the city's
    default renderer). The draw has its own random stream: the driver's and the image jitter's
    streams are those of ``same``, so the truth and the per-frame jitter are the same."""
    cond = draw_conditions(cfg_conditions, split, w.city.code, drive_rng(seed, w.key, drive_index))
    if cond is None:
        return None, None
    return cond, Renderer(w, cond.camera(), conditions=cond, effects_rng=drive_rng(seed, w.key, drive_index, 6))


def simulate_labels(cfg: Config) -> dict:
    """The frames' manifest and truth records per split, without rendering or writing anything
    (fast: for tests and for checking label statistics).

    >>> recs = simulate_labels(Config(out="", frames=200, seed=0, cities=["MIA"]))
    >>> sorted(recs), len(recs["train"]["truth"]) == len(recs["train"]["manifest"])
    (['pool', 'test', 'train', 'val'], True)
    """
    _, worlds, plans, fractions = _prepare(cfg)
    out = {s: {"manifest": [], "truth": []} for s in fractions}
    for w in worlds:
        last, cond = None, None
        for split, fid, drive, fr in _city_frames(w, plans[w.city.code], cfg.seed):
            if drive is not last:
                cond = draw_conditions(cfg.conditions, split, w.city.code, drive_rng(cfg.seed, w.key, drive.index))
                last = drive
            out[split]["manifest"].append(manifest_record(fid, w, fr, cond))
            out[split]["truth"].append(_truth(fid, w.city.code, fr))
    return out


def trace_drive_count(cfg: Config, w: CityWorld, max_size: float) -> int:
    """Trace-only drives of a city: ``trace_drives`` scaled by the city's size (at least 12), or in
    the patchwork variant ``trace_drives`` in every city (``PATCHWORK.md``, Traces)."""
    if not cfg.trace_drives:
        return 0
    if w.variant == "patchwork":
        return cfg.trace_drives
    return max(round(cfg.trace_drives * w.rules.size / max_size), 12)


def trace_only_drive(w: CityWorld, seed: int, i: int) -> list:
    """The ``(t, x, y)`` trackpoints of trace-only drive ``i``: 60 s, unrendered."""
    drive = Drive(w, seed, TRACE_DRIVE_BASE + i)
    pts = []
    for _ in drive.run(1, 60 * FPS, TRACE_EVERY, pts):
        pass
    return pts


def write_traces(out: Path, w: CityWorld, tracks) -> int:
    """``traces/<CITY>/sim-drives.gpx`` of ``tracks`` = ``[(name, [(t, x, y), ...]), ...]`` (written
    aside and renamed); returns the trackpoints written."""
    city = w.city
    trace_path = out / "traces" / city.code / "sim-drives.gpx"
    trace_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = trace_path.with_name(trace_path.name + ".partial")
    with tmp.open("w") as f:
        latlon_tracks = [(name, [(t, *map(float, city.to_latlon(x, y))) for t, x, y in pts]) for name, pts in tracks]
        n = write_gpx(f, city.code, latlon_tracks)
    tmp.replace(trace_path)
    return n


def place_record(split: str, fid: str, w: CityWorld, fr: Frame) -> dict:
    """A frame's place in the patchwork variant's truth (``place_truth.jsonl``): its patch and type."""
    patch, kind = w.place_of(fr.xy)
    return {"id": fid, "city": w.city.code, "split": split, "patch": patch, "type": kind}


def simulate_places(cfg: Config, traces_out: str | Path | None = None) -> list[dict]:
    """Every split frame's place, without rendering: ``place_record``'s fields plus ``lat``/``lon``
    (the manifest's), the ``patch`` being the drive's area in the hidden and painted variants. With
    ``traces_out``, also writes ``traces/<CITY>/sim-drives.gpx`` there, the bytes ``generate``
    writes: how ``anyd_train.maps`` builds and scores maps at full size in a minute.

    >>> recs = simulate_places(Config(out="", frames=200, seed=0, cities=["MIA"]))
    >>> sorted({r["type"] for r in recs})
    ['downtown', 'highway', 'residential']
    """
    _, worlds, plans, _ = _prepare(cfg)
    max_size = max(w.rules.size for w in worlds)
    out = []
    for w in worlds:
        tracks = []
        for split, fid, drive, fr in _city_frames(w, plans[w.city.code], cfg.seed, tracks):
            if w.variant == "patchwork":
                rec = place_record(split, fid, w, fr)
            else:
                rec = {"id": fid, "city": w.city.code, "split": split, "patch": drive.area.index,
                       "type": drive.area.rules.name}
            man = manifest_record(fid, w, fr)
            out.append({**rec, "lat": man["lat"], "lon": man["lon"]})
        if traces_out is None:
            continue
        for v in range(cfg.videos_per_city):
            drive = Drive(w, cfg.seed, VIDEO_DRIVE_BASE + v)
            pts = []
            for _ in drive.run(round(cfg.video_seconds * FPS), 1, TRACE_EVERY, pts):
                pass
            tracks.append((f"{w.city.code}-video-{v}", pts))
        for i in range(trace_drive_count(cfg, w, max_size)):
            tracks.append((f"{w.city.code}-trace-{i:05d}", trace_only_drive(w, cfg.seed, i)))
        write_traces(Path(traces_out), w, tracks)
    return out


def generate(cfg: Config, log=print) -> dict:
    """Write the benchmark described by ``cfg``; returns the ``dataset.json`` object."""
    cities, worlds, plans, fractions = _prepare(cfg)
    out = Path(cfg.out)
    cam = Camera()
    frames_dir = out / "frames" if cfg.sample else out
    writers = {}
    if cfg.sample:
        writers["sample"] = (_Jsonl(frames_dir / "manifest.jsonl"), _Jsonl(frames_dir / "truth.jsonl"))
    else:
        for s in SPLITS:
            truth_path = out / "pool_truth.jsonl" if s == "pool" else out / s / "labels.jsonl"
            writers[s] = (_Jsonl(out / s / "manifest.jsonl"), _Jsonl(truth_path))
    vid_dir = out / "videos"
    vman = vtruth = None
    if cfg.videos_per_city > 0:
        vman, vtruth = _Jsonl(vid_dir / "manifest.jsonl"), _Jsonl(vid_dir / "truth.jsonl")
    counts = {s: {} for s in fractions}
    commands = {s: {c: 0 for c in COMMANDS} for s in fractions}
    places = _Jsonl(out / "place_truth.jsonl") if cfg.variant == "patchwork" else None
    trace_counts = {}
    n_video_frames = 0
    max_size = max(w.rules.size for w in worlds)

    last_drive = None
    for w in worlds:
        code, city = w.city.code, w.city
        renderer = Renderer(w, cam)
        tracks = []
        for split, fid, drive, fr in _city_frames(w, plans[code], cfg.seed, tracks):
            man, tru = writers[split]
            folder = (frames_dir if cfg.sample else out / split) / code
            folder.mkdir(parents=True, exist_ok=True)
            # one image-noise stream per drive, independent of the driver's choices
            if drive is not last_drive:
                rng = np.random.default_rng([cfg.seed, w.key, drive.index, 1])
                last_drive = drive
                cond, cond_renderer = drive_conditions(cfg.conditions, split, w, cfg.seed, drive.index)
            img = (cond_renderer or renderer).render(drive.area, fr, rng)
            Image.fromarray(img).save(folder / f"{fid}.jpg", quality=cfg.jpeg_quality)
            man.write(manifest_record(fid, w, fr, cond))
            tru.write(_truth(fid, code, fr))
            if places is not None:
                places.write(place_record(split, fid, w, fr))
            counts[split][code] = counts[split].get(code, 0) + 1
            commands[split][fr.command] += 1
        for v in range(cfg.videos_per_city):
            vid = f"{code}-{v}"
            drive = Drive(w, cfg.seed, VIDEO_DRIVE_BASE + v)
            rng = np.random.default_rng([cfg.seed, w.key, VIDEO_DRIVE_BASE + v, 1])
            cond, cond_renderer = drive_conditions(cfg.conditions, "videos", w, cfg.seed, VIDEO_DRIVE_BASE + v)
            vid_dir.mkdir(parents=True, exist_ok=True)
            writer = _Video(vid_dir / f"{vid}.mp4", cam)
            lats, lons, speeds, pts = [], [], [], []
            n = round(cfg.video_seconds * FPS)
            for k, fr in enumerate(drive.run(n, 1, TRACE_EVERY, pts)):
                writer.write((cond_renderer or renderer).render(drive.area, fr, rng))
                lat, lon = city.to_latlon(*fr.xy)
                lats.append(round(float(lat), 7))
                lons.append(round(float(lon), 7))
                speeds.append(round(fr.speed, 3))
                vtruth.write(_truth(f"{vid}#{k}", code, fr))
            writer.close()
            n_video_frames += n
            vrec = {"video": vid, "path": f"{vid}.mp4", "city": code, "fps": FPS, "lat": lats, "lon": lons,
                    "speed": speeds}
            if cond is not None:
                vrec["conditions"] = cond.as_dict()
            vman.write(vrec)
            tracks.append((f"{code}-video-{v}", pts))
        for i in range(trace_drive_count(cfg, w, max_size)):
            tracks.append((f"{code}-trace-{i:05d}", trace_only_drive(w, cfg.seed, i)))
        trace_counts[code] = write_traces(out, w, tracks)
        if log:
            log(f"{code}: " + ", ".join(f"{s} {counts[s].get(code, 0)}" for s in fractions)
                + f", videos {cfg.videos_per_city}, trace points {trace_counts[code]}")

    files = {}
    for s, (man, tru) in writers.items():
        man.close()
        tru.close()
        files[str(man.path.relative_to(out))] = _sha256(man.path)
        files[str(tru.path.relative_to(out))] = _sha256(tru.path)
    if vman is not None:
        vman.close()
        vtruth.close()
        files["videos/manifest.jsonl"] = _sha256(vman.path)
        files["videos/truth.jsonl"] = _sha256(vtruth.path)
    if places is not None:
        places.close()
        files["place_truth.jsonl"] = _sha256(places.path)
    label_files = [str(w[1].path.relative_to(out)) for w in writers.values()]
    if vtruth is not None:
        label_files.append("videos/truth.jsonl")
    digest = hashlib.sha256()
    for name in label_files:
        digest.update((out / name).read_bytes())
    ds = {
        "schema": "anyd.bench/1",
        "generator": GENERATOR_VERSION,
        "variant": cfg.variant,
        "look": cfg.look or VARIANT_LOOK[cfg.variant],
        "seed": cfg.seed,
        "frames": cfg.frames,
        "cities": [c.code for c in cities],
        "layout": "sample" if cfg.sample else "splits",
        "fractions": fractions,
        "counts": counts,
        "commands": commands,
        "videos": {"per_city": cfg.videos_per_city, "frames_each": round(cfg.video_seconds * FPS), "fps": FPS},
        "trace_points": trace_counts,
        "image": cam.as_dict(),
        "frame_interval_s": FRAME_EVERY * DT,
        "waypoints": {"n": N_WAYPOINTS, "step_s": WAYPOINT_STEP_S, "units": "m",
                      "frame": "ego: x lateral (right positive), y forward"},
        "labels_sha256": "sha256:" + digest.hexdigest(),
        "label_files": label_files,
        "sha256": files,
        "rules": {w.city.code: w.rules_summary() if w.variant == "patchwork" else _rules_summary(w) for w in worlds},
    }
    if cfg.variant == "patchwork":  # absent in the other variants: their dataset.json keeps its bytes
        from .patchwork import PATCHWORK_VERSION

        ds["patchwork"] = {"version": PATCHWORK_VERSION, "rules": "anyd_bench/PATCHWORK.md",
                           "trace_drives_per_city": cfg.trace_drives, "place_truth": "place_truth.jsonl"}
    if describe(cfg.conditions) is not None:  # absent: ``same`` (generator 2.0's bytes)
        ds["conditions"] = describe(cfg.conditions)
    ds_path = (frames_dir if cfg.sample else out) / "dataset.json"
    ds_path.write_text(json.dumps(ds, indent=2) + "\n")
    if log:
        log(summary(ds))
    return ds


def _rules_summary(w: CityWorld) -> dict:
    r = w.rules
    areas = []
    for a in w.areas:
        lat, lon = w.city.to_latlon(*a.centre)
        areas.append({"name": a.rules.name, "speed_norm_mps": a.rules.speed_norm,
                      "accel_mps2": round(r.accel * a.rules.accel_factor, 3),
                      "turn_on_red": r.turn_on_red if a.rules.turn_on_red is None else a.rules.turn_on_red,
                      "near_side_turn_radius_m": round(a.geo.near_radius, 3),
                      "far_side_turn_radius_m": round(a.geo.far_radius, 3),
                      "stop_before_turn": a.rules.stop_before_turn, "block_m": a.rules.block_m,
                      "lane_w_m": a.rules.lane_w, "half_size_m": a.rules.half_size_m,
                      "centre": {"lat": round(float(lat), 6), "lon": round(float(lon), 6)}})
    return {"driving_side": "right" if r.side > 0 else "left", "turn_on_red": r.turn_on_red,
            "near_side_turn_radius_m": r.near_radius, "far_side_turn_radius_m": r.far_radius,
            "accel_mps2": r.accel, "areas": areas}


def summary(ds: dict) -> str:
    """Frames per city and split, and the command ratio scaled to forward = 20."""
    splits = list(ds["counts"])
    lines = ["city  " + "".join(f"{s:>8}" for s in splits)]
    for code in ds["cities"]:
        lines.append(f"{code:<6}" + "".join(f"{ds['counts'][s].get(code, 0):>8}" for s in splits))
    lines.append("total " + "".join(f"{sum(ds['counts'][s].values()):>8}" for s in splits))
    tot = {c: sum(ds["commands"][s][c] for s in splits) for c in COMMANDS}
    scale = 20.0 / max(tot["forward"], 1)
    lines.append("commands left:forward:right = " + ":".join(f"{tot[c] * scale:.1f}" for c in COMMANDS)
                 + f" ({tot['left']}/{tot['forward']}/{tot['right']})")
    v = ds["videos"]
    lines.append(f"videos: {v['per_city']} per city x {v['frames_each']} frames at {v['fps']} fps")
    lines.append(f"labels {ds['labels_sha256']}")
    return "\n".join(lines)


def _clean(out: Path, sample: bool):
    """Remove what a previous run of the generator wrote there (only its own paths)."""
    if sample:
        for d in (out / "frames", out / "videos"):
            if d.exists():
                shutil.rmtree(d)
        for gpx in out.glob("traces/*/sim-drives.gpx"):
            gpx.unlink()
        return
    for name in (*SPLITS, "videos", "traces"):
        if (out / name).exists():
            shutil.rmtree(out / name)
    for name in ("pool_truth.jsonl", "place_truth.jsonl", "dataset.json"):
        if (out / name).exists():
            (out / name).unlink()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_bench.generate", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", help="output directory (default with --sample: the checkout's data/)")
    p.add_argument("--frames", type=int, help="frames over all splits (default 30000; 330 with --sample)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cities", help=f"comma-separated city codes (default: {','.join(PAPER_CITIES)})")
    p.add_argument("--splits", help="fractions, e.g. train=0.6,val=0.1,test=0.1,pool=0.2 (the default)")
    p.add_argument("--videos-per-city", type=int, help="pool videos per city (default 2; 1 with --sample)")
    p.add_argument("--video-seconds", type=float, help="length of each video (default 10; 5 with --sample)")
    p.add_argument("--cities-file", help=f"city table (default {default_cities_path()})")
    p.add_argument("--sample", action="store_true",
                   help="write the small committed sample: <out>/frames, <out>/videos, <out>/traces/*/sim-drives.gpx")
    p.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier run in --out")
    p.add_argument("--variant", choices=VARIANTS, default=DEFAULT_VARIANT,
                   help="hidden (default): one look for every place, the place's rules unseen in the image; "
                        "painted: generator 1.x, per-city palettes and per-neighbourhood street layouts; "
                        "patchwork: the hidden variant's rules and look, each city one street grid cut into 6-12 "
                        "touching patches of the three neighbourhood types, drives crossing their borders, traffic "
                        "hot spots that ignore the types; writes place_truth.jsonl (each frame's patch and type) "
                        "(training/anyd_bench/PATCHWORK.md)")
    p.add_argument("--trace-drives", type=int,
                   help="extra 60 s unrendered drives for the GPS traces only: per largest city, scaled by size "
                        "(default 48 with --sample, else 0); with --variant patchwork, in every city (default 150)")
    p.add_argument("--look", choices=LOOKS, help="override the variant's palette (pixels only, never the truth)")
    p.add_argument("--conditions", choices=CONDITIONS, default=DEFAULT_CONDITIONS,
                   help="same (default): one camera, daylight, clear air everywhere; fleet-web: the labelled "
                        "splits (train, val) from three fleets' rigs in daylight and clear air, the test split, "
                        "pool and videos from the wide world (any light, haze or rain, camera mount, traffic); "
                        "pixels only, the rules stay the variant's (training/anyd_bench/CONDITIONS.md)")
    a = p.parse_args(argv)
    try:
        if a.sample:
            out = Path(a.out) if a.out else default_cities_path().parent
        elif a.out:
            out = Path(a.out)
        else:
            raise GenerateError("--out is required (or --sample)")
        cfg = Config(
            out=str(out), seed=a.seed,
            frames=a.frames if a.frames is not None else (330 if a.sample else 30_000),
            cities=a.cities.split(",") if a.cities else list(PAPER_CITIES),
            fractions=parse_fractions(a.splits) if a.splits else dict(DEFAULT_FRACTIONS),
            videos_per_city=a.videos_per_city if a.videos_per_city is not None else (1 if a.sample else 2),
            video_seconds=a.video_seconds if a.video_seconds is not None else (5.0 if a.sample else 10.0),
            cities_file=a.cities_file, sample=a.sample,
            trace_drives=a.trace_drives if a.trace_drives is not None else (
                48 if a.sample else (TRACE_DRIVES if a.variant == "patchwork" else 0)),
            min_frames_per_city=10 if a.sample else 1,
            variant=a.variant, look=a.look, conditions=a.conditions,
        )
        if cfg.trace_drives < 0:
            raise GenerateError("--trace-drives must be >= 0")
        if cfg.videos_per_city < 0 or cfg.video_seconds <= 0:
            raise GenerateError("--videos-per-city must be >= 0 and --video-seconds > 0")
        if not a.sample and out.exists() and any(out.iterdir()):
            if not a.overwrite:
                raise GenerateError(f"{out} is not empty: pass --overwrite to replace an earlier run's outputs")
        if a.sample or a.overwrite:
            _clean(out, a.sample)
        generate(cfg)
    except (GenerateError, CityTableError) as err:
        print(f"generate: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
