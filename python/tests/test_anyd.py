"""The Python package `anyd` against the `anyd` CLI: one implementation, the same answers and the
same errors; the vectorised lookup's dtype/shape handling; threads; a map file that changes
under an open map."""

from __future__ import annotations

import inspect
import json
import pickle
import re
import shutil
import threading
import time
from pathlib import Path

import anyd
import numpy as np
import pytest
from conftest import MAP, REPO, cli

N_PER_CITY = 10_000


def random_points(region_map: anyd.RegionMap, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat, lon, city code) for ``n`` points per city, uniform over the city's extent grown by a
    quarter of its size on every side (so about half are outside it), plus its centroids, origin
    and corners (exact ties with the extent's edges)."""
    rng = np.random.default_rng(seed)
    lats, lons, codes = [], [], []
    for code, c in region_map.cities.items():
        west, south, east, north = c.extent
        dlat, dlon = (north - south) / 4, (east - west) / 4
        lat = rng.uniform(south - dlat, north + dlat, n)
        lon = rng.uniform(west - dlon, east + dlon, n)
        special = [(r.lat, r.lon) for r in c.regions] + [c.origin, (south, west), (north, east), (south, east), (north, west)]
        lat = np.concatenate([lat, [p[0] for p in special]])
        lon = np.concatenate([lon, [p[1] for p in special]])
        lats.append(lat)
        lons.append(lon)
        codes += [code] * len(lat)
    return np.concatenate(lats), np.concatenate(lons), np.array(codes)


def cli_lookup(lat: np.ndarray, lon: np.ndarray, *flags: str) -> list[dict]:
    """`anyd regions lookup --json -` of all points in one process (exact decimal round trips)."""
    text = "".join(f"{a!r},{b!r}\n" for a, b in zip(lat.tolist(), lon.tolist()))
    proc = cli("regions", "lookup", "--map", str(MAP), "--json", *flags, "-", stdin=text)
    assert proc.returncode in (0, 1), proc.stderr
    answers = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(answers) == len(lat), proc.stderr
    return answers


def test_open_gives_version_cities_vocabulary_and_points(region_map):
    raw = json.loads(MAP.read_text())
    assert region_map.version == region_map.content_hash == raw["content_hash"]
    assert region_map.version.startswith("sha256:") and region_map.schema == anyd.MAP_SCHEMA
    assert region_map.vocabulary == raw["vocabulary"] and len(region_map) == len(raw["vocabulary"])
    assert region_map.city_codes == [c["code"] for c in raw["cities"]] == list(region_map.cities)
    assert region_map.path == MAP and region_map.origin == str(MAP)
    for c in raw["cities"]:
        city = region_map.city(c["code"])
        assert (city.name, city.k, city.extent) == (c["name"], c["k"], tuple(c["extent"][s] for s in ("west", "south", "east", "north")))
        assert city.city_level == raw["vocabulary"].index(c["code"]) == region_map.city_levels()[c["code"]]
        assert [r.id for r in city.regions] == [r["id"] for r in c["regions"]]
        assert [r.id for r in city.neighbourhoods] == [r["id"] for r in c["regions"] if "parent" not in r]
        for r, rr in zip(city.regions, c["regions"]):
            assert (r.lat, r.lon, r.points, r.index) == (rr["centroid"]["lat"], rr["centroid"]["lon"], rr["points"], raw["vocabulary"].index(rr["id"]))
            assert region_map.points[r.id] == rr["points"] and region_map.index_of(r.id) == r.index
    with pytest.raises(anyd.RegionMapError, match="city 'XYZ' is not in region map .*regions.json \\(cities: PIT, WDC"):
        region_map.city("XYZ")
    with pytest.raises(anyd.RegionMapError, match="region id 'MIA-9' is not in the vocabulary"):
        region_map.index_of("MIA-9")
    assert issubclass(anyd.RegionMapError, ValueError)


def test_docstrings_and_the_typed_stub_ship_with_the_package():
    for obj in (anyd, anyd.RegionMap, anyd.RegionMap.open, anyd.RegionMap.lookup, anyd.RegionMap.lookup_many,
                anyd.RegionMap.city_region, anyd.Lookups, anyd.seal, anyd.RegionMapError):
        assert obj.__doc__ and len(obj.__doc__) > 40, obj
    assert "without the GIL" in " ".join(anyd.RegionMap.lookup_many.__doc__.split())
    assert str(inspect.signature(anyd.RegionMap.lookup_many)) == "(self, /, lat, lon, city=None, *, within_m=None, out=None)"
    package = Path(anyd.__file__).parent
    assert (package / "py.typed").is_file() and (package / "__init__.pyi").is_file()
    assert "def lookup_many(" in (package / "__init__.pyi").read_text()


def test_scalar_vectorised_and_the_cli_agree_on_random_points_in_and_around_every_city(region_map):
    lat, lon, _ = random_points(region_map, N_PER_CITY)
    many = region_map.lookup_many(lat, lon)
    ids, codes = many.ids, many.city_codes
    inside = 0
    for i, out in enumerate(cli_lookup(lat, lon)):
        hit = region_map.lookup(float(lat[i]), float(lon[i]))
        if out["region"] is None:
            assert hit is None and many.index[i] == -1 and ids[i] is None and codes[i] is None, (lat[i], lon[i], hit)
            assert np.isnan(many.distance_m[i]) and many.city[i] == -1
            continue
        inside += 1
        cli_answer = (out["city"], out["region"], out["index"], out["distance_m"], out["fallback"])
        assert (hit.city, hit.id, hit.index, hit.distance_m, hit.fallback) == cli_answer, (lat[i], lon[i])
        assert (codes[i], ids[i], many.index[i], many.distance_m[i], bool(many.fallback[i])) == cli_answer, (lat[i], lon[i])
        assert region_map.city_codes[many.city[i]] == out["city"]
    # both kinds are well represented: the extents hold a bit more than half of the grown boxes
    assert 0.35 * len(lat) < inside < 0.8 * len(lat)


def test_the_within_m_fallback_agrees_with_the_cli(region_map):
    lat, lon, _ = random_points(region_map, 1_000, seed=1)
    many = region_map.lookup_many(lat, lon, within_m=5_000.0)
    assert many.fallback.any() and (many.index == -1).any()
    for i, out in enumerate(cli_lookup(lat, lon, "--within-m", "5000")):
        hit = region_map.lookup(float(lat[i]), float(lon[i]), within_m=5_000.0)
        if out["region"] is None:
            assert hit is None and many.index[i] == -1
            continue
        answer = (out["region"], out["index"], out["distance_m"], out["fallback"])
        assert (hit.id, hit.index, hit.distance_m, hit.fallback) == answer
        assert (many.ids[i], many.index[i], many.distance_m[i], bool(many.fallback[i])) == answer
    with pytest.raises(anyd.RegionMapError, match=r"invalid within_m -1: must be a distance in metres, >= 0"):
        region_map.lookup_many(lat, lon, within_m=-1.0)


def test_a_known_city_places_the_point_in_it_whatever_the_extent(region_map):
    lat, lon, codes = random_points(region_map, 2_000, seed=2)
    per_point = region_map.lookup_many(lat, lon, codes)
    assert (per_point.index >= 0).all() and (per_point.city_codes == codes).all()
    for code in region_map.city_codes:
        sel = codes == code
        one = region_map.lookup_many(lat[sel], lon[sel], code)
        assert (one.index == per_point.index[sel]).all() and (one.distance_m == per_point.distance_m[sel]).all()
        for a, b, g, d in list(zip(lat[sel], lon[sel], one.index, one.distance_m))[::97]:
            hit = region_map.lookup(float(a), float(b), code)
            assert (hit.index, hit.distance_m, hit.city) == (g, d, code)
        inside = region_map.lookup_many(lat[sel], lon[sel])
        same_city = inside.city_codes == code
        assert (inside.index[same_city] == one.index[same_city]).all()
    with pytest.raises(anyd.RegionMapError, match="city 'XYZ' is not in region map"):
        region_map.lookup_many(lat[:3], lon[:3], np.array(["MIA", "XYZ", "MIA"]))
    with pytest.raises(anyd.RegionMapError, match=r"city has shape \(2,\) but lat and lon have shape \(3,\)"):
        region_map.lookup_many(lat[:3], lon[:3], ["MIA", "MIA"])
    with pytest.raises(TypeError, match="city must be a str or an array of city codes"):
        region_map.lookup_many(lat[:3], lon[:3], np.array([1, 2, 3]))


def test_a_city_without_gps_gets_its_city_level_id(region_map, tmp_path):
    for code in region_map.city_codes:
        hit = region_map.city_region(code)
        assert (hit.city, hit.id, hit.index, hit.distance_m, hit.city_level) == (code, code, region_map.vocabulary.index(code), 0.0, True)
    with pytest.raises(anyd.RegionMapError, match="city 'XYZ' is not in region map"):
        region_map.city_region("XYZ")
    # a map from before anyd 0.2 (no city-level ids): the region of the city's origin
    raw = json.loads(MAP.read_text())
    raw["vocabulary"] = [v for v in raw["vocabulary"] if v not in region_map.cities]
    old = anyd.RegionMap.from_json(anyd.seal(json.dumps(raw)), "old.json")
    assert old.city_levels() == {} and old.city("MIA").city_level is None
    hit = old.city_region("MIA")
    origin = old.city("MIA").origin
    assert not hit.city_level and hit == old.lookup(*origin, "MIA")


def test_bad_dtypes_shapes_and_coordinates_are_refused_with_the_cli_messages(region_map):
    lat, lon = np.array([25.76, 25.77, 25.78]), np.array([-80.19, -80.2, -80.21])
    for bad in (lat.astype(object), lat.astype(np.complex128), lat > 0, lat.astype("datetime64[s]"), lat.astype(str)):
        with pytest.raises(TypeError, match=re.escape(f"lat must be an array of real numbers (a float or integer dtype), got dtype {bad.dtype}; "
                                                       "convert it with lat.astype(numpy.float64)")):
            region_map.lookup_many(bad, lon)
    with pytest.raises(TypeError, match="lon must be an array of real numbers"):
        region_map.lookup_many(lat, lon.astype(object))
    with pytest.raises(TypeError, match="lat must be a NumPy array of real numbers \\(or a sequence of numbers\\): ValueError: could not convert string to float"):
        region_map.lookup_many(["north", "south", "east"], lon)
    assert (region_map.lookup_many(lat.tolist(), lon.tolist()).index == region_map.lookup_many(lat, lon).index).all()
    with pytest.raises(anyd.RegionMapError, match=r"lat and lon have different shapes: \(3,\) and \(2,\)"):
        region_map.lookup_many(lat, lon[:2])
    with pytest.raises(anyd.RegionMapError, match=r"lat and lon have different shapes: \(3,\) and \(1, 3\)"):
        region_map.lookup_many(lat, lon[None, :])

    # Infinities and out-of-range values: the message of `anyd regions lookup` for the same numbers
    # (NaN is no position: test_numpy_input.py; the CLI refuses a typed "NaN")
    for bad_lat, bad_lon, typed in [(95.0, -80.2, "95,-80.2"), (25.7, 181.0, "25.7,181"), (-np.inf, -80.2, "-inf,-80.2"),
                                    (25.7, -180.5, "25.7,-180.5"), (1e300, -80.2, "1e300,-80.2")]:
        proc = cli("regions", "lookup", "--map", str(MAP), "--json", "-", stdin=f"25.7,-80.2\n{typed}\n")
        assert proc.returncode == 2, proc.stderr
        cli_error = json.loads(proc.stdout.splitlines()[1])["error"]  # "line 2: invalid latitude …"
        assert cli_error.startswith("line 2: ")
        message = cli_error.removeprefix("line 2: ")
        a, b = lat.copy(), lon.copy()
        a[1], b[1] = bad_lat, bad_lon
        with pytest.raises(anyd.RegionMapError) as err:
            region_map.lookup_many(a, b)
        assert str(err.value) == f"point 1: {message}"
        with pytest.raises(anyd.RegionMapError) as err:
            region_map.lookup(bad_lat, bad_lon)
        assert str(err.value) == message
        single = cli("regions", "lookup", "--map", str(MAP), "--", *typed.split(","))
        assert single.returncode == 2 and message in single.stderr, single.stderr
    with pytest.raises(anyd.RegionMapError, match=r'point 1: invalid latitude "inf"'):
        region_map.lookup_many(np.array([1.0, np.inf]), np.zeros(2), "MIA")


def test_any_shape_and_memory_layout_gives_the_flat_answers(region_map):
    lat, lon, _ = random_points(region_map, 200, seed=3)
    n = (len(lat) // 12) * 12
    lat, lon = lat[:n], lon[:n]
    flat = region_map.lookup_many(lat, lon)
    grid = region_map.lookup_many(lat.reshape(-1, 4, 3), lon.reshape(-1, 4, 3))
    assert grid.index.shape == grid.distance_m.shape == grid.ids.shape == (n // 12, 4, 3)
    assert (grid.index.ravel() == flat.index).all()
    fortran = region_map.lookup_many(np.asfortranarray(lat.reshape(-1, 12)), np.asfortranarray(lon.reshape(-1, 12)))
    assert (fortran.index.ravel() == flat.index).all()
    strided = region_map.lookup_many(lat[::3], lon[::3])
    assert (strided.index == flat.index[::3]).all() and np.array_equal(strided.distance_m, flat.distance_m[::3], equal_nan=True)
    empty = region_map.lookup_many(np.array([]), np.array([]))
    assert empty.index.shape == (0,) and empty.index.dtype == np.int64 and len(empty) == 0
    scalar = region_map.lookup_many(np.float64(25.7617), np.float64(-80.1918))
    assert scalar.index.shape == () and scalar.index == 7 and scalar.ids == "MIA-1"
    assert flat.index.dtype == np.int64 and flat.distance_m.dtype == np.float64 and flat.fallback.dtype == np.bool_


def test_many_threads_looking_up_at_once_get_the_same_answers(region_map):
    lat, lon, codes = random_points(region_map, 5_000, seed=4)
    expected = region_map.lookup_many(lat, lon)
    expected_city = region_map.lookup_many(lat, lon, codes)
    scalar_sample = [(float(a), float(b)) for a, b in zip(lat[::501], lon[::501])]
    expected_scalar = [region_map.lookup(a, b) for a, b in scalar_sample]
    failures: list[str] = []

    def worker(k: int) -> None:
        try:
            for round_ in range(8):
                got = region_map.lookup_many(lat, lon) if (k + round_) % 2 else region_map.lookup_many(lat, lon, codes)
                want = expected if (k + round_) % 2 else expected_city
                if not (np.array_equal(got.index, want.index) and np.array_equal(got.distance_m, want.distance_m, equal_nan=True)):
                    failures.append(f"thread {k} round {round_}: different answers")
                if [region_map.lookup(a, b) for a, b in scalar_sample] != expected_scalar:
                    failures.append(f"thread {k} round {round_}: different scalar answers")
        except Exception as err:  # noqa: BLE001 - reported below
            failures.append(f"thread {k}: {err!r}")

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not failures, failures


def test_a_map_file_changing_on_disk_while_open_changes_nothing(region_map, tmp_path):
    path = tmp_path / "regions.json"
    shutil.copy(MAP, path)
    m = anyd.RegionMap.open(path)
    lat, lon, _ = random_points(m, 2_000, seed=5)
    expected = m.lookup_many(lat, lon).index
    stop = threading.Event()
    failures: list[str] = []
    rounds = [0]

    def worker() -> None:
        while not stop.is_set():
            if not np.array_equal(m.lookup_many(lat, lon).index, expected):
                failures.append("answers changed")
            if m.lookup(25.7617, -80.1918).id != "MIA-1":
                failures.append("scalar answer changed")
            rounds[0] += 1

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    text = MAP.read_bytes()
    deadline = time.monotonic() + 1.0
    try:
        while time.monotonic() < deadline or rounds[0] < 20:
            with open(path, "r+b") as f:  # rewrite in place: garbage, then truncate, then half a map
                f.write(b"\0garbage" * 1000)
                f.truncate(0)
                f.write(text[: len(text) // 2])
            path.write_bytes(b"")
            path.unlink()
            path.write_bytes(text[::-1])
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert not failures, failures
    assert rounds[0] >= 20
    assert np.array_equal(m.lookup_many(lat, lon).index, expected) and m.version == region_map.version
    with pytest.raises(anyd.RegionMapError, match="not valid JSON"):
        anyd.RegionMap.open(path)


def test_a_corrupt_edited_or_future_map_is_refused_on_open_as_the_cli_refuses_it(tmp_path):
    raw = json.loads(MAP.read_text())
    cases = {
        "truncated.json": MAP.read_text()[:1000],
        "edited.json": MAP.read_text().replace('"Miami"', '"Miama"'),
        "future.json": json.dumps(dict(raw, schema="anyd.regions/2")),
        "vocabulary.json": json.dumps(dict(raw, vocabulary=raw["vocabulary"][1:])),
        "empty.json": "",
    }
    for name, text in cases.items():
        path = tmp_path / name
        path.write_text(text)
        with pytest.raises(anyd.RegionMapError) as err:
            anyd.RegionMap.open(path)
        assert str(path) in str(err.value)
        proc = cli("regions", "lookup", "--map", str(path), "25.76", "-80.19")
        assert proc.returncode == 2 and str(err.value) in proc.stderr, (name, str(err.value), proc.stderr)
    with pytest.raises(anyd.RegionMapError, match=r"reading region map .*nowhere.json"):
        anyd.RegionMap.open(tmp_path / "nowhere.json")
    with pytest.raises(anyd.RegionMapError, match=r'region map mine: unknown schema "anyd.regions/2"'):
        anyd.RegionMap.from_json(cases["future.json"], "mine")


def test_seal_pickle_and_to_json(region_map, tmp_path):
    assert region_map.to_json() == MAP.read_text()
    back = pickle.loads(pickle.dumps(region_map))
    assert back.version == region_map.version and back.origin == region_map.origin
    raw = json.loads(MAP.read_text())
    raw["cities"][0]["name"] = "Pittsburgh, PA"
    resealed = anyd.seal(json.dumps(raw))
    m = anyd.RegionMap.from_json(resealed)
    assert m.city("PIT").name == "Pittsburgh, PA" and m.version != region_map.version
    with pytest.raises(anyd.RegionMapError, match="unknown schema"):
        anyd.seal(json.dumps(dict(raw, schema="x")))


def test_repr_of_the_answers(region_map):
    assert repr(region_map).startswith(f"RegionMap({str(MAP)!r}, version='sha256:")
    hit = region_map.lookup(25.7617, -80.1918)
    assert repr(hit).startswith("Hit(city='MIA', id='MIA-1', index=7, distance_m=1407.8")
    assert repr(region_map.city_region("MIA")).endswith("distance_m=0.0, fallback=False, city_level=True)")
    assert repr(region_map.city("MIA").regions[0]).startswith("Region(id='MIA-0', index=6, parent=None, lat=25.8")
    assert repr(region_map.city("MIA")) == "City(code='MIA', name='Miami', k=3, regions=3)"
    assert repr(region_map.lookup_many(np.zeros(3), np.zeros(3))) == "Lookups(shape=(3,))"
    assert str(REPO) in str(MAP)


def test_a_region_of_several_centroids_answers_at_each_and_the_cli_agrees(region_map, tmp_path):
    """A region with `sites` (what `--builder speed-classes` writes) is the union of its centroids'
    cells: points at its far site get it, vectorised and scalar, as `anyd regions lookup` says."""
    raw = json.loads(MAP.read_text())
    pit = next(c for c in raw["cities"] if c["code"] == "PIT")
    west, south, east, north = (pit["extent"][k] for k in ("west", "south", "east", "north"))
    first = pit["regions"][0]["id"]
    # a corner of the extent (2 % inside) in another region's cell today
    corners = [{"lat": a + (b - a) * 0.02, "lon": c + (d - c) * 0.02}
               for a, b in ((south, north), (north, south)) for c, d in ((west, east), (east, west))]
    corner = next(p for p in corners if region_map.lookup(p["lat"], p["lon"]).id != first)
    pit["regions"][0]["sites"] = [corner]
    path = tmp_path / "sites.json"
    path.write_text(anyd.seal(json.dumps(raw)))
    m = anyd.RegionMap.open(path)
    region = m.city("PIT").regions[0]
    assert region.sites == [(corner["lat"], corner["lon"])] and repr(region).endswith(", sites=1)")
    assert m.lookup(corner["lat"], corner["lon"]).id == first
    many = m.lookup_many(np.array([corner["lat"]]), np.array([corner["lon"]]))
    assert m.vocabulary[int(many.index[0])] == first
    # elsewhere the map answers as before: the site only takes its own cell
    lat, lon, _ = random_points(region_map, 500)
    before, after = region_map.lookup_many(lat, lon).index, m.lookup_many(lat, lon).index
    changed = np.flatnonzero(before != after)
    assert all(m.vocabulary[int(after[i])] == first for i in changed)
    proc = cli("regions", "lookup", "--map", str(path), "--json", "-", stdin=f"{corner['lat']!r},{corner['lon']!r}\n")
    assert json.loads(proc.stdout.splitlines()[0])["region"] == first, proc.stderr
