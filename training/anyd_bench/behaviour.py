"""Per-city driving rules, the geometry of a manoeuvre at an intersection, and the speed law.

What makes the benchmark need geo-conditioning lives here: the image shows the road, the lights
and the other vehicles, but the future path also depends on rules of the place that the image
shows weakly or not at all:

- the side of the road (left-hand traffic in SGP mirrors every manoeuvre);
- turning on red: the *near-side* turn (right in right-hand traffic, left in SGP) may go on red
  at walking pace in some cities, must wait in others;
- turn radii: the far-side turn (which crosses the oncoming lane) is wider than the near-side
  one, so left-hand cities get wide right turns; radii also differ per city;
- neighbourhood speed norms (a slow downtown, a medium residential area, a fast arterial
  "highway" area per city) and per-city acceleration: after a stop, or from any current speed,
  the ego accelerates toward the norm of the neighbourhood it is in, gently downtown and briskly
  on the arterials.

Geometry is written once for right-hand traffic in an intersection-local frame (entering heading
+y, intersection centre at the origin, x to the right) and mirrored (x → −x, left ↔ right) for
left-hand traffic, so a left-hand city is exactly the mirror image of a right-hand one with the
same parameters.

>>> rules = city_rules("SGP", "left")
>>> rules.side, rules.kind_of("left"), rules.kind_of("right")
(-1, 'near', 'far')
>>> geo = Manoeuvres(lane_w=3.5, near_radius=5.0, far_radius=9.0)
>>> round(geo.stop_offset, 2), geo.kinds["near"].v_turn(2.5) < geo.kinds["far"].v_turn(2.5)
(7.75, True)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from . import COMMANDS

B_COMFORT = 3.0
"""Comfortable deceleration (m/s²) for planned braking before turns and stop lines."""
B_MAX = 6.0
"""Hardest braking (m/s²): a light that turns when the ego cannot stop with it is driven through."""
V_TURN_ON_RED = 1.5
"""Walking-pace speed (m/s) at the stop line for a permitted turn on red."""
ARC_STEP_M = 0.2
"""Sampling of turn arcs in path polylines."""


VARIANTS = ("hidden", "painted", "patchwork")
"""Benchmark variants. ``hidden`` (the default since generator 2.0): every city and neighbourhood
looks the same (one palette, one street layout), and the rules that differ by place are strong
neighbourhood rules the image does not show. ``painted`` (generator 1.x): per-city palettes and
per-neighbourhood street layouts, so the image itself tells the place apart. ``patchwork``
(``anyd_bench/PATCHWORK.md``): the hidden variant's rules and look, but each city one street grid
cut into 6-12 touching patches of the three neighbourhood types, crossed by the drives."""
DEFAULT_VARIANT = "hidden"
LOOKS = ("uniform", "per-city")
"""How frames look: ``uniform`` (one palette) or ``per-city`` palettes. Each variant has its own
(``VARIANT_LOOK``); overriding it changes the pixels and never the truth."""
VARIANT_LOOK = {"hidden": "uniform", "painted": "per-city", "patchwork": "uniform"}


@dataclass(frozen=True)
class AreaRules:
    """One neighbourhood type of a city: what the driver does there and how its streets are laid out."""

    name: str
    speed_norm: float  # m/s the ego drives at on open road
    accel_factor: float  # times the city's acceleration: gentle downtown, brisk on the arterials
    block_m: float  # street grid spacing
    lane_w: float  # one lane per direction
    shoulder_m: float  # parking lane / shoulder between lane edge and kerb
    light_cycle_s: float
    parked_per_100m: float  # parked cars per 100 m of kerb
    drive_share: float  # share of the city's drives in this area
    half_size_m: float  # the drives stay in a square of this half-size
    distance_m: float  # distance of the area centre from the city centre
    # Neighbourhood rules of the ``hidden`` variant (the defaults are the ``painted`` variant's:
    # the city's rules everywhere).
    turn_on_red: bool | None = None  # None: the city's rule
    radius_scale: float = 1.0  # times the city's turn radii
    stop_before_turn: bool = False  # every turn starts from a full stop at the line
    all_way_stop: bool = False  # every crossing, straight on too, starts from a full stop at the line
    yellow_go: bool = False  # a yellow light is driven through here whatever the city's rule


@dataclass(frozen=True)
class Palette:
    """Colours (RGB 0..255) of a city's look; ``centre_line`` is "double_yellow" or "dashed_white"."""

    sky_top: tuple
    sky_horizon: tuple
    ground: tuple
    sidewalk: tuple
    kerb: tuple
    road: tuple
    marking: tuple
    centre: tuple
    centre_line: str
    cars: tuple = ((200, 30, 30), (30, 60, 160), (230, 230, 230), (40, 40, 40), (150, 150, 160), (200, 170, 40))


@dataclass(frozen=True)
class CityRules:
    """Driving rules of one city (see the module doc for why each one is there)."""

    code: str
    side: int  # +1 right-hand traffic, -1 left-hand
    turn_on_red: bool  # the near-side turn may proceed on red (at V_TURN_ON_RED)
    near_radius: float
    far_radius: float
    accel: float  # m/s² toward the speed norm
    lat_accel: float  # m/s², sets turn speeds
    size: float  # relative number of frames (uneven on purpose)
    areas: tuple  # AreaRules, downtown first
    palette: Palette
    # city-wide rules of the ``hidden`` variant
    yellow_go: bool = False  # a yellow light is driven through (the ego brakes only for red)
    stop_before_turn: bool = False  # every turn, anywhere in the city, starts from a full stop

    def kind_of(self, command: str) -> str:
        """Manoeuvre kind of a command: ``straight``, ``near`` (turn toward the kerb side) or ``far``."""
        if command == "forward":
            return "straight"
        if command not in COMMANDS:
            raise ValueError(f"unknown command {command!r}: expected one of {COMMANDS}")
        return "near" if (command == "right") == (self.side > 0) else "far"


def _areas(down: float, res: float, hwy: float) -> tuple:
    return (
        AreaRules("downtown", down, 0.7, 80.0, 3.2, 2.0, 40.0, 6.0, 0.45, 500.0, 0.0),
        AreaRules("residential", res, 1.0, 120.0, 3.4, 2.0, 50.0, 3.0, 0.35, 800.0, 4500.0),
        AreaRules("highway", hwy, 1.4, 300.0, 3.6, 2.5, 60.0, 0.0, 0.20, 1500.0, 7000.0),
    )


_US = dict(sidewalk=(165, 162, 155), kerb=(200, 198, 190), marking=(235, 235, 230), centre=(225, 185, 40), centre_line="double_yellow")

PALETTES = {
    "PIT": Palette((95, 125, 170), (190, 200, 210), (80, 110, 60), road=(70, 70, 74), **_US),
    "WDC": Palette((90, 140, 200), (200, 215, 230), (95, 125, 70), road=(85, 85, 88), **_US),
    "MIA": Palette((40, 120, 220), (170, 210, 240), (110, 150, 80), road=(95, 95, 95), **_US),
    "ATX": Palette((60, 130, 210), (210, 220, 225), (150, 140, 90), road=(90, 86, 82), **_US),
    "PAO": Palette((70, 140, 215), (205, 220, 235), (130, 140, 80), road=(80, 80, 84), **_US),
    "DTW": Palette((110, 125, 150), (185, 190, 195), (85, 105, 70), road=(65, 65, 68), **_US),
    "BOS": Palette((100, 130, 175), (195, 200, 210), (75, 100, 65), road=(75, 74, 76), **_US),
    "SGP": Palette((60, 120, 200), (190, 215, 235), (60, 130, 60), (175, 165, 150), (210, 190, 60), (75, 78, 80),
                   (240, 240, 240), (240, 240, 240), "dashed_white"),
    "PHX": Palette((60, 140, 230), (225, 220, 205), (190, 160, 110), road=(100, 95, 90), **_US),
    "SFO": Palette((140, 160, 185), (215, 215, 215), (105, 120, 85), road=(78, 78, 82), **_US),
    "MTV": Palette((75, 145, 215), (210, 222, 235), (140, 145, 85), road=(82, 82, 86), **_US),
}

# code: (turn_on_red, near_radius, far_radius, accel, speed norms (downtown, residential, highway), size)
_TABLE = {
    "PIT": (True, 4.5, 7.5, 1.8, (6.5, 11.0, 22.0), 20.0),
    "WDC": (False, 5.0, 8.0, 1.6, (7.0, 11.5, 23.0), 12.0),
    "MIA": (True, 6.0, 9.0, 2.2, (8.0, 13.0, 26.0), 16.0),
    "ATX": (True, 6.0, 9.5, 2.2, (8.5, 13.0, 27.0), 14.0),
    "PAO": (True, 5.5, 8.5, 1.7, (7.5, 11.0, 24.0), 3.5),
    "DTW": (True, 6.5, 10.0, 2.4, (8.5, 14.0, 27.0), 10.0),
    "BOS": (False, 4.0, 7.0, 1.5, (6.0, 10.0, 22.0), 8.0),
    "SGP": (False, 5.0, 11.0, 1.8, (7.5, 12.0, 22.0), 2.5),
    "PHX": (True, 7.0, 10.5, 2.5, (9.0, 14.0, 28.0), 9.0),
    "SFO": (True, 4.5, 7.5, 1.6, (6.0, 10.0, 23.0), 7.0),
    "MTV": (False, 5.5, 8.5, 1.9, (7.5, 12.0, 25.0), 1.5),
}

_GENERIC_PALETTE = Palette((90, 135, 200), (200, 210, 220), (100, 125, 75), road=(80, 80, 84), **_US)

# The ``hidden`` variant. Per city: (turn_on_red on residential streets, near/far radius, accel,
# (downtown, residential, arterial) speed norms in m/s, size). Downtown is a 25-35 km/h zone
# (school and shopping streets: gentle acceleration, no turn on red, every turn from a full stop
# at the line, tight corners); residential follows the city's own turn-on-red rule; arterials are
# 60-80 km/h with brisk acceleration, turn on red allowed where the city allows it anywhere, and
# wide, fast corners. Sizes as in the painted variant (MTV, SGP and PAO are the low-shot cities).
_HIDDEN_TABLE = {
    # code: (turn_on_red, near/far radius, accel, norms, size, yellow_go, stop_before_turn, lat_accel,
    #        residential all-way stops)
    "PIT": (True, 4.0, 7.0, 1.6, (6.5, 10.0, 14.5), 20.0, False, False, 2.2, True),
    "WDC": (False, 5.0, 8.0, 1.4, (7.5, 11.0, 16.0), 12.0, False, True, 2.4, False),
    "MIA": (True, 7.5, 11.5, 2.6, (10.5, 15.5, 22.5), 16.0, True, False, 3.0, False),
    "ATX": (True, 7.0, 11.0, 2.4, (9.5, 14.0, 20.5), 14.0, True, False, 2.8, True),
    "PAO": (True, 5.5, 9.0, 1.6, (7.0, 10.5, 15.5), 3.5, False, False, 2.3, True),
    "DTW": (True, 8.5, 12.5, 3.0, (11.5, 17.0, 25.0), 10.0, True, False, 3.2, False),
    "BOS": (False, 3.0, 5.0, 1.1, (5.5, 8.0, 11.5), 8.0, False, True, 1.8, True),
    "SGP": (False, 5.0, 11.0, 1.8, (8.0, 12.0, 17.5), 2.5, False, True, 2.5, False),
    "PHX": (True, 10.0, 14.0, 3.2, (12.5, 18.5, 27.0), 9.0, True, False, 3.2, False),
    "SFO": (True, 3.5, 6.0, 1.2, (5.5, 8.5, 12.5), 7.0, False, True, 2.0, True),
    "MTV": (False, 6.0, 9.5, 2.2, (8.5, 12.5, 18.5), 1.5, True, False, 2.6, True),
}



_HIDDEN_PALETTE = Palette((90, 135, 200), (200, 210, 220), (100, 125, 75), road=(80, 80, 84), **_US)
"""One look for every city of the hidden variant (left-hand cities keep it too: their side of the
road shows in the geometry, as on a real camera)."""


def _hidden_areas(down: float, res: float, hwy: float, turn_on_red: bool, all_way_stop: bool) -> tuple:
    # same street layout everywhere (120 m blocks, 3.4 m lanes, 3 parked cars per 100 m, 50 s
    # lights); placement (share, half size, distance) as in the painted variant
    look = dict(block_m=120.0, lane_w=3.4, shoulder_m=2.0, light_cycle_s=50.0, parked_per_100m=3.0)
    return (
        AreaRules("downtown", down, 0.7, drive_share=0.45, half_size_m=500.0, distance_m=0.0,
                  turn_on_red=turn_on_red, radius_scale=0.8, stop_before_turn=True, all_way_stop=not all_way_stop, **look),
        AreaRules("residential", res, 1.0, drive_share=0.35, half_size_m=800.0, distance_m=4500.0,
                  turn_on_red=turn_on_red, radius_scale=1.0, all_way_stop=all_way_stop, **look),
        AreaRules("highway", hwy, 1.4, drive_share=0.20, half_size_m=1500.0, distance_m=7000.0,
                  turn_on_red=turn_on_red, radius_scale=1.6, yellow_go=True, **look),
    )


def city_rules(code: str, driving_side: str, variant: str = DEFAULT_VARIANT, look: str | None = None) -> CityRules:
    """Rules of a city in a benchmark ``variant``: the tuned table for the paper's 11 cities; other
    cities of the table get middle-of-the-road rules mirrored for their driving side (and a small
    share of frames).

    >>> city_rules("PIT", "right", "hidden").palette == city_rules("SGP", "left", "hidden").palette
    True
    >>> city_rules("PIT", "right", "painted").palette == city_rules("SGP", "left", "painted").palette
    False
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown benchmark variant {variant!r}: expected one of {', '.join(VARIANTS)}")
    if look is not None and look not in LOOKS:
        raise ValueError(f"unknown look {look!r}: expected one of {', '.join(LOOKS)}")
    rules = _city_rules(code, driving_side, variant)
    if look is None or look == VARIANT_LOOK[variant]:
        return rules
    if look == "uniform":
        return dataclasses.replace(rules, palette=_HIDDEN_PALETTE)
    painted = _city_rules(code, driving_side, "painted")
    return dataclasses.replace(rules, palette=painted.palette)


def _city_rules(code: str, driving_side: str, variant: str) -> CityRules:
    side = 1 if driving_side == "right" else -1
    if variant in ("hidden", "patchwork"):  # the patchwork's types are the hidden variant's neighbourhoods
        tor, rn, rf, acc, norms, size, yellow_go, stop_turns, lat_acc, aws = _HIDDEN_TABLE.get(
            code, (side > 0, 5.5, 9.0, 2.0, (8.5, 12.0, 16.5), 2.0, False, False, 2.5, False))
        return CityRules(code, side, tor, rn, rf, acc, lat_acc, size, _hidden_areas(*norms, tor, aws), _HIDDEN_PALETTE,
                         yellow_go, stop_turns)
    if code in _TABLE:
        tor, rn, rf, acc, norms, size = _TABLE[code]
        return CityRules(code, side, tor, rn, rf, acc, 2.5, size, _areas(*norms), PALETTES[code])
    palette = _GENERIC_PALETTE
    if side < 0:
        palette = Palette(**{**palette.__dict__, "centre": (240, 240, 240), "centre_line": "dashed_white"})
    return CityRules(code, side, side > 0, 5.5, 9.0, 2.0, 2.5, 2.0, _areas(7.5, 12.0, 24.0), palette)


@dataclass(frozen=True)
class Manoeuvre:
    """A manoeuvre's path from the stop line (local RHT frame), and where its arc lies along it."""

    kind: str
    points: np.ndarray  # (M, 2), starts at the stop line point (lane_w/2, -stop_offset)
    arc_start: float  # arclength from the stop line to the arc start (inf for straight)
    arc_end: float
    radius: float  # inf for straight
    exit_heading: tuple  # local unit vector of travel after the manoeuvre

    def v_turn(self, lat_accel: float) -> float:
        return math.sqrt(lat_accel * self.radius) if math.isfinite(self.radius) else math.inf


@dataclass
class Manoeuvres:
    """The three manoeuvres at an intersection of an area with lanes ``lane_w`` and a city's radii.

    The stop line lies before the start of either turn arc and before the cross street's edge,
    so the path up to the stop line is the same whatever the command: that is where the ego
    commits to a command.
    """

    lane_w: float
    near_radius: float
    far_radius: float
    stop_offset: float = field(init=False)
    kinds: dict = field(init=False)
    min_stop_offset: float = 0.0
    """The stop line at least this far before the crossing's centre: the patchwork variant puts every
    stop line of its one street grid at the same distance, whatever the patch's turn radii."""

    def __post_init__(self):
        hl = self.lane_w / 2
        y_near = -hl - self.near_radius  # arc start of the near-side turn
        y_far = hl - self.far_radius
        self.stop_offset = max(self.lane_w + 1.0, -y_near + 0.5, -y_far + 0.5, self.min_stop_offset)
        s0 = np.array([[hl, -self.stop_offset]])
        straight = np.vstack([s0, [[hl, self.lane_w]]])
        self.kinds = {
            "straight": Manoeuvre("straight", straight, math.inf, math.inf, math.inf, (0.0, 1.0)),
            "near": self._turn(s0, hl, y_near, self.near_radius, +1),
            "far": self._turn(s0, hl, y_far, self.far_radius, -1),
        }

    def _turn(self, s0, hl, y0, r, sign) -> Manoeuvre:
        # sign +1: clockwise around (hl + r, y0) to heading +x; -1: counter-clockwise around (hl - r, y0) to -x.
        n = max(8, math.ceil(0.5 * math.pi * r / ARC_STEP_M))
        a = np.linspace(0.0, 0.5 * math.pi, n + 1)
        cx = hl + sign * r
        arc = np.stack([cx - sign * r * np.cos(a), y0 + r * np.sin(a)], axis=1)
        pts = np.vstack([s0, arc])
        a0 = y0 + self.stop_offset
        return Manoeuvre("near" if sign > 0 else "far", pts, a0, a0 + 0.5 * math.pi * r, r, (float(sign), 0.0))


def speed_profile(s: float, v: float, n_steps: int, dt: float, v_norm: float, accel: float,
                  turns=(), slow_points=(), stop_at: float | None = None, zones=()) -> tuple[np.ndarray, np.ndarray]:
    """Arclengths and speeds after each of ``n_steps`` steps of the ego's speed law.

    The law: accelerate at ``accel`` toward the neighbourhood norm, capped by comfortable braking
    curves (``B_COMFORT``) toward every constraint ahead: ``turns`` = ``(s0, s1, v_turn)`` speed
    limits on arcs, ``slow_points`` = ``(s, v_max)``, ``stop_at`` = a stop line to halt at. Braking
    never exceeds ``B_MAX``. All positions are arclengths along the path, in metres.

    ``zones`` (the patchwork variant's patch borders ahead, ``(s_start, v_norm, accel)`` in
    arclength order): from ``s_start`` on, the norm and the acceleration are the zone's, so the law
    follows the patch the car is in at each step; a zone's norm is also a limit from its start on,
    braked for comfortably before it, as a driver slows for a speed-limit sign.

    >>> S, V = speed_profile(0.0, 10.0, 25, 0.1, 10.0, 2.0, stop_at=30.0)
    >>> bool(S[-1] <= 30.0 and V[-1] < 10.0 and (S[1:] >= S[:-1]).all())
    True
    >>> S, V = speed_profile(0.0, 10.0, 60, 0.1, 10.0, 2.0, zones=((20.0, 5.0, 1.0),))
    >>> bool(abs(V[S < 20.0][-1] - 5.0) < 0.6 and abs(V[-1] - 5.0) < 1e-9)
    True
    """
    S = np.empty(n_steps)
    V = np.empty(n_steps)
    base_norm, base_accel = v_norm, accel
    for k in range(n_steps):
        if zones:
            v_norm, accel = base_norm, base_accel
            for zs, zv, za in zones:
                if s >= zs:
                    v_norm, accel = zv, za
        cap = v_norm
        for s0, s1, vt in turns:
            if s <= s1:
                cap = min(cap, vt if s >= s0 else math.sqrt(vt * vt + 2 * B_COMFORT * (s0 - s)))
        for sp, vp in slow_points:
            if s <= sp:
                cap = min(cap, math.sqrt(vp * vp + 2 * B_COMFORT * (sp - s)))
        if stop_at is not None:
            cap = min(cap, math.sqrt(2 * B_COMFORT * max(0.0, stop_at - s)))
        for zs, zv, _ in zones:
            if s < zs:
                cap = min(cap, math.sqrt(zv * zv + 2 * B_COMFORT * (zs - s)))
        v_new = max(0.0, v - B_MAX * dt, min(v + accel * dt, cap))
        s_new = s + 0.5 * (v + v_new) * dt
        if stop_at is not None and s_new >= stop_at:
            s_new, v_new = max(s, stop_at), 0.0
        s, v = s_new, v_new
        S[k], V[k] = s, v
    return S, V
