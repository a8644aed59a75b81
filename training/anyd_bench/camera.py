"""The benchmark's front camera: a pinhole model and its mount, the one shape that the renderer
draws through, the generator and the pool record (``dataset.json``, ``pool.json``) and a drive's
conditions set (``anyd_bench.conditions.DriveConditions.camera``). It depends on nothing else in
the package, so ``conditions`` and ``render`` both read it and ``render`` reads ``conditions``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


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
