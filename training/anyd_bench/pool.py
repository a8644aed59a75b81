"""The unlabelled video pool for semi-supervised training: city-tagged dash-cam clips, as the
paper's web videos are, with the truth held back for evaluating pseudo-labels only.

    python -m anyd_bench.pool --out .anyd/ssl/pool --frames 52000 --seed 0          # no GPS
    python -m anyd_bench.pool --out .anyd/ssl/pool-gps --frames 52000 --seed 0 --gps

Layout of ``--out``::

    <CITY>-<n>.mp4    H.264 clips, ``--seconds`` long at ``--fps`` frames/s
    manifest.jsonl    one line per clip: video, path, city, fps, speed (per frame); lat/lon with --gps
    manifest-gps.jsonl  the same clips with per-frame lat/lon (the pool as it would be with GPS)
    truth.jsonl       one line per frame, id ``<video>#<frame index>`` (anyd's video frame ids)
    pool.json         what was asked, counts per city, sha256 of both JSONL files

With ``--conditions fleet-web`` every clip is a drive of the wide world (any light, air, camera
mount and traffic: ``CONDITIONS.md``), recorded in its manifest line's ``conditions``; the truth is
the same as without.

Every city gets the same number of frames (``--frames`` over the cities), whatever its share of
the labelled splits: web videos can be collected for any city, and the low-shot cities are the
ones a pool should fill. Clips are written at 2 frames/s by default, the rate ``anyd pseudolabel``
samples videos at, so every rendered frame is labelled (a 30 fps camera sampled at 2/s gives the
same frames; rendering the 28 others would only cost time). The drives are new: their indices
start at ``POOL_DRIVE_BASE``, apart from every split, video and trace drive of ``generate``.

>>> import tempfile
>>> out = tempfile.mkdtemp()
>>> info = generate_pool(PoolConfig(out=out, frames=12, seed=1, cities=["PIT", "SGP"], seconds=3), log=None)
>>> info["counts"], info["clips"]
({'PIT': 6, 'SGP': 6}, {'PIT': 1, 'SGP': 1})
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import GENERATOR_VERSION
from .behaviour import DEFAULT_VARIANT, VARIANTS
from .camera import Camera
from .cities import PAPER_CITIES, CityTableError, load_cities, select
from .conditions import CONDITIONS, DEFAULT_CONDITIONS, describe
from .generate import FPS, GenerateError, _Jsonl, _sha256, _truth, _Video, drive_conditions
from .render import Renderer
from .scene import Drive
from .worlds import make_world

POOL_DRIVE_BASE = 30_000
"""First drive index of pool clips (``generate`` uses 0…, 10_000… for videos, 20_000… for traces)."""


@dataclass
class PoolConfig:
    """What to render; the CLI flags mirror its fields."""

    out: str
    frames: int = 52_000
    seed: int = 0
    cities: list = field(default_factory=lambda: list(PAPER_CITIES))
    fps: float = 2.0
    seconds: float = 60.0
    gps: bool = False
    variant: str = DEFAULT_VARIANT
    cities_file: str | None = None
    conditions: str = DEFAULT_CONDITIONS  # the clips are the web's: the "pool" draw of conditions

    def validate(self) -> None:
        if self.frames <= 0:
            raise GenerateError(f"--frames must be positive, got {self.frames}")
        if not (self.fps > 0 and FPS % self.fps == 0):
            raise GenerateError(f"--fps {self.fps} must divide the simulation rate {FPS} frames/s (1, 2, 5 or 10)")
        if not (self.seconds > 0 and math.isfinite(self.seconds)) or round(self.seconds * self.fps) < 1:
            raise GenerateError(f"--seconds {self.seconds} must give at least one frame at --fps {self.fps}")
        if self.variant not in VARIANTS:
            raise GenerateError(f"unknown --variant {self.variant!r}: expected one of {', '.join(VARIANTS)}")
        if self.conditions not in CONDITIONS:
            raise GenerateError(f"unknown --conditions {self.conditions!r}: expected one of {', '.join(CONDITIONS)}")


def generate_pool(cfg: PoolConfig, log=print) -> dict:
    """Render the pool described by ``cfg`` into ``cfg.out``; returns the ``pool.json`` object."""
    cfg.validate()
    table = load_cities(cfg.cities_file)
    try:
        cities = select(table, cfg.cities)
    except CityTableError as err:
        raise GenerateError(str(err)) from None
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    cam = Camera()
    every = round(FPS / cfg.fps)
    clip_frames = round(cfg.seconds * cfg.fps)
    per_city = [cfg.frames // len(cities) + (1 if i < cfg.frames % len(cities) else 0) for i in range(len(cities))]
    man, tru = _Jsonl(out / "manifest.jsonl"), _Jsonl(out / "truth.jsonl")
    gps_man = _Jsonl(out / "manifest-gps.jsonl")  # the same clips with their GPS: the second pool
    counts, clips = {}, {}
    for city, n_city in zip(cities, per_city):
        w = make_world(city, table, variant=cfg.variant)
        renderer = Renderer(w, cam)
        code, done, v = city.code, 0, 0
        while done < n_city:
            n = min(clip_frames, n_city - done)
            vid = f"{code}-{v}"
            drive = Drive(w, cfg.seed, POOL_DRIVE_BASE + v)
            rng = np.random.default_rng([cfg.seed, w.key, POOL_DRIVE_BASE + v, 1])
            cond, cond_renderer = drive_conditions(cfg.conditions, "pool", w, cfg.seed, POOL_DRIVE_BASE + v)
            writer = _Video(out / f"{vid}.mp4", cam, fps=cfg.fps)
            lats, lons, speeds = [], [], []
            for k, fr in enumerate(drive.run(n, every)):
                writer.write((cond_renderer or renderer).render(drive.area, fr, rng))
                lat, lon = city.to_latlon(*fr.xy)
                lats.append(round(float(lat), 7))
                lons.append(round(float(lon), 7))
                speeds.append(round(fr.speed, 3))
                tru.write(_truth(f"{vid}#{k}", code, fr))
            writer.close()
            rec = {"video": vid, "path": f"{vid}.mp4", "city": code, "fps": cfg.fps, "speed": speeds}
            if cond is not None:
                rec["conditions"] = cond.as_dict()
            gps_man.write({**rec, "lat": lats, "lon": lons})
            if cfg.gps:
                rec["lat"], rec["lon"] = lats, lons
            man.write(rec)
            done += n
            v += 1
        counts[code], clips[code] = done, v
        if log:
            log(f"{code}: {v} clips, {done} frames")
    man.close()
    tru.close()
    gps_man.close()
    info = {
        "schema": "anyd.pool/1",
        "generator": GENERATOR_VERSION,
        # ``conditions`` only when not ``same``: the default pool.json keeps its bytes
        "config": {k: v for k, v in asdict(cfg).items() if k != "out" and (k != "conditions" or v != DEFAULT_CONDITIONS)},
        "image": cam.as_dict(),
        "counts": counts,
        "clips": clips,
        "sha256": {name: _sha256(out / name) for name in ("manifest.jsonl", "manifest-gps.jsonl", "truth.jsonl")},
    }
    if describe(cfg.conditions) is not None:
        info["conditions"] = describe(cfg.conditions)
    (out / "pool.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def content_hash(out: str | Path) -> str:
    """sha256 over the pool's manifest, truth and clips (what the pseudo-labeller reads)."""
    out = Path(out)
    digest = hashlib.sha256()
    for p in [out / "manifest.jsonl", out / "truth.jsonl", *sorted(out.glob("*.mp4"))]:
        digest.update(p.name.encode() + b"\0" + p.read_bytes())
    return "sha256:" + digest.hexdigest()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_bench.pool", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="directory to write (created)")
    p.add_argument("--frames", type=int, default=PoolConfig.frames, help="frames over all cities, split evenly")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cities", default=",".join(PAPER_CITIES), help="comma-separated city codes")
    p.add_argument("--fps", type=float, default=PoolConfig.fps, help="frames per second of the clips")
    p.add_argument("--seconds", type=float, default=PoolConfig.seconds, help="length of each clip")
    p.add_argument("--gps", action="store_true", help="give each clip per-frame lat/lon (a second pool, with GPS)")
    p.add_argument("--variant", default=DEFAULT_VARIANT, choices=VARIANTS)
    p.add_argument("--cities-file", help="city table (default: the checkout's data/cities.toml)")
    p.add_argument("--conditions", default=DEFAULT_CONDITIONS, choices=CONDITIONS,
                   help="same (default): the benchmark's one camera in daylight; fleet-web: every clip from the "
                        "wide world (anyd_bench.generate --conditions; CONDITIONS.md)")
    a = p.parse_args(argv)
    cfg = PoolConfig(out=a.out, frames=a.frames, seed=a.seed, cities=a.cities.split(","), fps=a.fps,
                     seconds=a.seconds, gps=a.gps, variant=a.variant, cities_file=a.cities_file,
                     conditions=a.conditions)
    try:
        generate_pool(cfg, log=lambda m: print(m, file=sys.stderr))
    except GenerateError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
