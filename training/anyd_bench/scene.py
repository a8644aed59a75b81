"""The road world of a city and the drives through it.

Each city has one area per neighbourhood type (``behaviour.AreaRules``): a square street grid,
placed spatially apart inside the city's extent (downtown at the centre, the others a few km
out), so that K-means over the drives' GPS traces separates them. A drive stays in one area; at
every intersection the driver picks a command (roughly 2:20:3 left:forward:right, turning back
at the area's edge), and the speed law of ``behaviour`` moves it along its route.

The truth of a frame is the ego's own plan: the same speed law rolled out for 2.5 s along the
path each command would take, assuming the lights stay as they are now. The drive itself
executes the first step of the plan for its command, so a frame's truth under its command is
what the ego does next unless a light changes.

>>> from anyd_bench.cities import load_cities
>>> table = load_cities()
>>> world = CityWorld(table["SGP"], table)
>>> drive = Drive(world, seed=0, index=0)
>>> frames = list(drive.run(n_frames=3, every=10))
>>> len(frames), frames[0].truth["forward"].shape
(3, (5, 2))
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import COMMANDS, N_WAYPOINTS, WAYPOINT_STEP_S
from .behaviour import (B_COMFORT, B_MAX, DEFAULT_VARIANT, V_TURN_ON_RED, AreaRules, CityRules, Manoeuvres, city_rules,
                        speed_profile)
from .cities import City, owner

DT = 0.1
"""Simulation step (s): also the video frame interval (10 fps)."""
DIRS = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])
"""Grid directions N, E, S, W (index = direction id)."""
COMMAND_PROBS = dict(zip(COMMANDS, (0.055, 0.82, 0.125)))
"""Driver's choice at an intersection; frames come out near 2:20:3 (forced turns at area edges included)."""
YELLOW_S = 3.0
STOP_GAP_M = 0.1
"""The ego halts this far before the stop line: it has not passed it, so its command still refers
to this intersection while it waits."""
EPOCH = 1_700_000_000
"""Drive start times are counted from here (2023-11-14T22:13:20Z)."""


def city_key(code: str) -> int:
    """A stable per-city number for seeding (independent of which other cities are generated)."""
    return zlib.crc32(code.encode())


@dataclass(frozen=True)
class Area:
    """One neighbourhood of a city: its rules, its geometry and its centre in the city's metres."""

    index: int
    rules: AreaRules
    centre: tuple  # (x, y) metres from the city centre
    geo: Manoeuvres
    side: int
    key: int  # seeds the per-intersection light phases and parked cars

    @property
    def half_nodes(self) -> int:
        return max(2, round(self.rules.half_size_m / self.rules.block_m))

    def light(self, i: int, j: int, direction: int, t: float) -> str:
        """State of the light facing traffic that travels in ``direction`` at node (i, j) at time t."""
        cycle = self.rules.light_cycle_s
        phase = (t + _node_hash(self.key, i, j) % 997 / 997.0 * cycle) % cycle
        if direction % 2 == 1:  # east-west traffic runs half a cycle after north-south
            phase = (phase + cycle / 2) % cycle
        green = cycle / 2 - YELLOW_S
        return "green" if phase < green else ("yellow" if phase < cycle / 2 else "red")

    # Where the rules of the road can change along a drive. A plain area is one neighbourhood, the
    # same everywhere; the patchwork variant's street grid (``patchwork.PatchGrid``) answers per
    # intersection and per stretch of road.
    def at_node(self, node) -> Area:
        """The area whose rules hold at intersection ``node`` (turn radii, stops, lights' rules)."""
        return self

    def start_node(self, rng: np.random.Generator) -> tuple:
        """A drive's first intersection: uniform over the inner nodes of the area."""
        n = self.half_nodes
        return (int(rng.integers(-n + 1, n)), int(rng.integers(-n + 1, n)))

    def speed_law(self, route: Route, k: int, kind: str, s: float) -> tuple:
        """``(v_norm, accel_factor, zones)`` of the speed law at arclength ``s`` on the path that
        takes manoeuvre ``kind`` at crossing ``k``: here the area's norm, everywhere (no zones)."""
        return self.rules.speed_norm, self.rules.accel_factor, ()


def _node_hash(key: int, i: int, j: int) -> int:
    return zlib.crc32(f"{key}:{i}:{j}".encode())


class CityWorld:
    """The areas of a city, placed inside its extent where the region lookup would find this city."""

    variant = None  # the patchwork variant's world is ``patchwork.PatchworkWorld``

    _BEARINGS = [(-1, 1), (1, -1), (1, 1), (-1, -1), (0, 1), (0, -1), (1, 0), (-1, 0)]

    def __init__(self, city: City, table: dict[str, City], rules: CityRules | None = None,
                 variant: str = DEFAULT_VARIANT, look: str | None = None):
        self.city = city
        self.rules = rules or city_rules(city.code, city.driving_side, variant, look)
        self.key = city_key(city.code)
        self.areas = self._place(table)

    def _fits(self, table, cx, cy, half) -> bool:
        for sx in (-1, 1):
            for sy in (-1, 1):
                lat, lon = self.city.to_latlon(cx + sx * half, cy + sy * half)
                if owner(table, lat, lon) != self.city.code:
                    return False
                # keep a margin to any other city's origin so nearest-origin lookups are not borderline
                for other in table.values():
                    if other.code != self.city.code and other.contains(lat, lon):
                        ox, oy = other.to_xy(lat, lon)
                        if math.hypot(ox, oy) < 1.15 * math.hypot(cx + sx * half, cy + sy * half):
                            return False
        return True

    def _place(self, table) -> tuple:
        r = self.rules
        out = []
        used: list[tuple] = []
        for idx, ar in enumerate(r.areas):
            geo = Manoeuvres(ar.lane_w, r.near_radius * ar.radius_scale, r.far_radius * ar.radius_scale)
            key = zlib.crc32(f"{self.city.code}:{ar.name}".encode())
            if ar.distance_m == 0.0:
                centre = (0.0, 0.0)
            else:
                centre = None
                dist = ar.distance_m
                while centre is None and dist > 1000.0:
                    for bx, by in self._BEARINGS:
                        if (bx, by) in used:
                            continue
                        norm = math.hypot(bx, by)
                        cx, cy = dist * bx / norm, dist * by / norm
                        if self._fits(table, cx, cy, ar.half_size_m + 100.0):
                            centre = (cx, cy)
                            used.append((bx, by))  # the next area goes in another direction
                            break
                    dist *= 0.85
                if centre is None:
                    raise ValueError(f"city {self.city.code}: no room inside its extent for a {ar.name} area")
            out.append(Area(idx, ar, centre, geo, r.side, key))
        return tuple(out)

    def drive_area(self, seed: int, index: int) -> Area:
        """The area of drive ``index``: by a golden-ratio sequence over the drive index, so any run
        of consecutive drives visits every area in proportion to its share, and even a small city's
        traces cover all."""
        shares = np.cumsum([a.rules.drive_share for a in self.areas])
        u = ((index + 0.5) * 0.6180339887498949 + (seed % 1000) * 0.1) % 1.0
        return self.areas[min(int(np.searchsorted(shares / shares[-1], u, side="right")), len(shares) - 1)]


@dataclass(frozen=True)
class Crossing:
    """An intersection on a route and what the ego does there."""

    node: tuple
    in_dir: int
    out_dir: int
    command: str
    kind: str
    s_stop: float  # arclength of the stop line on the route
    s_arc0: float
    s_arc1: float
    v_turn: float


class Route:
    """The ego's executed route: a polyline with arclengths, extended as the drive goes."""

    def __init__(self, area: Area, rules: CityRules, rng: np.random.Generator, node, direction, start_back_m):
        self.area, self.rules, self.rng = area, rules, rng
        self.pts = np.zeros((0, 2))
        self.cum = np.zeros(0)
        self.crossings: list[Crossing] = []
        start = self._to_world(node, direction, np.array([[area.geo.lane_w / 2, -start_back_m]]))
        self._append(start)
        self._add_crossing(tuple(node), direction)

    def _to_world(self, node, direction, local):
        b = self.area.rules.block_m
        h = DIRS[direction]
        r = np.array([h[1], -h[0]])
        c = np.array(node, dtype=float) * b
        return c + (self.area.side * local[:, :1]) * r + local[:, 1:2] * h

    def _append(self, pts):
        if len(self.pts):
            d = np.hypot(*(pts - np.vstack([self.pts[-1:], pts[:-1]])).T)
            keep = d > 1e-9
            pts, d = pts[keep], d[keep]
            self.cum = np.concatenate([self.cum, self.cum[-1] + np.cumsum(d)])
            self.pts = np.vstack([self.pts, pts])
        else:
            self.pts = pts.copy()
            self.cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])

    def out_dir(self, direction: int, kind: str) -> int:
        if kind == "straight":
            return direction
        right = (kind == "near") == (self.area.side > 0)
        return (direction + 1) % 4 if right else (direction + 3) % 4

    def _choose(self, node, direction) -> str:
        n = self.area.half_nodes
        cmds = list(COMMAND_PROBS)
        cmd = cmds[self.rng.choice(3, p=list(COMMAND_PROBS.values()))]

        def inside(c):
            nxt = np.array(node) + DIRS[self.out_dir(direction, self.rules.kind_of(c))].astype(int)
            return abs(nxt[0]) <= n and abs(nxt[1]) <= n

        if inside(cmd):
            return cmd
        if inside("forward"):
            return "forward"
        turns = [c for c in ("left", "right") if inside(c)]
        return turns[0] if len(turns) == 1 else turns[int(self.rng.integers(2))]

    def _add_crossing(self, node, direction):
        cmd = self._choose(node, direction)
        kind = self.rules.kind_of(cmd)
        m = self.area.at_node(node).geo.kinds[kind]
        pts = self._to_world(node, direction, m.points)
        self._append(pts[:1])
        s_stop = float(self.cum[-1])
        self._append(pts[1:])
        out = self.out_dir(direction, kind)
        self.crossings.append(Crossing(node, direction, out, cmd, kind, s_stop, s_stop + m.arc_start,
                                       s_stop + m.arc_end, m.v_turn(self.rules.lat_accel)))

    def ensure(self, s_needed: float):
        """Extend until the route reaches ``s_needed`` and has an uncommitted crossing past it."""
        while self.cum[-1] < s_needed or self.crossings[-1].s_stop <= s_needed:
            last = self.crossings[-1]
            node = (last.node[0] + int(DIRS[last.out_dir][0]), last.node[1] + int(DIRS[last.out_dir][1]))
            self._add_crossing(node, last.out_dir)

    def next_crossing(self, s: float) -> int:
        """Index of the first crossing whose stop line is still ahead (the command's crossing)."""
        for k, c in enumerate(self.crossings):
            if c.s_stop > s + 1e-9:
                return k
        raise AssertionError("route not extended")

    def pose(self, s: float):
        """Position and unit heading at arclength ``s``."""
        i = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.cum) - 2))
        seg = self.pts[i + 1] - self.pts[i]
        ln = self.cum[i + 1] - self.cum[i]
        pos = self.pts[i] + seg * ((s - self.cum[i]) / ln)
        return pos, seg / ln


@dataclass
class Frame:
    """One moment of a drive: what the camera needs and the truth for every command."""

    t: float  # absolute time, s since the Unix epoch
    pos: np.ndarray  # area-local metres
    heading: np.ndarray
    speed: float
    command: str
    truth: dict  # command -> (5, 2) ego-frame waypoints
    light: str  # the light the ego approaches ("none" when the area has no lights)
    xy: tuple  # city-local metres (for GPS)


class Drive:
    """One drive: an area of the city, a start, and the driver's choices, all from (seed, city, index)."""

    def __init__(self, world: CityWorld, seed: int, index: int):
        self.world, self.index = world, index
        self.rules = world.rules
        rng = np.random.default_rng([seed, world.key, index])
        self.area = world.drive_area(seed, index)
        node = self.area.start_node(rng)
        direction = int(rng.integers(4))
        ar = self.area.rules
        so = self.area.geo.stop_offset
        back = float(rng.uniform(so + 5.0, ar.block_m - so))
        self.route = Route(self.area, self.rules, rng, node, direction, back)
        self.s = 0.0
        norm = self.area.speed_law(self.route, 0, self.route.crossings[0].kind, 0.0)[0]
        self.v = 0.0 if rng.random() < 0.15 else float(rng.uniform(0.2, 1.1) * norm)
        first = self.route.crossings[0]
        if first.kind != "straight":  # the driver knew its turn: it is not going too fast to make it
            self.v = min(self.v, math.sqrt(first.v_turn ** 2 + 2 * B_COMFORT * first.s_arc0))
        self.t = float(EPOCH + index * 600 + int(rng.integers(60)))  # whole seconds: GPX times stay exact
        self.rng = rng
        self.stopped_at = -1  # the crossing whose stop-before-turn the ego has made

    @property
    def accel(self) -> float:
        return self.rules.accel * self.area.rules.accel_factor

    def _law(self, k: int, kind: str) -> tuple:
        """Norm, acceleration and zones ahead of the speed law from here, on the path of ``kind`` at
        crossing ``k``: the patch's where the car is, and the patches' ahead (patchwork only)."""
        norm, factor, zones = self.area.speed_law(self.route, k, kind, self.s)
        return norm, self.rules.accel * factor, tuple((zs, zv, self.rules.accel * zf) for zs, zv, zf in zones)

    def _constraints(self, k: int, kind: str, s: float, v: float, t: float):
        route, area = self.route, self.area
        turns, slow, stop = [], [], None
        if k > 0:
            prev = route.crossings[k - 1]
            if prev.kind != "straight" and s < prev.s_arc1:
                turns.append((prev.s_arc0, prev.s_arc1, prev.v_turn))
        c = route.crossings[k]
        here = area.at_node(c.node)  # the crossing's rules: those of the patch it is in
        m = here.geo.kinds[kind]
        if kind != "straight":
            turns.append((c.s_stop + m.arc_start, c.s_stop + m.arc_end, m.v_turn(self.rules.lat_accel)))
        state = area.light(c.node[0], c.node[1], c.in_dir, t)
        turn_on_red = self.rules.turn_on_red if here.rules.turn_on_red is None else here.rules.turn_on_red
        stop_turns = here.rules.stop_before_turn or self.rules.stop_before_turn
        if state == "yellow" and (self.rules.yellow_go or here.rules.yellow_go):
            state = "green"
        if (here.rules.all_way_stop or (kind != "straight" and stop_turns)) and k != self.stopped_at:
            # a full stop at the line before the turn (pedestrian streets); then the light decides
            if v * v / (2 * B_MAX) <= c.s_stop - s + 0.5:
                stop = c.s_stop - STOP_GAP_M if s < c.s_stop - STOP_GAP_M else c.s_stop - 1e-3
        if stop is None and state != "green":
            if kind == "near" and turn_on_red and state == "red":
                slow.append((c.s_stop, V_TURN_ON_RED))
            elif v * v / (2 * B_MAX) <= c.s_stop - s + 0.5:
                # halt just before the line; already inside that gap (e.g. rolling up to a turn on
                # red that has just turned yellow): halt at the line itself
                stop = c.s_stop - STOP_GAP_M if s < c.s_stop - STOP_GAP_M else c.s_stop - 1e-3
            # else: too close to stop, the ego drives through (a yellow/red dilemma, as in real traffic)
        return turns, slow, stop, state

    def _path(self, k: int, kind: str):
        """Polyline (points, arclengths on the route's scale) the ego would follow with manoeuvre ``kind`` at crossing k."""
        route = self.route
        c = route.crossings[k]
        if kind == c.kind:
            return route.pts, route.cum
        i_stop = int(np.searchsorted(route.cum, c.s_stop - 1e-6))
        i0 = max(0, i_stop - 400)
        m = self.area.at_node(c.node).geo.kinds[kind]
        man = route._to_world(c.node, c.in_dir, m.points)
        out = DIRS[route.out_dir(c.in_dir, kind)]
        pts = np.vstack([route.pts[i0:i_stop + 1], man[1:], man[-1:] + 150.0 * out])
        seg = np.hypot(*np.diff(pts, axis=0).T)
        cum = route.cum[i0] + np.concatenate([[0.0], np.cumsum(seg)])
        return pts, cum

    def feasible(self, k: int, kind: str) -> bool:
        """Whether the ego can still slow to the turn speed of ``kind`` at crossing k braking at B_MAX.
        A command given too late for its turn is carried out like a missed exit: straight on."""
        c = self.route.crossings[k]
        if kind == "straight" or kind == c.kind:  # the driver's own command: planned since far away
            return True
        m = self.area.at_node(c.node).geo.kinds[kind]
        vt = m.v_turn(self.rules.lat_accel) + 0.3
        return self.v ** 2 <= vt ** 2 + 2 * B_MAX * max(0.0, c.s_stop + m.arc_start - self.s)

    def plan(self, command: str) -> np.ndarray:
        """The ego-frame waypoints (5, 2) of the next 2.5 s if the command were ``command``."""
        route = self.route
        k = route.next_crossing(self.s)
        kind = self.rules.kind_of(command)
        if not self.feasible(k, kind):
            kind = "straight"
        turns, slow, stop, _ = self._constraints(k, kind, self.s, self.v, self.t)
        every = round(WAYPOINT_STEP_S / DT)
        norm, accel, zones = self._law(k, kind)
        S, _ = speed_profile(self.s, self.v, every * N_WAYPOINTS, DT, norm, accel, turns, slow, stop, zones)
        S = S[every - 1::every]
        pts, cum = self._path(k, kind)
        px = np.interp(S, cum, pts[:, 0])
        py = np.interp(S, cum, pts[:, 1])
        pos, h = route.pose(self.s)
        dx, dy = px - pos[0], py - pos[1]
        # ego frame: y forward along the heading, x to the right of it
        return np.stack([dx * h[1] - dy * h[0], dx * h[0] + dy * h[1]], axis=1)

    def step(self):
        route = self.route
        route.ensure(self.s + 250.0)
        k = route.next_crossing(self.s)
        c = route.crossings[k]
        turns, slow, stop, _ = self._constraints(k, c.kind, self.s, self.v, self.t)
        norm, accel, zones = self._law(k, c.kind)
        S, V = speed_profile(self.s, self.v, 1, DT, norm, accel, turns, slow, stop, zones)
        self.s, self.v, self.t = float(S[0]), float(V[0]), self.t + DT
        if stop is not None and self.v == 0.0:
            self.stopped_at = k

    def frame(self) -> Frame:
        route = self.route
        route.ensure(self.s + 250.0)
        k = route.next_crossing(self.s)
        c = route.crossings[k]
        pos, h = route.pose(self.s)
        truth = {cmd: self.plan(cmd) for cmd in COMMANDS}
        light = self.area.light(c.node[0], c.node[1], c.in_dir, self.t)
        xy = (self.area.centre[0] + pos[0], self.area.centre[1] + pos[1])
        return Frame(self.t, pos, h, self.v, c.command, truth, light, xy)

    def run(self, n_frames: int, every: int, trace_every: int = 0, trace: list | None = None):
        """Yield ``n_frames`` frames ``every`` steps apart; with ``trace``, also append
        ``(t, x, y)`` city-local positions every ``trace_every`` steps to it."""
        for step in range(n_frames * every):
            if trace is not None and trace_every and step % trace_every == 0:
                pos, _ = self.route.pose(self.s)
                trace.append((self.t, self.area.centre[0] + pos[0], self.area.centre[1] + pos[1]))
            if step % every == 0:
                yield self.frame()
            self.step()
