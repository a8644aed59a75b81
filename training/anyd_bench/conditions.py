"""Conditions of a drive that the camera shows and the driving rules ignore: the light, the air,
the camera's mount and the traffic around the ego. ``--conditions fleet-web`` draws them per drive
from a per-split distribution (the full description, with every range: ``CONDITIONS.md``):

- the labelled splits (``train``, ``val``) are the **fleets'** logs: each city belongs to one of
  three fleets (the paper's labelled data: Argoverse 2's six cities, nuScenes' two, Waymo's three),
  each fleet has one camera rig, and the fleets drove in daylight and clear air in the city's usual
  traffic;
- everything else (``test``, the generator's ``pool`` split and videos, and ``anyd_bench.pool``'s
  clips) is the **web**: any light (day, dusk, night), haze or rain, any mount (height, pitch,
  field of view) and any traffic density.

A drive's truth does not depend on them: the rules, the route and the speed law are the variant's
(``--variant``), and the conditions only reach ``render``. ``same`` (the default) is the benchmark
as before: one camera, daylight, clear air, for every split, byte for byte.

>>> import numpy as np
>>> c = draw("fleet-web", "train", "SGP", np.random.default_rng(0))
>>> c.fleet, c.light, c.weather, c.cam_hfov_deg, c.traffic
('B', 'day', 'clear', 65.0, 1.0)
>>> draw("same", "test", "SGP", np.random.default_rng(0)) is None
True
>>> w = draw("fleet-web", "test", "SGP", np.random.default_rng(3))
>>> w.fleet, WIDE["cam_hfov_deg"][0] <= w.cam_hfov_deg <= WIDE["cam_hfov_deg"][1]
('web', True)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .camera import Camera

CONDITIONS = ("same", "fleet-web")
"""``same``: every split from one distribution (one camera, daylight, clear air): the benchmark of
generator 2.0. ``fleet-web``: narrow fleet slices for the labelled splits, the wide world for the
rest."""
DEFAULT_CONDITIONS = "same"
HAZE_M = 160.0
"""Distance (m) at which the haze covers 1 − 1/e of a surface's colour: the hidden variant's clear
air (the renderer's default conditions and the fleets' draw)."""
CONDITIONS_VERSION = 1
"""Recorded in ``dataset.json`` and ``pool.json`` with the distributions below; bump it whenever a
range or a rendering effect of ``fleet-web`` changes."""

LABELLED_SPLITS = ("train", "val")
"""The splits drawn from the fleets; every other split, video and pool clip is drawn from the web."""

FLEETS = {
    # fleet: cities and the one camera rig (height m, pitch ° down, horizontal field of view °)
    "A": {"cities": ("PIT", "WDC", "MIA", "ATX", "PAO", "DTW"), "cam_height_m": 1.65, "cam_pitch_deg": 2.0,
          "cam_hfov_deg": 80.0},
    "B": {"cities": ("BOS", "SGP"), "cam_height_m": 1.5, "cam_pitch_deg": 5.0, "cam_hfov_deg": 65.0},
    "C": {"cities": ("PHX", "SFO", "MTV"), "cam_height_m": 2.05, "cam_pitch_deg": 7.0, "cam_hfov_deg": 100.0},
}
"""The paper's labelled data is three companies' logs; here each city's frames come from one fleet's
rig. A city outside the table (NRU, DEN, SIT) drives with fleet A."""
DEFAULT_FLEET = "A"

FLEET_DRAW = {
    "light": {"day": 1.0},
    "illum": (0.95, 1.05),  # uniform
    "kelvin": (5800.0, 6800.0),  # uniform
    "weather": {"clear": 1.0},
    "haze_m": (HAZE_M, HAZE_M),  # the hidden variant's clear air
    "rain": (0.0, 0.0),
    "traffic": (1.0, 1.0),  # the city's usual: the hidden variant's parked cars and queues
}
"""The labelled splits' distribution (the camera is the fleet's rig)."""

WIDE = {
    "light": {"day": 0.5, "dusk": 0.25, "night": 0.25},
    "illum": {"day": (0.8, 1.2), "dusk": (0.4, 0.7), "night": (0.05, 0.12)},
    "kelvin": {"day": (5000.0, 7500.0), "dusk": (2800.0, 4000.0), "night": (3000.0, 4500.0)},
    "weather": {"clear": 0.5, "haze": 0.25, "rain": 0.25},
    "haze_m": {"clear": (120.0, 250.0), "haze": (30.0, 80.0), "rain": (50.0, 110.0)},
    "rain": {"clear": (0.0, 0.0), "haze": (0.0, 0.0), "rain": (0.3, 1.0)},
    "traffic": (0.25, 3.0),  # log-uniform
    "cam_height_m": (1.2, 2.4),
    "cam_pitch_deg": (0.0, 8.0),
    "cam_hfov_deg": (60.0, 120.0),
}
"""The web's distribution: the test split, the pool and the videos."""

HEADLIGHTS = {"day": 0.0, "dusk": 0.3, "night": 0.9}
"""Headlight illumination of what lies in the beam, near the car (falls off over ``HEADLIGHT_M``)."""
CAMERA_GAIN = {"day": 1.0, "dusk": 1.4, "night": 2.4}
"""The camera's exposure gain: a dark scene is brightened, and its sensor noise with it."""
NOISE_SCALE = {"day": 1.0, "dusk": 1.4, "night": 1.8}
"""× the sensor noise (σ 3 at day), before the camera gain multiplies it too."""
RAIN_NOISE = 1.3


@dataclass(frozen=True)
class DriveConditions:
    """What one drive's camera sees under (recorded per frame in the manifest's ``conditions``)."""

    fleet: str  # "A", "B", "C": a labelled fleet's rig; "web": the wide world
    light: str  # day | dusk | night
    illum: float  # ambient illumination, 1 = the hidden variant's daylight
    kelvin: float  # colour temperature of the light (the camera's white balance corrects half of it)
    weather: str  # clear | haze | rain
    haze_m: float  # distance at which the air covers 1 − 1/e of a surface (160 m: the hidden variant)
    rain: float  # rain streak density, 0 = none, 1 = heavy
    traffic: float  # × the parked cars per 100 m and × the longest queue at red lights (1 = the usual)
    cam_height_m: float
    cam_pitch_deg: float
    cam_hfov_deg: float

    def camera(self) -> Camera:
        return Camera(hfov=self.cam_hfov_deg, pitch=self.cam_pitch_deg, height=self.cam_height_m)

    def as_dict(self) -> dict:
        return asdict(self)


def fleet_of(city: str) -> str:
    for name, f in FLEETS.items():
        if city in f["cities"]:
            return name
    return DEFAULT_FLEET


def _choice(probs: dict, rng: np.random.Generator) -> str:
    names = list(probs)
    return names[int(rng.choice(len(names), p=np.asarray([probs[n] for n in names], float)))]


def _u(lo_hi, rng: np.random.Generator, nd: int = 3) -> float:
    lo, hi = lo_hi
    return round(float(rng.uniform(lo, hi)), nd) if hi > lo else float(lo)


def draw(kind: str, split: str, city: str, rng: np.random.Generator) -> DriveConditions | None:
    """One drive's conditions (None for ``same``: the renderer's own path, the default bytes).
    ``rng`` is the drive's own stream, used for nothing else (draws are rounded: the record is
    exactly what is rendered)."""
    if kind not in CONDITIONS:
        raise ValueError(f"unknown conditions {kind!r}: expected one of {', '.join(CONDITIONS)}")
    if kind == "same":
        return None
    if split in LABELLED_SPLITS:
        name = fleet_of(city)
        rig = FLEETS[name]
        d = FLEET_DRAW
        return DriveConditions(
            fleet=name, light=_choice(d["light"], rng), illum=_u(d["illum"], rng), kelvin=_u(d["kelvin"], rng, 0),
            weather=_choice(d["weather"], rng), haze_m=_u(d["haze_m"], rng, 1), rain=_u(d["rain"], rng),
            traffic=_u(d["traffic"], rng), cam_height_m=rig["cam_height_m"], cam_pitch_deg=rig["cam_pitch_deg"],
            cam_hfov_deg=rig["cam_hfov_deg"])
    w = WIDE
    light = _choice(w["light"], rng)
    weather = _choice(w["weather"], rng)
    lo, hi = w["traffic"]
    return DriveConditions(
        fleet="web", light=light, illum=_u(w["illum"][light], rng), kelvin=_u(w["kelvin"][light], rng, 0),
        weather=weather, haze_m=_u(w["haze_m"][weather], rng, 1), rain=_u(w["rain"][weather], rng),
        traffic=round(float(math.exp(rng.uniform(math.log(lo), math.log(hi)))), 3),
        cam_height_m=_u(w["cam_height_m"], rng), cam_pitch_deg=_u(w["cam_pitch_deg"], rng, 2),
        cam_hfov_deg=_u(w["cam_hfov_deg"], rng, 2))


def drive_rng(seed: int, city_key: int, drive_index: int, stream: int = 5) -> np.random.Generator:
    """The stream of a drive's conditions (5) and of its per-frame effects such as rain (6): apart
    from the driver's (``[seed, city, drive]``) and the image jitter's (``[..., 1]``)."""
    return np.random.default_rng([seed, city_key, drive_index, stream])


def describe(kind: str) -> dict | None:
    """What ``dataset.json`` and ``pool.json`` record (None for ``same``: their bytes stay those of
    generator 2.0)."""
    if kind == "same":
        return None
    return {"name": kind, "version": CONDITIONS_VERSION, "labelled_splits": list(LABELLED_SPLITS),
            "fleets": {k: dict(v, cities=list(v["cities"])) for k, v in FLEETS.items()},
            "default_fleet": DEFAULT_FLEET, "fleet_draw": _jsonable(FLEET_DRAW), "wide": _jsonable(WIDE),
            "headlights": HEADLIGHTS, "camera_gain": CAMERA_GAIN, "noise_scale": NOISE_SCALE,
            "rain_noise": RAIN_NOISE, "doc": "training/anyd_bench/CONDITIONS.md"}


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, tuple):
        return list(d)
    return d


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """RGB multipliers of light at ``kelvin`` (Tanner Helland's fit of the Planckian locus) after a
    white balance that corrects half of the cast (in log space), relative to 6500 K.

    >>> [round(float(v), 2) for v in kelvin_rgb(6500.0)]
    [1.0, 1.0, 1.0]
    >>> r, g, b = kelvin_rgb(3000.0)
    >>> bool(r > g > b)
    True
    """
    def raw(k):
        t = k / 100.0
        r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
        g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
        return np.clip(np.array([r, g, b]), 1.0, 255.0)

    return np.sqrt(raw(kelvin) / raw(6500.0))
