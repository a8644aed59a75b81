"""A vectorised numpy rasteriser: the front camera's view of a city area's street grid.

A pinhole camera (``Camera``) looks along the ego heading, a little down. Every pixel below the
horizon is intersected with the ground plane once (the rays are fixed in the ego frame), so a
frame costs one rigid transform of those ground points into the world and a few comparisons to
classify them: road, lane edge, centre line, stop lines, kerb, sidewalk, verge. Vehicles and
traffic lights are axis-aligned 3-D boxes projected to their screen rectangles and painted far to
near. Distance haze, per-frame exposure/colour jitter and pixel noise keep frames from looking
identical; the city's palette sets sky, verge, asphalt and centre-line colours.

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
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .scene import DIRS, Area, CityWorld, Frame

HAZE_M = 160.0
"""Distance (m) at which the haze covers 1 − 1/e of a surface's colour."""
MAX_GROUND_M = 300.0


@dataclass(frozen=True)
class Camera:
    """Pinhole front camera: ``height`` m above the ground, ``pitch`` degrees down, ``hfov`` degrees."""

    h: int = 96
    w: int = 160
    hfov: float = 90.0
    pitch: float = 4.0
    height: float = 1.4

    @property
    def f(self) -> float:
        return (self.w / 2) / math.tan(math.radians(self.hfov / 2))

    def as_dict(self) -> dict:
        return {"height_px": self.h, "width_px": self.w, "hfov_deg": self.hfov, "pitch_down_deg": self.pitch,
                "mount_height_m": self.height, "focal_px": self.f}


class Renderer:
    """Renders frames of one city; precomputes the per-pixel ground rays and the sky once."""

    def __init__(self, world: CityWorld, camera: Camera = Camera()):
        self.world, self.cam = world, camera
        self.pal = world.rules.palette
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
        self.haze_g = (1.0 - np.exp(-self.gdist / HAZE_M))[:, None]
        self.cos_th, self.sin_th = math.cos(th), math.sin(th)
        # sky: gradient over elevation, horizon haze below it (ground past MAX_GROUND_M too)
        elev = np.clip(-dz / np.sqrt(dx * dx + dy * dy + dz * dz), -1, 1)
        a = np.clip(-elev / 0.5, 0.0, 1.0)[..., None] ** 0.7
        top, hor = np.array(self.pal.sky_top, float), np.array(self.pal.sky_horizon, float)
        self.sky = (hor + (top - hor) * a).astype(np.float32)
        self.gidx = np.flatnonzero(self.ground)
        # a fixed bank of sensor-noise fields: drawing 15k normals per frame would double the cost
        bank = np.random.default_rng(12345).normal(0.0, 3.0, (8, c.h, c.w, 1))
        self.noise = bank.astype(np.float32)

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
        """Boxes near the ego: an (N, 6) array of centre x, y, half x, half y, z0, z1 and (N, 3) colours."""
        ar, geo, side = area.rules, area.geo, area.side
        b, lw = ar.block_m, ar.lane_w
        hw = lw + ar.shoulder_m
        px, py = fr.pos
        hx, hy = fr.heading
        reach = 110.0
        ego_dir = int(np.argmax(DIRS @ fr.heading))
        geoms, cols, dyn = [], [], []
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
                        g, c = _parked(area.key, i, j, axis, b, hw, lw, ar.parked_per_100m, geo.stop_offset,
                                       self.pal.cars)
                        if len(g):
                            geoms.append(g)
                            cols.append(c)
                if ry < -hw - 2 or dist > reach:
                    continue
                g, c = _poles(i, j, b, hw, side)
                geoms.append(g)
                cols.append(c)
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
                    elif state != "green" and dist < 80.0:
                        # cross and oncoming traffic queues at its red (never in the ego's own lane)
                        n = zlib.crc32(f"q{area.key}:{i}:{j}:{a}:{int(fr.t // ar.light_cycle_s)}".encode()) % 3
                        for q in range(n):
                            car = node + side * (lw / 2) * r - (geo.stop_offset + 3.0 + 6.5 * q) * h
                            col = self.pal.cars[(i * 7 + j * 3 + a + q) % len(self.pal.cars)]
                            dyn.extend(_car(car[0], car[1], a % 2 == 1, col))
        if dyn:
            geoms.append(np.array([d[:6] for d in dyn], float))
            cols.append(np.array([d[6] for d in dyn], float))
        if not geoms:
            return np.zeros((0, 6)), np.zeros((0, 3))
        return np.concatenate(geoms), np.concatenate(cols)

    def render(self, area: Area, fr: Frame, rng: np.random.Generator) -> np.ndarray:
        """The frame's RGB image, uint8 [H, W, 3]."""
        cam, pal = self.cam, self.pal
        px, py = fr.pos
        hx, hy = fr.heading
        # ground points: ego (X right, Y forward) → world; right = (hy, -hx)
        wx = px + self.gX * hy + self.gY * hx
        wy = py - self.gX * hx + self.gY * hy
        idx = self._classify(area, wx, wy)
        colours = np.array([pal.ground, pal.sidewalk, pal.kerb, pal.road, pal.marking, pal.centre], float)
        haze = np.array(pal.sky_horizon, float)
        ground = colours[idx]
        ground += (haze - ground) * self.haze_g
        img = self.sky.copy()
        img.reshape(-1, 3)[self.gidx] = ground
        boxes, box_cols = self._boxes(area, fr)
        if len(boxes):
            self._paint(img, boxes, box_cols, px, py, hx, hy, haze)
        # exposure, colour cast and sensor noise: mild, per frame
        gain = np.float32(rng.uniform(0.9, 1.1))
        cast = rng.normal(0.0, 4.0, 3).astype(np.float32)
        k = int(rng.integers(len(self.noise)))
        noise = np.roll(self.noise[k], int(rng.integers(cam.w)), axis=1)
        img *= gain
        img += cast
        img += noise
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8)

    def _paint(self, img, a, col, px, py, hx, hy, haze):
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
        ok = (depth.min(axis=1) > 0.3) & ((np.abs(X) - depth).min(axis=1) < 0)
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
        fog = (1.0 - np.exp(-d / HAZE_M))[:, None]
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
