"""A vectorised numpy rasteriser: the front camera's view of a city area's street grid.

A pinhole camera (``anyd_bench.camera.Camera``) looks along the ego heading, a little down. Every pixel below the
horizon is intersected with the ground plane once (the rays are fixed in the ego frame), so a
frame costs one rigid transform of those ground points into the world and a few comparisons to
classify them: road, lane edge, centre line, stop lines, kerb, sidewalk, verge. Vehicles and
traffic lights are axis-aligned 3-D boxes projected to their screen rectangles and painted far to
near. Distance haze, per-frame exposure/colour jitter and pixel noise keep frames from looking
identical; the city's palette sets sky, verge, asphalt and centre-line colours.

With ``conditions`` (``anyd_bench.conditions.DriveConditions``, one per drive) the camera is the
drive's mount and the frame is lit and weathered: ambient light and colour temperature, headlights
at dusk and at night (traffic lights glow), thicker air, rain streaks, more or fewer cars. Without
them (``conditions=None``) every frame is the benchmark's default, byte for byte.

>>> from anyd_bench.cities import load_cities
>>> from anyd_bench.scene import CityWorld, Drive
>>> table = load_cities()
>>> world = CityWorld(table["MIA"], table)
>>> drive = Drive(world, seed=0, index=0)
>>> img = Renderer(world).render(drive.area, drive.frame(), np.random.default_rng(0))
>>> img.shape, img.dtype
((96, 160, 3), dtype('uint8'))
"""

from __future__ import annotations

import math
import zlib
from functools import lru_cache

import numpy as np

from .camera import Camera
from .conditions import CAMERA_GAIN, HAZE_M, HEADLIGHTS, NOISE_SCALE, RAIN_NOISE, DriveConditions, kelvin_rgb
from .scene import DIRS, Area, CityWorld, Frame

MAX_GROUND_M = 300.0
HEADLIGHT_M = 25.0
"""Distance (m) over which the headlights' light falls to 1/e (``conditions`` only)."""
DUSK_SKY = ((70, 75, 125), (235, 150, 95))
NIGHT_SKY = ((5, 7, 18), (30, 28, 40))
OVERCAST = (172, 175, 180)
RAIN_STREAKS = 70
"""Streaks per frame at rain density 1."""


class Renderer:
    """Renders frames of one city; precomputes the per-pixel ground rays and the sky once."""

    def __init__(self, world: CityWorld, camera: Camera = Camera(), conditions=None, effects_rng=None):
        self.world, self.cam = world, camera
        self.pal = world.rules.palette
        # boxes are culled outside the horizontal field of view (|X| < depth·tan(hfov/2)); exactly 1 at 90°
        self.tan_half = 1.0 if camera.hfov == 90.0 else math.tan(math.radians(camera.hfov / 2))
        c = camera
        f, th = c.f, math.radians(c.pitch)
        self.cx, self.cy = (c.w - 1) / 2, (c.h - 1) / 2
        u, v = np.meshgrid(np.arange(c.w, dtype=np.float64), np.arange(c.h, dtype=np.float64))
        xc, yc = (u - self.cx) / f, (v - self.cy) / f
        # ray = xc·right + yc·down + forward, in the ego frame (X right, Y forward, Z up)
        dx = xc
        dy = math.cos(th) - yc * math.sin(th)
        dz = -math.sin(th) - yc * math.cos(th)
        t = np.where(dz < -1e-6, c.height / np.maximum(-dz, 1e-6), np.inf)
        self.ground = (t * np.sqrt(dx * dx + dy * dy + dz * dz)) < MAX_GROUND_M
        gx, gy = (t * dx)[self.ground], (t * dy)[self.ground]
        self.gX, self.gY = gx, gy
        self.gdist = np.hypot(gx, gy)
        self.cos_th, self.sin_th = math.cos(th), math.sin(th)
        self.gidx = np.flatnonzero(self.ground)
        # a fixed bank of sensor-noise fields: drawing 15k normals per frame would double the cost
        bank = np.random.default_rng(12345).normal(0.0, 3.0, (8, c.h, c.w, 1))
        self.noise = bank.astype(np.float32)
        if conditions is None:
            # The hidden variant's own: daylight 1.0 at 6500 K, clear 160 m air, the usual traffic,
            # this camera. With them every effect below is × 1 or + 0, so the frame is bit for bit
            # what a renderer without conditions drew (test_identity_conditions_…).
            conditions = DriveConditions("default", "day", 1.0, 6500.0, "clear", HAZE_M, 0.0, 1.0,
                                         camera.height, camera.pitch, camera.hfov)
        self._setup_conditions(conditions, effects_rng, dx, dy, dz)

    def _setup_conditions(self, cond, effects_rng, dx, dy, dz):
        """Light, air and traffic of a drive: precomputed per-pixel illumination, sky and airlight."""
        if cond.cam_hfov_deg != self.cam.hfov or cond.cam_pitch_deg != self.cam.pitch \
                or cond.cam_height_m != self.cam.height:
            raise ValueError("Renderer: the camera must be the conditions' own (conditions.camera())")
        self.haze_m = float(cond.haze_m)
        self.traffic = float(cond.traffic)
        self.haze_g = (1.0 - np.exp(-self.gdist / self.haze_m))[:, None]
        self.wb = kelvin_rgb(cond.kelvin).astype(np.float64)
        self.illum = float(cond.illum)
        self.head = HEADLIGHTS[cond.light]
        # headlight beam on the ground: a cone ahead of the car, fading with distance
        beam = np.clip(1.0 - np.abs(self.gX) / (0.5 * np.maximum(self.gY, 0.0) + 1.5), 0.0, 1.0)
        self.illum_g = (self.illum + self.head * np.exp(-self.gdist / HEADLIGHT_M) * beam)[:, None]
        top, hor = np.array(self.pal.sky_top, float), np.array(self.pal.sky_horizon, float)
        if cond.light == "dusk":
            top, hor = 0.4 * top + 0.6 * np.array(DUSK_SKY[0]), np.array(DUSK_SKY[1], float)
        elif cond.light == "night":
            top, hor = np.array(NIGHT_SKY[0], float), np.array(NIGHT_SKY[1], float)
        if cond.weather != "clear":  # overcast: the sky and the air go grey
            k = 0.7 if cond.weather == "haze" else 0.8
            grey = np.array(OVERCAST, float) * (1.0 if cond.light == "day" else (0.6 if cond.light == "dusk" else 0.15))
            top, hor = top + (grey - top) * k, hor + (grey - hor) * k
        top, hor = top * self.wb, hor * self.wb
        elev = np.clip(-dz / np.sqrt(dx * dx + dy * dy + dz * dz), -1, 1)
        a = np.clip(-elev / 0.5, 0.0, 1.0)[..., None] ** 0.7
        self.sky = (hor + (top - hor) * a).astype(np.float32)
        self.air = hor  # the airlight the haze blends toward
        self.cam_gain = CAMERA_GAIN[cond.light]
        self.noise_scale = np.float32(NOISE_SCALE[cond.light] * (RAIN_NOISE if cond.rain > 0 else 1.0))
        self.rain = float(cond.rain)
        self.effects_rng = effects_rng if effects_rng is not None else np.random.default_rng(0)
        self.slant = float(self.effects_rng.uniform(-0.35, 0.35)) if self.rain > 0 else 0.0

    def _classify(self, area: Area, wx: np.ndarray, wy: np.ndarray) -> np.ndarray:
        """Palette index per ground pixel: 0 verge, 1 sidewalk, 2 kerb, 3 road, 4 white marking, 5 centre line."""
        ar, geo, side = area.rules, area.geo, area.side
        b, lw = ar.block_m, ar.lane_w
        hw = lw + ar.shoulder_m
        so = geo.stop_offset
        dx = wx - b * np.round(wx / b)
        dy = wy - b * np.round(wy / b)
        ax, ay = np.abs(dx), np.abs(dy)
        ns, ew = ax < hw, ay < hw
        road = ns | ew
        idx = np.zeros(wx.shape, np.int8)
        near = (ax < hw + 2.8) | (ay < hw + 2.8)
        idx[near] = 1
        idx[((ax < hw + 0.3) | (ay < hw + 0.3)) & ~road] = 2
        idx[road] = 3
        ns_only, ew_only = ns & (ay > so), ew & (ax > so)
        # lane edge lines (between lane and shoulder), solid white
        idx[(ns_only & (np.abs(ax - lw) < 0.12)) | (ew_only & (np.abs(ay - lw) < 0.12))] = 4
        # stop lines across the approaching lane only: which half of the street approaches depends on the side
        idx[ns & (ax < lw) & (ay > so - 0.5) & (ay < so) & (side * dx * dy < 0)] = 4
        idx[ew & (ay < lw) & (ax > so - 0.5) & (ax < so) & (side * dx * dy > 0)] = 4
        if self.pal.centre_line == "double_yellow":
            cl_ns = ns_only & (ax > 0.06) & (ax < 0.22)
            cl_ew = ew_only & (ay > 0.06) & (ay < 0.22)
        else:
            cl_ns = ns_only & (ax < 0.1) & (np.mod(wy, 9.0) < 3.0)
            cl_ew = ew_only & (ay < 0.1) & (np.mod(wx, 9.0) < 3.0)
        idx[cl_ns | cl_ew] = 5
        return idx

    def _boxes(self, area: Area, fr: Frame):
        """Boxes near the ego: an (N, 6) array of centre x, y, half x, half y, z0, z1, (N, 3) colours
        and (N,) whether each box glows (the traffic-light lamps)."""
        ar, geo, side = area.rules, area.geo, area.side
        b, lw = ar.block_m, ar.lane_w
        hw = lw + ar.shoulder_m
        px, py = fr.pos
        hx, hy = fr.heading
        reach = 110.0
        ego_dir = int(np.argmax(DIRS @ fr.heading))
        geoms, cols, dyn, glow, dyn_glow = [], [], [], [], []
        n_queue = 1 + int(round(2 * self.traffic))  # at most 2 queued cars per approach at the usual traffic
        i0, i1 = math.floor((px - reach) / b), math.ceil((px + reach) / b)
        j0, j1 = math.floor((py - reach) / b), math.ceil((py + reach) / b)
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                cx, cy = i * b, j * b
                ry = (cx - px) * hx + (cy - py) * hy
                dist = math.hypot(cx - px, cy - py)
                if ry < -b or dist > reach + b:
                    continue
                if dist < 80.0 + b:  # parked cars further out are sub-pixel clutter
                    for axis in (0, 1):
                        g, c = _parked(area.key, i, j, axis, b, hw, lw, ar.parked_per_100m * self.traffic,
                                       geo.stop_offset, self.pal.cars)
                        if len(g):
                            geoms.append(g)
                            cols.append(c)
                            glow.append(np.zeros(len(g), bool))
                if ry < -hw - 2 or dist > reach:
                    continue
                g, c = _poles(i, j, b, hw, side)
                geoms.append(g)
                cols.append(c)
                glow.append(np.zeros(len(g), bool))
                for a in range(4):
                    h = DIRS[a]
                    r = np.array([h[1], -h[0]])
                    node = np.array([cx, cy])
                    state = area.light(i, j, a, fr.t)
                    if a == ego_dir:
                        # lamps are oversized on purpose: at 96x160 a real 30 cm lamp is sub-pixel at 30 m
                        lamp = node + side * (hw + 0.8) * r + (hw + 0.2) * h
                        z = {"red": (4.0, 4.6), "yellow": (3.3, 3.9), "green": (2.6, 3.2)}[state]
                        col = {"red": (255, 40, 30), "yellow": (255, 200, 40), "green": (60, 255, 110)}[state]
                        dyn.append((lamp[0], lamp[1], 0.45, 0.45, z[0], z[1], col))
                        dyn_glow.append(True)
                    elif state != "green" and dist < 80.0:
                        # cross and oncoming traffic queues at its red (never in the ego's own lane)
                        n = zlib.crc32(f"q{area.key}:{i}:{j}:{a}:{int(fr.t // ar.light_cycle_s)}".encode()) % n_queue
                        for q in range(n):
                            car = node + side * (lw / 2) * r - (geo.stop_offset + 3.0 + 6.5 * q) * h
                            col = self.pal.cars[(i * 7 + j * 3 + a + q) % len(self.pal.cars)]
                            dyn.extend(_car(car[0], car[1], a % 2 == 1, col))
                            dyn_glow.extend((False, False, False))
        if dyn:
            geoms.append(np.array([d[:6] for d in dyn], float))
            cols.append(np.array([d[6] for d in dyn], float))
            glow.append(np.array(dyn_glow, bool))
        if not geoms:
            return np.zeros((0, 6)), np.zeros((0, 3)), np.zeros(0, bool)
        return np.concatenate(geoms), np.concatenate(cols), np.concatenate(glow)

    def render(self, area: Area, fr: Frame, rng: np.random.Generator) -> np.ndarray:
        """The frame's RGB image, uint8 [H, W, 3], under the drive's conditions: lit surfaces, glowing
        lamps, the drive's air, rain; then a mild per-frame exposure, colour cast and sensor noise
        (drawn from ``rng``), scaled by the camera gain."""
        cam, pal = self.cam, self.pal
        px, py = fr.pos
        hx, hy = fr.heading
        wx = px + self.gX * hy + self.gY * hx
        wy = py - self.gX * hx + self.gY * hy
        idx = self._classify(area, wx, wy)
        colours = np.array([pal.ground, pal.sidewalk, pal.kerb, pal.road, pal.marking, pal.centre], float) * self.wb
        ground = colours[idx] * self.illum_g
        ground += (self.air - ground) * self.haze_g
        img = self.sky.copy()
        img.reshape(-1, 3)[self.gidx] = ground
        boxes, box_cols, glow = self._boxes(area, fr)
        if len(boxes):
            self._paint(img, boxes, box_cols, px, py, hx, hy, self.air, glow)
        if self.rain > 0:
            self._rain(img)
        gain = np.float32(rng.uniform(0.9, 1.1) * self.cam_gain)
        cast = rng.normal(0.0, 4.0, 3).astype(np.float32)
        k = int(rng.integers(len(self.noise)))
        noise = np.roll(self.noise[k], int(rng.integers(cam.w)), axis=1)
        img *= gain
        img += cast
        img += noise * (self.noise_scale * np.float32(self.cam_gain))
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8)

    def _rain(self, img):
        """Rain: short bright streaks at the drive's slant, fresh every frame, and a slightly soft image."""
        cam, r = self.cam, self.effects_rng
        n = int(round(RAIN_STREAKS * self.rain))
        x0 = r.uniform(0, cam.w, n)
        y0 = r.uniform(-8, cam.h, n)
        length = r.uniform(4.0, 12.0, n)
        level = r.uniform(18.0, 45.0, n).astype(np.float32)
        t = np.linspace(0.0, 1.0, 12)
        ys = y0[:, None] + length[:, None] * t
        xs = x0[:, None] + self.slant * length[:, None] * t
        ok = (ys >= 0) & (ys < cam.h) & (xs >= 0) & (xs < cam.w)
        yi, xi = ys[ok].astype(int), xs[ok].astype(int)
        add = np.zeros((cam.h, cam.w), np.float32)
        np.maximum.at(add, (yi, xi), np.broadcast_to(level[:, None], ok.shape)[ok])
        soft = np.float32(0.25 * self.rain)
        blur = 0.25 * (np.roll(img, 1, 0) + np.roll(img, -1, 0) + np.roll(img, 1, 1) + np.roll(img, -1, 1))
        img *= 1.0 - soft
        img += soft * blur
        img += add[..., None]

    def _paint(self, img, a, col, px, py, hx, hy, haze, glow):
        cam = self.cam
        sx = np.array([-1, 1, -1, 1, -1, 1, -1, 1], float)
        sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], float)
        top = np.array([0, 0, 0, 0, 1, 1, 1, 1], bool)
        X0 = a[:, :1] + sx * a[:, 2:3] - px
        Y0 = a[:, 1:2] + sy * a[:, 3:4] - py
        Z = np.where(top, a[:, 5:6], a[:, 4:5]) - cam.height
        X = X0 * hy - Y0 * hx
        Y = X0 * hx + Y0 * hy
        depth = Y * self.cos_th - Z * self.sin_th
        down = -Y * self.sin_th - Z * self.cos_th
        f = cam.f
        # in front of the camera and inside the horizontal field of view
        ok = (depth.min(axis=1) > 0.3) & ((np.abs(X) - depth * self.tan_half).min(axis=1) < 0)
        if not ok.any():
            return
        depth, down, X, col = depth[ok], down[ok], X[ok], col[ok]
        u = self.cx + f * X / depth
        v = self.cy + f * down / depth
        u0 = np.clip(np.floor(u.min(1) + 0.5), 0, cam.w).astype(int)
        u1 = np.clip(np.ceil(u.max(1) + 0.5), 0, cam.w).astype(int)
        v0 = np.clip(np.floor(v.min(1) + 0.5), 0, cam.h).astype(int)
        v1 = np.clip(np.ceil(v.max(1) + 0.5), 0, cam.h).astype(int)
        d = depth.mean(1)
        # lit by the ambient light and the headlights' beam; the lamps glow on their own
        beam = np.clip(1.0 - np.abs(X).min(1) / (0.5 * d + 1.5), 0.0, 1.0)
        lit = (self.illum + self.head * np.exp(-d / HEADLIGHT_M) * beam)[:, None] * self.wb
        col = np.where(glow[ok][:, None], col, col * lit)
        fog = (1.0 - np.exp(-d / self.haze_m))[:, None]
        col = col + (haze - col) * fog
        for k in np.argsort(-d, kind="stable"):
            if u1[k] > u0[k] and v1[k] > v0[k]:
                img[v0[k]:v1[k], u0[k]:u1[k]] = col[k]


def _car(x, y, along_x: bool, colour) -> list:
    """A car as three boxes (tyres/shadow, body, cabin), 4.4 × 1.8 × 1.45 m."""
    lx, ly = (2.2, 0.9) if along_x else (0.9, 2.2)
    cab = tuple(int(0.45 * c + 30) for c in colour)
    return [
        (x, y, lx * 0.95, ly * 0.95, 0.0, 0.35, (25, 25, 25)),
        (x, y, lx, ly, 0.3, 0.9, tuple(colour)),
        (x, y, lx * 0.6, ly * 0.85, 0.9, 1.45, cab),
    ]


@lru_cache(maxsize=4096)
def _poles(i, j, b, hw, side):
    """The four light poles and housings of node (i, j), one at the far kerb-side corner of each approach."""
    g, c = [], []
    for a in range(4):
        h = DIRS[a]
        r = np.array([h[1], -h[0]])
        pole = np.array([i * b, j * b]) + side * (hw + 0.8) * r + (hw + 0.8) * h
        g += [(pole[0], pole[1], 0.1, 0.1, 0.0, 2.5), (pole[0], pole[1], 0.55, 0.55, 2.5, 4.7)]
        c += [(90, 90, 95), (35, 35, 38)]
    return np.array(g, float), np.array(c, float)


@lru_cache(maxsize=4096)
def _parked(key, i, j, axis, b, hw, lw, per_100m, stop_offset, cars):
    """Parked cars along both kerbs of the street from node (i, j) north (axis 0) or east (axis 1)."""
    if per_100m <= 0:
        return np.zeros((0, 6)), np.zeros((0, 3))
    rng = np.random.default_rng([key, i & 0xFFFFFFFF, j & 0xFFFFFFFF, axis])
    lo, hi = stop_offset + 4.0, b - stop_offset - 4.0
    out = []
    for kerb in (-1, 1):
        n = int(rng.poisson(per_100m * (hi - lo) / 100.0))
        for t in np.sort(rng.uniform(lo, hi, n)):
            off = kerb * (lw + (hw - lw) / 2)
            col = cars[int(rng.integers(len(cars)))]
            if axis == 0:
                out.extend(_car(i * b + off, j * b + t, False, col))
            else:
                out.extend(_car(i * b + t, j * b + off, True, col))
    if not out:
        return np.zeros((0, 6)), np.zeros((0, 3))
    return np.array([o[:6] for o in out], float), np.array([o[6] for o in out], float)
