"""The trainer's view of the region map ``regions.json`` (schema ``anyd.regions/1``): a thin adapter
over the Python package ``anyd`` (``python/``, built from the Rust crate anyd-regions), which reads,
checks and looks up the map exactly as ``anyd regions lookup``, ``anyd pseudolabel`` and ``anyd
serve`` do. Nothing here computes a region: there is one implementation, in Rust.

The model's ``region`` input is an index into the map's ``vocabulary``; ``region_of`` turns a frame's
city and GPS position into it (nearest centroid in the city's projection, descending into
refinements). The vocabulary also holds each city's *city-level id* (its code, the parent of its
neighbourhoods), the region of a frame whose city is known but not its position; maps from before
anyd 0.2 lack it, and then such a frame gets the region nearest the city's origin (``city_region``).

>>> import os, tempfile
>>> from anyd_train import synthetic
>>> path = os.path.join(tempfile.mkdtemp(), "regions.json")
>>> _ = synthetic.write_region_map(path)
>>> rm = RegionMap.load(path)
>>> rm.region_of("AAA", 10.0, 20.01), rm.lookup(10.0, 19.99), rm.city_region("AAA"), rm.city_level("AAA")
(1, 0, 4, 4)
>>> rm.region_of("AAA", None, None), rm.city_levels()
(4, {'AAA': 4, 'BBB': 5})
"""

from __future__ import annotations

import json
import math
from pathlib import Path

try:
    import anyd
except ModuleNotFoundError as err:  # pragma: no cover - the message is the point
    raise ModuleNotFoundError(
        "anyd_train needs the Python package anyd (python/, the Rust region map and lookup): "
        "`scripts/setup.sh --training` builds and installs it into .venv, or see python/README.md"
    ) from err
from anyd import City, Region, RegionMapError  # noqa: F401,E402  (re-exported: the trainer's names)

SCHEMA = anyd.MAP_SCHEMA


class RegionMap:
    """A loaded, checked region map (an ``anyd.RegionMap``, ``native``). ``vocabulary[i]`` is the
    region id of model input ``i``."""

    def __init__(self, raw: dict | anyd.RegionMap, source: str = "<memory>"):
        """From a parsed ``regions.json`` (checked as a file is: schema, vocabulary, content hash;
        a dict edited by hand needs ``anyd.seal`` first) or from an open ``anyd.RegionMap``."""
        if isinstance(raw, anyd.RegionMap):
            self.native = raw
        elif isinstance(raw, dict):
            self.native = anyd.RegionMap.from_json(json.dumps(raw), source)
        else:
            raise RegionMapError(f"{source}: not a JSON object")
        self.source: str = self.native.origin
        self.vocabulary: list[str] = self.native.vocabulary
        self.content_hash: str = self.native.version
        self.cities: dict[str, City] = self.native.cities
        # trace points per region (the city-level embedding's mixture weights)
        self.points: dict[str, int] = self.native.points
        self.index: dict[str, int] = {rid: i for i, rid in enumerate(self.vocabulary)}
        self._levels: dict[str, int] = self.native.city_levels()

    @classmethod
    def load(cls, path: str | Path) -> "RegionMap":
        """Open and check ``path`` (RegionMapError, with the CLI's message, if it is missing,
        corrupt, edited by hand or of another schema)."""
        return cls(anyd.RegionMap.open(path))

    def __len__(self) -> int:
        return len(self.vocabulary)

    def city(self, code: str) -> City:
        """The city (``.regions``, each with ``.id``, ``.parent``, ``.index``, ``.points``)."""
        return self.native.city(code)

    def region_of(self, city_code: str, lat: float | None, lon: float | None) -> int:
        """Vocabulary index of the region of a point known to be in ``city_code`` (whatever the
        city's extent); the city's default region (``city_region``) when the position is unknown
        or not finite. A finite position beyond ±90/±180 is a RegionMapError."""
        if lat is None or lon is None or not (math.isfinite(lat) and math.isfinite(lon)):
            return self.city_region(city_code)
        hit = self.native.lookup(lat, lon, city_code)
        # None only for a city without regions, which has its city-level id (if any)
        return self.city_region(city_code) if hit is None else hit.index

    def city_level(self, city_code: str) -> int | None:
        """Vocabulary index of the city's city-level id (its code); ``None`` in maps without them."""
        return self.native.city(city_code).city_level

    def city_levels(self) -> dict[str, int]:
        """City code → vocabulary index of its city-level id, for the cities that have one."""
        return dict(self._levels)

    def city_region(self, city_code: str) -> int:
        """The region used when only the city is known: the city-level id, or in a map without
        city-level ids (before anyd 0.2) the region nearest the city's origin."""
        return self.native.city_region(city_code).index

    def lookup(self, lat: float, lon: float) -> int | None:
        """Region of a point given only its position: ``None`` outside every city's extent and for
        an invalid coordinate. Where extents overlap (PAO's holds MTV's centre), the city with the
        nearest origin wins."""
        try:
            hit = self.native.lookup(lat, lon)
        except RegionMapError:
            return None
        return None if hit is None else hit.index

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
    """A K=1 map (one region ``<CITY>-0`` per city) derived from ``base``, sealed as ``anyd regions
    build`` writes maps: the city-level baseline when ``anyd regions build --k 1`` is not at hand.
    Only the city matters for a one-region city, so the centroid is the city's origin."""
    cities, vocab = [], []
    for c in base.cities.values():
        rid = f"{c.code}-0"
        vocab.append(rid)
        lat, lon = c.origin
        west, south, east, north = c.extent
        cities.append({
            "code": c.code, "name": c.name, "extent": {"west": west, "south": south, "east": east, "north": north},
            "origin": {"lat": lat, "lon": lon}, "k": 1, "features": "position",
            "points": {"read": 0, "used": 0, "outside": 0, "invalid": 0}, "inertia": 0.0,
            "regions": [{"id": rid, "centroid": {"lat": lat, "lon": lon}, "points": 0}],
        })
    vocab += [c["code"] for c in cities]  # city-level ids last, as `anyd regions build` writes them
    body = {"schema": SCHEMA, "generator": "anyd_train.regions.city_level_map",
            "config": {"seed": 0, "n_runs": 1, "features": "position"}, "inputs": [],
            "cities": cities, "vocabulary": vocab, "content_hash": ""}
    return json.loads(anyd.seal(json.dumps(body)))


def main(argv=None) -> int:
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m anyd_train.regions",
                                description="A city-level (K=1) region map derived from an existing one "
                                            "(`anyd regions build` builds the K-means maps).")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("city-level", help="one region per city of an existing map")
    c.add_argument("--from", dest="base", required=True)
    c.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        body = city_level_map(RegionMap.load(args.base))
    except (RegionMapError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(anyd.RegionMap.from_json(json.dumps(body)).to_json())
    print(f"wrote {args.out}: {len(body['cities'])} cities, {len(body['vocabulary'])} regions", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
