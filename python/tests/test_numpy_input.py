"""`lookup_many` on NumPy data as Python users hold it: every real dtype in either byte order and
any memory layout (read without a copy), NaN as "no position", infinities and out-of-range values
refused naming the first bad element, and `out=` arrays for loops over chunks; against a
brute-force nearest centroid in NumPy."""

from __future__ import annotations

import hashlib
import json
import re
import tracemalloc

import anyd
import numpy as np
import pytest
from conftest import MAP
from test_anyd import random_points

FIELDS = ("index", "distance_m", "city", "fallback", "city_level")
REAL_DTYPES = ["float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64"]


def answers(hits: anyd.Lookups) -> tuple[np.ndarray, ...]:
    return tuple(getattr(hits, f) for f in FIELDS)


def assert_same(got: anyd.Lookups, want: anyd.Lookups) -> None:
    for field, g, w in zip(FIELDS, answers(got), answers(want)):
        assert g.dtype == w.dtype and g.shape == w.shape, field
        assert np.array_equal(g, w, equal_nan=True), field


def city_points(region_map: anyd.RegionMap, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`n` points per city in its extent grown by a quarter, and their city codes."""
    rng = np.random.default_rng(seed)
    lat, lon, codes = [], [], []
    for code, c in region_map.cities.items():
        west, south, east, north = c.extent
        dlat, dlon = (north - south) / 4, (east - west) / 4
        lat.append(rng.uniform(south - dlat, north + dlat, n))
        lon.append(rng.uniform(west - dlon, east + dlon, n))
        codes += [code] * n
    return np.concatenate(lat), np.concatenate(lon), np.array(codes)


def values_for(dtype: np.dtype, lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points as `dtype` can hold them: rounded for floats, whole degrees clipped to the type's
    range for integers (unsigned: the northern, eastern quarter of the globe)."""
    if dtype.kind == "f":
        return lat.astype(dtype), lon.astype(dtype)
    info = np.iinfo(dtype)
    return (np.clip(np.round(lat), max(info.min, -90), min(info.max, 90)).astype(dtype),
            np.clip(np.round(lon), max(info.min, -180), min(info.max, 180)).astype(dtype))


def layouts(a: np.ndarray) -> dict[str, np.ndarray]:
    """`a` (1-D, length a multiple of 12) in the memory layouts NumPy users meet, each holding the
    elements of `a` in C order."""
    wide = np.empty(2 * len(a), dtype=a.dtype)
    wide[::2] = a
    grid = a.reshape(-1, 12)
    four = np.empty((len(grid), 3, 4, 2), a.dtype)
    four[..., 1] = grid.reshape(-1, 3, 4)
    return {
        "contiguous": a,
        "every other element": wide[::2],
        "negative strides": a[::-1].copy()[::-1],
        "2-D, C order": grid,
        "2-D, Fortran order": np.asfortranarray(grid),
        "2-D, negative strides": grid[::-1, ::-1].copy()[::-1, ::-1],
        "3-D column of a 4-D array": four[..., 1],
    }


@pytest.mark.parametrize("name", REAL_DTYPES)
def test_every_real_dtype_in_either_byte_order_and_any_layout_gives_the_float64_answers(region_map, name):
    lat64, lon64, codes = city_points(region_map, 120, seed=10)  # 14 cities × 120: a multiple of 12
    native = np.dtype(name)
    lat_n, lon_n = values_for(native, lat64, lon64)
    # The reference: the same values as float64, contiguous.
    want = region_map.lookup_many(lat_n.astype(np.float64), lon_n.astype(np.float64))
    want_city = region_map.lookup_many(lat_n.astype(np.float64), lon_n.astype(np.float64), codes)
    assert (want_city.index >= 0).all()  # a city places every point, whole degrees included
    if native.kind == "f":
        assert (want.index >= 0).mean() > 0.25  # float points are in and around the cities
    for order in "<>":
        dtype = native.newbyteorder(order)
        lat_layouts, lon_layouts = layouts(lat_n.astype(dtype)), layouts(lon_n.astype(dtype))
        for layout, a in lat_layouts.items():
            b = lon_layouts[layout]
            assert a.dtype == dtype and np.array_equal(a.ravel().astype(np.float64), lat_n.astype(np.float64)), layout
            got = region_map.lookup_many(a, b)
            assert got.index.shape == a.shape, layout
            for field, g, w in zip(FIELDS, answers(got), answers(want)):
                assert np.array_equal(g.ravel(), w, equal_nan=True), (str(dtype), layout, field)
            got_city = region_map.lookup_many(a, b, codes.reshape(a.shape))
            assert np.array_equal(got_city.index.ravel(), want_city.index), (str(dtype), layout)
            assert np.array_equal(got_city.distance_m.ravel(), want_city.distance_m), (str(dtype), layout)


@pytest.mark.parametrize("dtype", [np.dtype(n).newbyteorder(o) for n in REAL_DTYPES for o in "<>"], ids=str)
def test_arrays_are_read_in_place_not_copied(region_map, dtype):
    n = 200_000
    rng = np.random.default_rng(11)
    lat, lon = values_for(dtype, rng.uniform(25.6, 25.9, n), rng.uniform(-80.3, -80.0, n))
    for a, b in [(lat, lon), (lat[::2], lon[::2]), (lat.reshape(-1, 100).T, lon.reshape(-1, 100).T)]:
        answer_bytes = a.size * (8 + 8 + 8 + 1 + 1)
        tracemalloc.start()
        try:
            region_map.lookup_many(a, b)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        # NumPy allocates the five answer arrays and nothing of the inputs' size: less than a
        # byte a point more, where a copy of either input would be at least one (int8).
        assert answer_bytes <= peak < answer_bytes + a.size, (a.strides, peak, answer_bytes)


def test_unaligned_and_long_double_arrays_are_read_through_a_copy(region_map):
    lat, lon = np.array([25.7617, 0.0, 25.7]), np.array([-80.1918, 0.0, -80.25])
    want = region_map.lookup_many(lat, lon)
    packed = np.zeros(3, dtype=[("flag", "u1"), ("lat", "<f8"), ("lon", ">f8")])  # packed: fields unaligned
    packed["lat"], packed["lon"] = lat, lon
    assert not packed["lat"].flags.aligned
    assert_same(region_map.lookup_many(packed["lat"], packed["lon"]), want)
    assert_same(region_map.lookup_many(lat.astype(np.longdouble), lon.astype(np.longdouble)), want)
    # lists (a None is NaN: no position) and scalars
    assert_same(region_map.lookup_many(lat.tolist(), [-80.1918, 0, -80.25]), want)
    none = region_map.lookup_many([25.7617, None], [-80.1918, -80.2])
    assert none.index.tolist() == [want.index[0], -1]
    assert region_map.lookup_many(25.7617, -80.1918).index == want.index[0]


def test_nan_is_no_position_the_city_level_id_where_the_city_is_known(region_map):
    lat = np.array([25.7617, np.nan, 25.7617, np.nan, 40.0, np.nan])
    lon = np.array([-80.1918, -80.1918, np.nan, np.nan, np.nan, 0.0])
    hits = region_map.lookup_many(lat, lon)
    mia = region_map.city_codes.index("MIA")
    assert hits.index.tolist() == [7, -1, -1, -1, -1, -1] and hits.city.tolist() == [mia, -1, -1, -1, -1, -1]
    assert np.isnan(hits.distance_m[1:]).all() and not hits.fallback.any() and not hits.city_level.any()
    assert hits.ids.tolist() == ["MIA-1", None, None, None, None, None]
    within = region_map.lookup_many(lat, lon, within_m=1e7)
    assert (within.index[1:] == -1).all() and not within.fallback[1:].any()

    # with a city: its city_region, as the pseudo-labeller places a frame without GPS
    level = region_map.city_region("MIA")
    for city in ("MIA", np.array(["MIA"] * 6, dtype=object), ["MIA"] * 6):
        hits = region_map.lookup_many(lat, lon, city)
        assert hits.index[0] == 7 and not hits.city_level[0] and hits.distance_m[0] > 0
        assert (hits.index[1:4] == level.index).all() and (hits.ids[1:4] == "MIA").all()
        assert (hits.distance_m[1:4] == 0.0).all() and hits.city_level[1:4].all() and not hits.fallback.any()
        assert (hits.city_codes == "MIA").all()
    mixed = region_map.lookup_many(np.full(3, np.nan), np.zeros(3), np.array(["PIT", "SGP", "PIT"]))
    assert mixed.ids.tolist() == ["PIT", "SGP", "PIT"] and mixed.city_level.all()
    assert mixed.index.tolist() == [region_map.index_of("PIT"), region_map.index_of("SGP"), region_map.index_of("PIT")]
    # float32/float16 NaN too
    for dtype in ("float32", ">f2"):
        hits = region_map.lookup_many(lat.astype(dtype), lon.astype(dtype), "MIA")
        assert hits.city_level.tolist() == [False, True, True, True, True, True]

    # the scalar lookup answers the same
    assert region_map.lookup(np.nan, -80.19) is None and region_map.lookup(25.76, np.nan, within_m=1e6) is None
    assert region_map.lookup(np.nan, np.nan, "MIA") == level and level.city_level

    # a NaN does not excuse the other coordinate
    with pytest.raises(anyd.RegionMapError, match=r'^point 1: invalid longitude "200": must be within \[-180, 180\] degrees$'):
        region_map.lookup_many(np.array([25.7, np.nan]), np.array([-80.2, 200.0]), "MIA")
    with pytest.raises(anyd.RegionMapError, match=r'^invalid latitude "-inf"'):
        region_map.lookup(-np.inf, np.nan)


def test_nan_in_a_map_without_city_level_ids_is_the_origin_region(region_map):
    raw = json.loads(MAP.read_text())
    raw["vocabulary"] = [v for v in raw["vocabulary"] if v not in region_map.cities]
    old = anyd.RegionMap.from_json(anyd.seal(json.dumps(raw)), "old.json")
    hits = old.lookup_many(np.array([np.nan, 25.7617]), np.array([0.0, -80.1918]), "MIA")
    origin_region = old.city_region("MIA")
    assert not origin_region.city_level
    assert hits.index[0] == origin_region.index and hits.distance_m[0] == origin_region.distance_m
    assert not hits.city_level.any()
    assert old.lookup_many(np.array([np.nan]), np.array([0.0])).index.tolist() == [-1]


def test_out_of_range_values_name_the_first_bad_element_with_its_index_and_value(region_map):
    lat = np.array([25.7, 95.5, 25.7, -91.0])
    lon = np.array([-80.2, -80.2, 190.0, -80.2])
    # the first bad point; within it, the latitude first (as the CLI checks)
    with pytest.raises(anyd.RegionMapError, match=r'^point 1: invalid latitude "95.5": must be within \[-90, 90\] degrees$'):
        region_map.lookup_many(lat, lon)
    with pytest.raises(anyd.RegionMapError, match=r'^point 2: invalid longitude "190"'):
        region_map.lookup_many(np.where(np.arange(4) == 1, 25.7, lat), lon)
    with pytest.raises(anyd.RegionMapError, match=r'^point 3: invalid latitude "-91"'):
        region_map.lookup_many(np.array([25.7, 25.7, 25.7, -91.0]), lon.clip(-180, 180))
    # the value as its dtype writes it, and the N-d index of an N-d array
    cases = [
        (np.array([[25.7, 95.3], [25.7, 25.7]], dtype=np.float32), r'point 1 \(index \(0, 1\)\): invalid latitude "95.3"'),
        (np.array([[25, 25], [25, 100]], dtype=np.int8), r'point 3 \(index \(1, 1\)\): invalid latitude "100"'),
        (np.array([[25, 25], [25, 2**63 + 1]], dtype=">u8"), r'point 3 \(index \(1, 1\)\): invalid latitude "9223372036854775809"'),
        (np.array([[25, -(2**40)], [25, 25]], dtype=np.int64), r'point 1 \(index \(0, 1\)\): invalid latitude "-1099511627776"'),
        (np.array([[25.7, np.inf], [25.7, 25.7]], dtype=np.float16), r'point 1 \(index \(0, 1\)\): invalid latitude "inf"'),
        (np.array([[25.7, 25.7], [-np.inf, 25.7]], dtype=">f8"), r'point 2 \(index \(1, 0\)\): invalid latitude "-inf"'),
    ]
    for bad, message in cases:
        for city in (None, "MIA"):
            with pytest.raises(anyd.RegionMapError, match="^" + message):
                region_map.lookup_many(bad, np.zeros(bad.shape), city)
    # in a later chunk of a long array, and after NaNs
    long_lat = np.full(10_000, np.nan)
    long_lat[7_777] = 90.5
    with pytest.raises(anyd.RegionMapError, match=r'^point 7777: invalid latitude "90.5"'):
        region_map.lookup_many(long_lat, np.zeros(10_000))
    # the limits themselves are in range
    edge = region_map.lookup_many(np.array([90.0, -90.0, 0.0, 0.0]), np.array([0.0, 0.0, 180.0, -180.0]))
    assert (edge.index == -1).all()


def test_out_arrays_are_written_in_place_for_a_loop_over_chunks(region_map):
    lat, lon, codes = city_points(region_map, 3_000, seed=12)
    lat[::17] = np.nan
    want = region_map.lookup_many(lat, lon)
    want_city = region_map.lookup_many(lat, lon, codes)
    n = len(lat)
    out = {"index": np.empty(n, np.int64), "distance_m": np.empty(n), "city": np.empty(n, np.int64),
           "fallback": np.empty(n, bool), "city_level": np.empty(n, bool)}
    for start in range(0, n, 4_096):
        chunk = slice(start, start + 4_096)
        hits = region_map.lookup_many(lat[chunk], lon[chunk], codes[chunk], out={f: a[chunk] for f, a in out.items()})
        assert all(np.shares_memory(getattr(hits, f), out[f]) for f in FIELDS)
    for field in FIELDS:
        assert np.array_equal(out[field], getattr(want_city, field), equal_nan=True), field
    # the very arrays come back; fields not given are new
    index = np.full(n, 99, np.int64)
    hits = region_map.lookup_many(lat, lon, out={"index": index, "city_level": None})
    assert hits.index is index and np.array_equal(index, want.index)
    assert_same(hits, want)
    # strided and N-d out arrays (columns of a table)
    table = np.zeros((n, 3), np.float64)
    ints = np.zeros((2, n), np.int64)
    flags = np.zeros((n, 2), bool)[:, ::-1]
    region_map.lookup_many(lat, lon, out={"distance_m": table[:, 1], "index": ints[1], "city": ints[0], "fallback": flags[:, 0]})
    assert np.array_equal(table[:, 1], want.distance_m, equal_nan=True) and (table[:, [0, 2]] == 0).all()
    assert np.array_equal(ints[1], want.index) and np.array_equal(ints[0], want.city)
    grid = {f: np.asfortranarray(np.empty((n // 4, 4), getattr(want, f).dtype)) for f in FIELDS}
    region_map.lookup_many(lat[: n // 4 * 4].reshape(-1, 4), lon[: n // 4 * 4].reshape(-1, 4), out=grid)
    for field in FIELDS:
        assert np.array_equal(grid[field].ravel(), getattr(want, field)[: n // 4 * 4], equal_nan=True), field


def test_bad_out_arrays_are_refused_with_clear_errors(region_map):
    lat, lon = np.array([25.76, 25.77, 25.78]), np.array([-80.19, -80.2, -80.21])
    readonly = np.zeros(3, np.int64)
    readonly.flags.writeable = False
    same = np.zeros(3, np.int64)
    big_endian = lat.astype(">f8")
    cases = [
        (lat, [np.zeros(3, np.int64)], TypeError, r"^out must be a dict of output arrays by field \(index, distance_m, city, fallback, city_level\), got list$"),
        (lat, {"indices": np.zeros(3, np.int64)}, TypeError, r"^out has no field 'indices': its fields are index, distance_m, city, fallback, city_level$"),
        (lat, {"index": [0, 0, 0]}, TypeError, r"^out\['index'\] must be a NumPy array, got list$"),
        (lat, {"index": np.zeros(3, np.int32)}, TypeError, r"^out\['index'\] must have dtype int64 \(native byte order\), got int32$"),
        (lat, {"index": np.zeros(3, ">i8")}, TypeError, r"^out\['index'\] must have dtype int64 \(native byte order\), got >i8$"),
        (lat, {"distance_m": np.zeros(3, np.float32)}, TypeError, r"^out\['distance_m'\] must have dtype float64 .*got float32$"),
        (lat, {"fallback": np.zeros(3, np.uint8)}, TypeError, r"^out\['fallback'\] must have dtype bool .*got uint8$"),
        (lat, {"city": np.zeros(4, np.int64)}, ValueError, r"^out\['city'\] has shape \(4,\) but lat and lon have shape \(3,\)$"),
        (lat, {"city": np.zeros((1, 3), np.int64)}, ValueError, r"^out\['city'\] has shape \(1, 3\) but lat and lon have shape \(3,\)$"),
        (lat, {"index": readonly}, ValueError, r"^out\['index'\] is read-only$"),
        (lat, {"distance_m": lat}, ValueError, r"^out\['distance_m'\] shares memory with lat, lon or another out array$"),
        (lat, {"index": same, "city": same}, ValueError, r"^out\['city'\] shares memory"),
        # an input read through a view (another byte order) still counts
        (big_endian, {"distance_m": big_endian.view(np.float64)}, ValueError, r"^out\['distance_m'\] shares memory"),
    ]
    for a, out, error, message in cases:
        with pytest.raises(error, match=message):
            region_map.lookup_many(a, lon, out=out)
    # nothing is written to the out arrays of a call refused for its arguments
    kept = np.full(3, 7, np.int64)
    with pytest.raises(ValueError):
        region_map.lookup_many(lat, lon, out={"index": kept, "city": np.zeros(4, np.int64)})
    with pytest.raises(anyd.RegionMapError):
        region_map.lookup_many(np.array([1.0, 2.0, 95.0]), lon, out={"index": kept})
    assert (kept == 7).all()
    assert region_map.lookup_many(lat, lon, out={"index": kept}).index is kept and (kept == 7).all()


def brute_force(region_map: anyd.RegionMap, lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index, distance) from the definition in NumPy: the containing extent (nearest origin where
    several contain the point), the nearest centroid in the city's local projection."""
    m_per_deg = 6_371_008.8 * np.pi / 180.0
    index = np.full(len(lat), -1)
    distance = np.full(len(lat), np.nan)
    best_origin = np.full(len(lat), np.inf)
    for c in region_map.cities.values():
        west, south, east, north = c.extent
        inside = (lon >= west) & (lat >= south) & (lon <= east) & (lat <= north)
        lat0, lon0 = c.origin
        k = m_per_deg * np.cos(np.radians(lat0))
        x, y = (lon - lon0) * k, (lat - lat0) * m_per_deg
        origin_d2 = x * x + y * y
        take = inside & (origin_d2 < best_origin)
        best_origin[take] = origin_d2[take]
        cx = np.array([(r.lon - lon0) * k for r in c.regions])
        cy = np.array([(r.lat - lat0) * m_per_deg for r in c.regions])
        d2 = (x[:, None] - cx) ** 2 + (y[:, None] - cy) ** 2
        nearest = d2.argmin(axis=1)
        index[take] = np.array([r.index for r in c.regions])[nearest[take]]
        distance[take] = np.sqrt(d2[take, nearest[take]])
    return index, distance


def test_lookup_many_is_the_brute_force_nearest_centroid_even_beside_region_borders(region_map):
    lat, lon, _ = city_points(region_map, 30_000, seed=13)
    # points within a few metres of every border between two regions of a city
    rng = np.random.default_rng(14)
    border_lat, border_lon = [], []
    m_per_deg = 6_371_008.8 * np.pi / 180.0
    for c in region_map.cities.values():
        lat0, lon0 = c.origin
        k = m_per_deg * np.cos(np.radians(lat0))
        xy = np.array([((r.lon - lon0) * k, (r.lat - lat0) * m_per_deg) for r in c.regions])
        for i in range(len(xy)):
            for j in range(i + 1, len(xy)):
                mid, d = (xy[i] + xy[j]) / 2, xy[j] - xy[i]
                u = d / np.hypot(*d)
                t = rng.uniform(-20_000, 20_000, 2_000)
                off = rng.choice([-3.0, -0.3, 0.3, 3.0], 2_000)  # metres off the border, both sides
                p = mid + t[:, None] * np.array([-u[1], u[0]]) + off[:, None] * u
                border_lon.append(lon0 + p[:, 0] / k)
                border_lat.append(lat0 + p[:, 1] / m_per_deg)
    lat = np.concatenate([lat, *border_lat])
    lon = np.concatenate([lon, *border_lon])
    hits = region_map.lookup_many(lat, lon)
    index, distance = brute_force(region_map, lat, lon)
    assert (index >= 0).mean() > 0.4
    # The same region everywhere (NumPy's cos may differ from Rust's in the last bit, which moves a
    # border by far less than the 0.3 m the border points keep from it), the same distance to 1e-6 m.
    assert np.array_equal(hits.index, index)
    assert np.allclose(hits.distance_m, distance, rtol=0, atol=1e-6, equal_nan=True)


def answer_digest(hits: anyd.Lookups) -> str:
    return hashlib.sha256(hits.index.tobytes() + hits.distance_m.tobytes() + hits.city.tobytes()
                          + hits.fallback.tobytes()).hexdigest()[:16]


def trace_points() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat, lon, city) of every point of the embedded GPS traces (GPX and CSV)."""
    import csv
    import xml.etree.ElementTree as ET

    lat, lon, codes = [], [], []
    for f in sorted((MAP.parent / "traces").glob("*/*")):
        if f.suffix == ".gpx":
            rows = [(p.get("lat"), p.get("lon")) for p in ET.parse(f).iter() if p.tag.endswith("trkpt")]
        elif f.suffix == ".csv":
            rows = [(r["lat"], r["lon"]) for r in csv.DictReader(f.open())]
        else:
            continue
        lat += [float(a) for a, _ in rows]
        lon += [float(b) for _, b in rows]
        codes += [f.parent.name] * len(rows)
    return np.array(lat), np.array(lon), np.array(codes)


# Recorded with the lookup before the world grid and the border cells' candidate lists (fa816d9),
# on data/regions.json: every answer bit of these points stayed the same.
RECORDED_MAP = "sha256:25f029769ae6827277442275d45ea3d95f6d6b44820800732449fe4a16852ab4"
RECORDED_DIGESTS = {
    "random points": "f5815d6c89f80dc4",
    "random points, within_m=5000": "e006db57db9f4ebf",
    "random points, their cities": "25e6b8defec6497d",
    "trace points": "82780e8c32e8fda8",
    "trace points, their cities": "82780e8c32e8fda8",
}


def test_the_answers_on_the_test_points_and_the_trace_points_are_those_recorded(region_map):
    assert region_map.version == RECORDED_MAP, "data/regions.json changed: record RECORDED_DIGESTS again"
    lat, lon, codes = random_points(region_map, 10_000, seed=0)
    t_lat, t_lon, t_codes = trace_points()
    assert len(t_lat) > 25_000 and set(t_codes) == set(region_map.city_codes)
    digests = {
        "random points": answer_digest(region_map.lookup_many(lat, lon)),
        "random points, within_m=5000": answer_digest(region_map.lookup_many(lat, lon, within_m=5000.0)),
        "random points, their cities": answer_digest(region_map.lookup_many(lat, lon, codes)),
        "trace points": answer_digest(region_map.lookup_many(t_lat, t_lon)),
        "trace points, their cities": answer_digest(region_map.lookup_many(t_lat, t_lon, t_codes)),
    }
    assert digests == RECORDED_DIGESTS
