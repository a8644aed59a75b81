"""Reader of the region map ``regions.json`` (schema ``anyd.regions/1``, see ``regions/src/map.rs``).

The model's ``region`` input is an index into the map's ``vocabulary``; this module turns a frame's
city and GPS position into that index exactly as ``anyd regions lookup`` does: nearest centroid in
the city's local projection, descending into refinements (regions with a ``parent``). The
vocabulary also holds each city's *city-level id* (its code, the parent of its neighbourhoods),
the region of a frame whose city is known but not its position; maps from before anyd 0.2 lack
it, and then such a frame gets the region nearest the city's origin (``city_region``).

>>> import json, tempfile, os
>>> m = {"schema": "anyd.regions/1", "content_hash": "sha256:00", "vocabulary": ["AAA-0", "AAA-1"],
...      "cities": [{"code": "AAA", "origin": {"lat": 0.0, "lon": 0.0},
...                  "extent": {"west": -1, "south": -1, "east": 1, "north": 1},
...                  "regions": [{"id": "AAA-0", "centroid": {"lat": 0.0, "lon": -0.1}},
...                              {"id": "AAA-1", "centroid": {"lat": 0.0, "lon": 0.1}}]}]}
>>> path = os.path.join(tempfile.mkdtemp(), "regions.json")
>>> _ = open(path, "w").write(json.dumps(m))
>>> rm = RegionMap.load(path)
>>> rm.region_of("AAA", 0.0, 0.05), rm.lookup(0.0, -0.3), rm.city_region("AAA"), rm.city_level("AAA")
(1, 0, 0, None)
>>> m["vocabulary"].append("AAA")
>>> rm = RegionMap(m)
>>> rm.region_of("AAA", None, None), rm.city_level("AAA"), rm.city_levels()
(2, 2, {'AAA': 2})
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
        # city-level ids (the city codes), optional
        region_ids += [code for code in self.cities if code in self.index]
        if sorted(region_ids) != sorted(self.vocabulary):
            missing = sorted(set(region_ids) - set(self.vocabulary))
            extra = sorted(set(self.vocabulary) - set(region_ids))
            raise RegionMapError(
                f"{source}: region vocabulary does not match the map's regions "
                f"(regions not in vocabulary: {missing}; vocabulary ids that are neither a region, nor retired, nor a city code: {extra})"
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

    def city_level(self, city_code: str) -> int | None:
        """Vocabulary index of the city's city-level id (its code); ``None`` in maps without them."""
        self.city(city_code)
        return self.index.get(city_code)

    def city_levels(self) -> dict[str, int]:
        """City code → vocabulary index of its city-level id, for the cities that have one."""
        return {code: self.index[code] for code in self.cities if code in self.index}

    def city_region(self, city_code: str) -> int:
        """The region used when only the city is known: the city-level id, or in a map without
        city-level ids (before anyd 0.2) the region nearest the city's origin."""
        level = self.city_level(city_code)
        if level is not None:
            return level
        city = self.city(city_code)
        return self._descend(city, city.origin_lat, city.origin_lon)

    def lookup(self, lat: float, lon: float) -> int | None:
        """Region of a point given only its position: ``None`` outside every city's extent.
        Where extents overlap (PAO's holds MTV's centre), the city with the nearest origin wins."""
        if not (math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
            return None
        best: tuple[float, City] | None = None
        for city in self.cities.values():
            if city.contains(lat, lon):
                x, y = city.project(lat, lon)
                if best is None or x * x + y * y < best[0]:
                    best = (x * x + y * y, city)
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
    levels = []
    for c in base.cities.values():
        rid = f"{c.code}-0"
        vocab.append(rid)
        cities.append({
            "code": c.code, "origin": {"lat": c.origin_lat, "lon": c.origin_lon},
            "extent": {"west": c.west, "south": c.south, "east": c.east, "north": c.north},
            "k": 1, "regions": [{"id": rid, "centroid": {"lat": c.origin_lat, "lon": c.origin_lon}, "points": 0}],
        })
        levels.append(c.code)
    vocab += levels  # city-level ids last, as `anyd regions build` writes them
    body = {"schema": SCHEMA, "generator": "anyd_train.regions.city_level_map", "cities": cities, "vocabulary": vocab}
    import hashlib

    body["content_hash"] = "sha256:" + hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    return body


def read_gpx_points(path: str | Path) -> list[tuple[float, float]]:
    """(lat, lon) of every ``<trkpt>`` of a GPX file."""
    import xml.etree.ElementTree as ET

    pts = []
    for el in ET.parse(path).iter():
        if el.tag.endswith("trkpt"):
            pts.append((float(el.get("lat")), float(el.get("lon"))))
    return pts


def kmeans_map(traces_dir: str | Path, cities_toml: str | Path, k: int, seed: int = 0) -> dict:
    """A K-means region map (schema ``anyd.regions/1``) over ``<traces_dir>/<CITY>/*.gpx``, cities
    in the order of ``cities_toml``: the stand-in for ``anyd regions build`` when the Rust CLI is
    not available. Clusters positions in the city's projection, as the conventions define it; ids
    ``<CITY>-<i>`` with clusters ordered west to east so the numbering does not depend on K-means'
    initialisation. Its ``content_hash`` is not the Rust canonical hash."""
    import hashlib
    import tomllib

    import numpy as np
    from sklearn.cluster import KMeans

    table = tomllib.loads(Path(cities_toml).read_text())["city"]
    cities, vocab = [], []
    for c in table:
        files = sorted((Path(traces_dir) / c["code"]).glob("*.gpx"))
        pts = [p for f in files for p in read_gpx_points(f)]
        e = c["extent"]
        pts = [p for p in pts if e["south"] <= p[0] <= e["north"] and e["west"] <= p[1] <= e["east"]]
        if not pts:
            continue
        city = City(c["code"], c["center"]["lat"], c["center"]["lon"], e["west"], e["south"], e["east"], e["north"], ())
        xy = np.array([city.project(lat, lon) for lat, lon in pts])
        kk = min(k, len(xy))
        km = KMeans(kk, n_init=10, random_state=seed).fit(xy)
        order = np.argsort(km.cluster_centers_[:, 0])
        regions = []
        for i, j in enumerate(order):
            x, y = km.cluster_centers_[j]
            lat = city.origin_lat + math.degrees(y / EARTH_RADIUS_M)
            lon = city.origin_lon + math.degrees(x / (EARTH_RADIUS_M * math.cos(math.radians(city.origin_lat))))
            rid = f"{c['code']}-{i}"
            vocab.append(rid)
            regions.append({"id": rid, "centroid": {"lat": round(lat, 7), "lon": round(lon, 7)}, "points": int((km.labels_ == j).sum())})
        cities.append({"code": c["code"], "name": c.get("name", c["code"]), "extent": e, "origin": c["center"], "k": kk,
                       "regions": regions})
    vocab += [c["code"] for c in cities]  # city-level ids last, as `anyd regions build` writes them
    body = {"schema": SCHEMA, "generator": "anyd_train.regions.kmeans_map", "config": {"seed": seed, "k": k},
            "cities": cities, "vocabulary": vocab}
    body["content_hash"] = "sha256:" + hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    return body


def main(argv=None) -> int:
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m anyd_train.regions", description="Region maps for training when `anyd regions build` is unavailable.")
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="K-means map over GPX traces")
    b.add_argument("--traces", default="data/traces")
    b.add_argument("--cities", default="data/cities.toml")
    b.add_argument("--k", type=int, default=3)
    b.add_argument("--out", required=True)
    c = sub.add_parser("city-level", help="one region per city of an existing map")
    c.add_argument("--from", dest="base", required=True)
    c.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        body = kmeans_map(args.traces, args.cities, args.k) if args.cmd == "build" else city_level_map(RegionMap.load(args.base))
    except (RegionMapError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(body, indent=2) + "\n")
    print(f"wrote {args.out}: {len(body['cities'])} cities, {len(body['vocabulary'])} regions", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
