"""Reader of the region map ``regions.json`` (schema ``anyd.regions/1``, see ``regions/src/map.rs``).

The model's ``region`` input is an index into the map's ``vocabulary``; this module turns a frame's
city and GPS position into that index exactly as ``anyd regions lookup`` does: nearest centroid in
the city's local projection, descending into refinements (regions with a ``parent``).

>>> import json, tempfile, os
>>> m = {"schema": "anyd.regions/1", "content_hash": "sha256:00", "vocabulary": ["AAA-0", "AAA-1"],
...      "cities": [{"code": "AAA", "origin": {"lat": 0.0, "lon": 0.0},
...                  "extent": {"west": -1, "south": -1, "east": 1, "north": 1},
...                  "regions": [{"id": "AAA-0", "centroid": {"lat": 0.0, "lon": -0.1}},
...                              {"id": "AAA-1", "centroid": {"lat": 0.0, "lon": 0.1}}]}]}
>>> path = os.path.join(tempfile.mkdtemp(), "regions.json")
>>> _ = open(path, "w").write(json.dumps(m))
>>> rm = RegionMap.load(path)
>>> rm.region_of("AAA", 0.0, 0.05), rm.lookup(0.0, -0.3), rm.city_region("AAA")
(1, 0, 0)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

SCHEMA = "anyd.regions/1"
EARTH_RADIUS_M = 6_371_008.8


class RegionMapError(ValueError):
    """The region map is unreadable or inconsistent, or a query names something it does not have."""


@dataclass(frozen=True)
class Region:
    id: str
    parent: str | None
    lat: float
    lon: float


@dataclass(frozen=True)
class City:
    code: str
    origin_lat: float
    origin_lon: float
    west: float
    south: float
    east: float
    north: float
    regions: tuple[Region, ...]

    def project(self, lat: float, lon: float) -> tuple[float, float]:
        """Local metric projection (metres east, north of the origin), as in the conventions."""
        x = EARTH_RADIUS_M * math.radians(lon - self.origin_lon) * math.cos(math.radians(self.origin_lat))
        y = EARTH_RADIUS_M * math.radians(lat - self.origin_lat)
        return x, y

    def contains(self, lat: float, lon: float) -> bool:
        return self.south <= lat <= self.north and self.west <= lon <= self.east


class RegionMap:
    """A loaded, validated region map. ``vocabulary[i]`` is the region id of model input ``i``."""

    def __init__(self, raw: dict, source: str = "<memory>"):
        self.source = source
        if not isinstance(raw, dict):
            raise RegionMapError(f"{source}: not a JSON object")
        if raw.get("schema") != SCHEMA:
            raise RegionMapError(f"{source}: schema is {raw.get('schema')!r}, expected {SCHEMA!r}")
        try:
            self.vocabulary: list[str] = list(raw["vocabulary"])
            self.content_hash: str = str(raw["content_hash"])
            self.cities: dict[str, City] = {}
            for c in raw["cities"]:
                regions = tuple(
                    Region(r["id"], r.get("parent"), float(r["centroid"]["lat"]), float(r["centroid"]["lon"]))
                    for r in c["regions"]
                )
                e = c["extent"]
                self.cities[c["code"]] = City(
                    c["code"], float(c["origin"]["lat"]), float(c["origin"]["lon"]),
                    float(e["west"]), float(e["south"]), float(e["east"]), float(e["north"]), regions,
                )
        except (KeyError, TypeError) as err:
            raise RegionMapError(f"{source}: missing or malformed field {err}") from None
        self.index = {rid: i for i, rid in enumerate(self.vocabulary)}
        if len(self.index) != len(self.vocabulary):
            raise RegionMapError(f"{source}: vocabulary has duplicate ids")
        # Retired ids (a city's K shrank) keep their vocabulary slot but can never be looked up.
        region_ids = [r.id for c in self.cities.values() for r in c.regions]
        region_ids += [rid for c in raw["cities"] for rid in c.get("retired", [])]
        if sorted(region_ids) != sorted(self.vocabulary):
            missing = sorted(set(region_ids) - set(self.vocabulary))
            extra = sorted(set(self.vocabulary) - set(region_ids))
            raise RegionMapError(
                f"{source}: region vocabulary does not match the map's regions "
                f"(regions not in vocabulary: {missing}; vocabulary ids that are neither a region nor retired: {extra})"
            )
        for c in self.cities.values():
            if not any(r.parent is None for r in c.regions):
                raise RegionMapError(f"{source}: city {c.code} has no top-level region")

    @classmethod
    def load(cls, path: str | Path) -> "RegionMap":
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise RegionMapError(f"region map {path} does not exist") from None
        except json.JSONDecodeError as err:
            raise RegionMapError(f"region map {path} is not valid JSON: {err}") from None
        return cls(raw, str(path))

    def __len__(self) -> int:
        return len(self.vocabulary)

    def city(self, code: str) -> City:
        try:
            return self.cities[code]
        except KeyError:
            raise RegionMapError(
                f"city {code!r} is not in region map {self.source} (cities: {', '.join(sorted(self.cities))})"
            ) from None

    def _nearest(self, city: City, candidates: list[Region], lat: float, lon: float) -> Region:
        x, y = city.project(lat, lon)

        def d2(r: Region) -> float:
            rx, ry = city.project(r.lat, r.lon)
            return (rx - x) ** 2 + (ry - y) ** 2

        # min() keeps the first of equals: ties go to the earlier region, as the Rust lookup does.
        return min(candidates, key=d2)

    def region_of(self, city_code: str, lat: float | None, lon: float | None) -> int:
        """Vocabulary index of the region of a point known to be in ``city_code``; the city's
        default region (``city_region``) when the position is unknown or not finite."""
        city = self.city(city_code)
        if lat is None or lon is None or not (math.isfinite(lat) and math.isfinite(lon)):
            return self.city_region(city_code)
        return self._descend(city, lat, lon)

    def _descend(self, city: City, lat: float, lon: float) -> int:
        level = [r for r in city.regions if r.parent is None]
        chosen = self._nearest(city, level, lat, lon)
        while True:
            children = [r for r in city.regions if r.parent == chosen.id]
            if not children:
                return self.index[chosen.id]
            chosen = self._nearest(city, children, lat, lon)

    def city_region(self, city_code: str) -> int:
        """The region used when only the city is known: nearest the city's origin."""
        city = self.city(city_code)
        return self._descend(city, city.origin_lat, city.origin_lon)

    def lookup(self, lat: float, lon: float) -> int | None:
        """Region of a point given only its position: ``None`` outside every city's extent.
        Where extents overlap, the city with the nearest top-level centroid wins."""
        if not (math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
            return None
        best: tuple[float, City] | None = None
        for city in self.cities.values():
            if not city.contains(lat, lon):
                continue
            x, y = city.project(lat, lon)
            top = [r for r in city.regions if r.parent is None]
            d = min((city.project(r.lat, r.lon)[0] - x) ** 2 + (city.project(r.lat, r.lon)[1] - y) ** 2 for r in top)
            if best is None or d < best[0]:
                best = (d, city)
        return None if best is None else self._descend(best[1], lat, lon)

    def check_vocabulary(self, vocabulary: list[str], what: str) -> None:
        """Refuse a model/checkpoint whose region vocabulary is not this map's, naming the difference."""
        if list(vocabulary) != self.vocabulary:
            first = next(
                (i for i, (a, b) in enumerate(zip(vocabulary, self.vocabulary)) if a != b),
                min(len(vocabulary), len(self.vocabulary)),
            )
            raise RegionMapError(
                f"{what}: region vocabulary ({len(vocabulary)} ids) does not match region map {self.source} "
                f"({len(self.vocabulary)} ids); first difference at index {first}: "
                f"{vocabulary[first] if first < len(vocabulary) else '<end>'!r} vs "
                f"{self.vocabulary[first] if first < len(self.vocabulary) else '<end>'!r}"
            )


def city_level_map(base: RegionMap) -> dict:
    """A K=1 map (one region ``<CITY>-0`` per city) derived from ``base``, in the same schema: the
    city-level baseline when ``anyd regions build --k 1`` is not available. Only the city matters for
    a one-region city, so the centroid is the city's origin."""
    cities, vocab = [], []
    for c in base.cities.values():
        rid = f"{c.code}-0"
        vocab.append(rid)
        cities.append({
            "code": c.code, "origin": {"lat": c.origin_lat, "lon": c.origin_lon},
            "extent": {"west": c.west, "south": c.south, "east": c.east, "north": c.north},
            "k": 1, "regions": [{"id": rid, "centroid": {"lat": c.origin_lat, "lon": c.origin_lon}, "points": 0}],
        })
    body = {"schema": SCHEMA, "generator": "anyd_train.regions.city_level_map", "cities": cities, "vocabulary": vocab}
    import hashlib

    body["content_hash"] = "sha256:" + hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    return body
