"""The city table (``data/cities.toml``) and the local metric projection the region map uses.

>>> table = load_cities()
>>> pit = select(table, ["PIT"])[0]
>>> x, y = pit.to_xy(pit.lat0 + 0.01, pit.lon0)
>>> round(x, 3), round(y)
(0.0, 1112)
>>> lat, lon = pit.to_latlon(x, y)
>>> round(lat - pit.lat0, 9)
0.01
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

EARTH_RADIUS_M = 6_371_008.8
"""Mean Earth radius (IUGG), the R of the conventions' projection."""

PAPER_CITIES = ("PIT", "WDC", "MIA", "ATX", "PAO", "DTW", "BOS", "SGP", "PHX", "SFO", "MTV")
"""The 11 cities of "Learning to Drive Anywhere": the generator's default city list."""


class CityTableError(ValueError):
    """The city table is missing or malformed, or a requested city is not in it."""


@dataclass(frozen=True)
class City:
    """One row of ``cities.toml``; ``(lat0, lon0)`` is its centre, the origin of its projection."""

    code: str
    name: str
    country: str
    driving_side: str
    lat0: float
    lon0: float
    west: float
    south: float
    east: float
    north: float

    def to_xy(self, lat: float, lon: float) -> tuple[float, float]:
        """Metres east and north of the centre: x = R·Δlon·cos(lat0), y = R·Δlat (radians)."""
        x = EARTH_RADIUS_M * math.radians(lon - self.lon0) * math.cos(math.radians(self.lat0))
        y = EARTH_RADIUS_M * math.radians(lat - self.lat0)
        return x, y

    def to_latlon(self, x, y):
        """Inverse of :meth:`to_xy`; works on floats and on numpy arrays."""
        lat = self.lat0 + (y / EARTH_RADIUS_M) * (180.0 / math.pi)
        lon = self.lon0 + (x / (EARTH_RADIUS_M * math.cos(math.radians(self.lat0)))) * (180.0 / math.pi)
        return lat, lon

    def contains(self, lat: float, lon: float) -> bool:
        return self.south <= lat <= self.north and self.west <= lon <= self.east


def default_cities_path() -> Path:
    """``$ANYD_DATA/cities.toml`` when ``ANYD_DATA`` is set, else the checkout's ``data/cities.toml``."""
    data = os.environ.get("ANYD_DATA")
    base = Path(data) if data else Path(__file__).resolve().parents[2] / "data"
    return base / "cities.toml"


def load_cities(path: str | Path | None = None) -> dict[str, City]:
    """Read the ``[[city]]`` table, in file order, refusing rows that lack a field or are inconsistent."""
    path = Path(path) if path is not None else default_cities_path()
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CityTableError(f"city table {path} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise CityTableError(f"city table {path} is not valid TOML: {err}") from None
    rows = doc.get("city")
    if not isinstance(rows, list) or not rows:
        raise CityTableError(f"city table {path} has no [[city]] entries")
    out: dict[str, City] = {}
    for n, row in enumerate(rows, 1):
        where = f"{path}: [[city]] #{n}"
        try:
            c, e = row["center"], row["extent"]
            city = City(
                code=str(row["code"]), name=str(row["name"]), country=str(row.get("country", "")),
                driving_side=str(row["driving_side"]), lat0=float(c["lat"]), lon0=float(c["lon"]),
                west=float(e["west"]), south=float(e["south"]), east=float(e["east"]), north=float(e["north"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise CityTableError(f"{where}: missing or malformed field {err}") from None
        if city.driving_side not in ("left", "right"):
            raise CityTableError(f"{where} ({city.code}): driving_side must be \"left\" or \"right\", got {city.driving_side!r}")
        if not (city.west < city.east and city.south < city.north and city.contains(city.lat0, city.lon0)):
            raise CityTableError(f"{where} ({city.code}): extent must be non-empty and contain the centre")
        if city.code in out:
            raise CityTableError(f"{where}: duplicate city code {city.code!r}")
        out[city.code] = city
    return out


def select(table: dict[str, City], codes) -> list[City]:
    """The cities named by ``codes`` in the given order; an unknown or repeated code is an error."""
    out, seen = [], set()
    for code in codes:
        code = code.strip().upper()
        if code not in table:
            raise CityTableError(f"unknown city {code!r}: not in the city table (known: {', '.join(table)})")
        if code in seen:
            raise CityTableError(f"city {code!r} is listed twice")
        seen.add(code)
        out.append(table[code])
    if not out:
        raise CityTableError("no cities given")
    return out


def owner(table: dict[str, City], lat: float, lon: float) -> str | None:
    """The city a lookup would give a point: nearest origin among the cities whose extent holds it
    (extents overlap, e.g. PAO holds MTV's centre)."""
    best, best_d = None, math.inf
    for city in table.values():
        if city.contains(lat, lon):
            x, y = city.to_xy(lat, lon)
            d = math.hypot(x, y)
            if d < best_d:
                best, best_d = city.code, d
    return best
