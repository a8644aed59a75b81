"""Region maps from anyd in Python: open a ``regions.json``, look up points one by one or as
NumPy arrays. One implementation with the ``anyd`` CLI and service (the Rust crate
anyd-regions), so the answers agree to the bit.

>>> import anyd, numpy as np
>>> m = anyd.RegionMap.open("data/regions.json")
>>> m.lookup_many(np.array([25.7617]), np.array([-80.1918])).ids
array(['MIA-1'], dtype=object)
"""

from os import PathLike
from pathlib import Path
from typing import Any, Final, TypedDict, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "RegionMapError",
    "RegionMap",
    "City",
    "Region",
    "Hit",
    "Lookups",
    "seal",
    "MAP_SCHEMA",
    "LAT_LIMIT",
    "LON_LIMIT",
    "__version__",
    "BUILD_PROFILE",
]

__version__: Final[str]
#: ``"debug"`` (the dev profile scripts/setup.sh builds with: dependencies at opt-level 1, this
#: package's own code at 3) or ``"release"``.
BUILD_PROFILE: Final[str]
#: The schema tag every map has: ``"anyd.regions/1"``.
MAP_SCHEMA: Final[str]
#: Latitudes lie in [-LAT_LIMIT, LAT_LIMIT] degrees.
LAT_LIMIT: Final[float]
#: Longitudes lie in [-LON_LIMIT, LON_LIMIT] degrees.
LON_LIMIT: Final[float]

class RegionMapError(ValueError):
    """A region map that cannot be read (missing, not JSON, another schema, an inconsistent
    vocabulary, a content hash that does not match), or a query it cannot answer (an invalid
    coordinate, an unknown city or region id, mismatched array shapes). The message is the one
    the ``anyd`` CLI prints for the same problem."""

@final
class Region:
    """One region of a city: a K-means neighbourhood, or a refinement of one (``parent`` set)."""

    @property
    def id(self) -> str:
        """Stable id, e.g. ``MIA-1`` (``MIA-1.0`` for a refinement of ``MIA-1``)."""
    @property
    def index(self) -> int:
        """Vocabulary index of the id: the model's region input ``g``."""
    @property
    def parent(self) -> str | None:
        """Id of the region this one refines, or None for a top-level neighbourhood."""
    @property
    def lat(self) -> float:
        """Centroid latitude, degrees."""
    @property
    def lon(self) -> float:
        """Centroid longitude, degrees."""
    @property
    def points(self) -> int:
        """Trace points the build assigned to this region."""
    @property
    def sites(self) -> list[tuple[float, float]]:
        """(lat, lon) of the region's further centroids, degrees: empty but for a region drawn with
        several (``anyd regions build --builder speed-classes``, ``area-classes`` or
        ``speed-likelihood``), the union of their cells."""

@final
class City:
    """One city of a region map: its extent, projection origin and regions."""

    @property
    def code(self) -> str:
        """City code, e.g. ``MIA``."""
    @property
    def name(self) -> str:
        """City name, e.g. ``Miami``."""
    @property
    def position(self) -> int:
        """Position of the city in the map (``RegionMap.city_codes[position]``): what ``Lookups.city`` holds."""
    @property
    def origin(self) -> tuple[float, float]:
        """(lat, lon) of the origin of the city's local projection (its centre), degrees."""
    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(west, south, east, north), degrees: the rectangle a point must be in to be in the city."""
    @property
    def k(self) -> int:
        """Number of top-level clusters."""
    @property
    def city_level(self) -> int | None:
        """Vocabulary index of the city-level id (the code itself); None in maps from before anyd 0.2."""
    @property
    def retired(self) -> list[str]:
        """Ids this city no longer has a cluster for: they keep their vocabulary index, no lookup returns them."""
    @property
    def regions(self) -> list[Region]:
        """All regions in map order: top-level neighbourhoods first, refinements after their parent."""
    @property
    def neighbourhoods(self) -> list[Region]:
        """The top-level neighbourhoods (``parent`` is None): the regions the city-level id is the parent of."""

@final
class Hit:
    """The answer of a single lookup."""

    @property
    def city(self) -> str:
        """Code of the city the point is in."""
    @property
    def id(self) -> str:
        """Region id, e.g. ``MIA-1`` (the city code for a city-level hit)."""
    @property
    def index(self) -> int:
        """Vocabulary index of the region: the model's region input ``g``."""
    @property
    def distance_m(self) -> float:
        """Distance from the point to the region's centroid in the city's projection, metres (0 for a city-level hit)."""
    @property
    def fallback(self) -> bool:
        """True when the point is outside every city and the nearest city within ``within_m`` was used."""
    @property
    def city_level(self) -> bool:
        """True for the city-level id (``city_region``, or a point of a known city without a
        position), False for a neighbourhood."""

@final
class Lookups:
    """The answers of ``RegionMap.lookup_many``, one per point, as NumPy arrays of the input's shape.

    ``index``, ``distance_m``, ``city``, ``fallback`` and ``city_level`` are made by the lookup
    (or are the arrays given as ``out``); ``ids`` and ``city_codes`` are computed from ``index``
    and ``city`` when read (a NumPy ``take`` from the vocabulary), so a caller that only needs
    indices pays nothing for them.
    """

    @property
    def index(self) -> npt.NDArray[np.int64]:
        """Vocabulary index per point, -1 where the point has no region."""
    @property
    def distance_m(self) -> npt.NDArray[np.float64]:
        """Distance to the region's centroid per point, metres; NaN where no region, 0 for a
        city-level id."""
    @property
    def city(self) -> npt.NDArray[np.int64]:
        """Position of the point's city in ``RegionMap.city_codes``, -1 where none."""
    @property
    def fallback(self) -> npt.NDArray[np.bool_]:
        """Whether the point was placed by the ``within_m`` fallback."""
    @property
    def city_level(self) -> npt.NDArray[np.bool_]:
        """Whether the answer is the city-level id of the point's city: a point of a known city
        without a position (NaN lat or lon)."""
    @property
    def ids(self) -> npt.NDArray[np.object_]:
        """Region id (str) per point, None where the point has no region: ``vocabulary[index]``."""
    @property
    def city_codes(self) -> npt.NDArray[np.object_]:
        """City code (str) per point, None where the point is in no city."""
    def __len__(self) -> int: ...

class _LookupsOut(TypedDict, total=False):
    """The ``out`` argument of ``RegionMap.lookup_many``: arrays for some or all fields."""

    index: npt.NDArray[np.int64]
    distance_m: npt.NDArray[np.float64]
    city: npt.NDArray[np.int64]
    fallback: npt.NDArray[np.bool_]
    city_level: npt.NDArray[np.bool_]

@final
class RegionMap:
    """A region map (``regions.json``, schema ``anyd.regions/1``), read fully and checked on
    open, with its lookup index. Immutable and safe to share between threads.

    The file is read once: changing or deleting it later does not affect the open map.
    """

    @staticmethod
    def open(path: str | PathLike[str]) -> RegionMap:
        """Open and check a region map file: schema ``anyd.regions/1``, a consistent vocabulary
        and a content hash that matches the content, as ``anyd regions lookup`` does. Raises
        RegionMapError (with the CLI's message) for a missing, unreadable, corrupt, edited or
        future-schema map."""
    @staticmethod
    def from_json(text: str, origin: str = "<json>") -> RegionMap:
        """A region map from the text of a ``regions.json``, checked as ``open`` checks a file;
        ``origin`` names it in messages."""
    def to_json(self) -> str:
        """The map as the exact text of its ``regions.json`` (sealed, pretty JSON)."""
    @property
    def version(self) -> str:
        """The map's version: its content hash, ``sha256:…`` over the canonical JSON (what
        models record as ``anyd.region_map_hash``)."""
    @property
    def content_hash(self) -> str:
        """The same as ``version`` (the name the file uses)."""
    @property
    def schema(self) -> str:
        """The schema tag, ``anyd.regions/1``."""
    @property
    def generator(self) -> str:
        """The tool that wrote the map, e.g. ``anyd 0.1.0``."""
    @property
    def path(self) -> Path | None:
        """The file the map was opened from (None for ``from_json``)."""
    @property
    def origin(self) -> str:
        """How messages name the map: its path, or the ``origin`` given to ``from_json``."""
    @property
    def vocabulary(self) -> list[str]:
        """All region ids in index order (a new list each time): ``vocabulary[g]`` is the id of
        the model's region input ``g``; regions, retired ids and city-level ids."""
    @property
    def cities(self) -> dict[str, City]:
        """City code → City, in map order."""
    @property
    def city_codes(self) -> list[str]:
        """City codes in map order (``Lookups.city`` indexes this list)."""
    @property
    def points(self) -> dict[str, int]:
        """Region id → trace points the build assigned to it, for every region of every city."""
    def city_levels(self) -> dict[str, int]:
        """City code → vocabulary index of its city-level id, for the cities that have one."""
    def city(self, code: str) -> City:
        """The city with this code; RegionMapError if the map has none."""
    def index_of(self, id: str) -> int:
        """Vocabulary index of a region id (or city-level id); RegionMapError if not in the vocabulary."""
    def lookup(self, lat: float, lon: float, city: str | None = None, *, within_m: float | None = None) -> Hit | None:
        """The region of one point, or None if it is in no city.

        Without ``city``: the city whose extent contains the point (the nearest origin where
        extents overlap), then the nearest centroid in the city's projection, descending into
        refinements (``anyd regions lookup``'s answer); with ``within_m``, a point outside every
        city goes to the nearest city whose extent is within that many metres (``fallback``).
        With ``city``: the point is taken to be in that city, whatever its extent.

        NaN lat or lon is no position: None, or with ``city`` that city's ``city_region`` (the
        city-level id, ``city_level`` True), as ``lookup_many`` answers it. A value beyond ±90 /
        ±180 (infinities included) raises RegionMapError with the CLI's message, e.g.
        ``invalid latitude "95": must be within [-90, 90] degrees``; so does an unknown city.
        """
    def lookup_many(
        self,
        lat: npt.ArrayLike,
        lon: npt.ArrayLike,
        city: str | npt.ArrayLike | None = None,
        *,
        within_m: float | None = None,
        out: _LookupsOut | None = None,
    ) -> Lookups:
        """The regions of many points: ``lat`` and ``lon`` are arrays of one shape and any real
        dtype (float16/32/64, signed or unsigned integers, either byte order, any strides), read
        where they lie: C-contiguous float64 without any conversion, others converted a chunk at
        a time; lists and scalars go through ``numpy.asarray``. ``city`` is None (each point's
        city from the extents, as ``lookup``), a code for all points, or an array of codes of the
        points' shape. Runs without the GIL and makes no Python object per point.

        NaN lat or lon is no position (a gap in a GPS column): index -1, or where the point's
        city is given, the city's ``city_region`` (its city-level id, ``city_level`` True,
        distance 0), as the pseudo-labeller places a frame without GPS. A value beyond ±90 / ±180
        (infinities included) raises RegionMapError naming the first such point,
        ``point {i}: invalid latitude "95": …`` (i = flat index in C order; N-d arrays also get
        the N-d index); mismatched shapes raise RegionMapError too.

        ``out``: arrays of the points' shape for some or all fields (``index``, ``city``: int64;
        ``distance_m``: float64; ``fallback``, ``city_level``: bool; any strides), written in
        place and returned in the ``Lookups``, so a loop over chunks allocates nothing. A wrong
        dtype is a TypeError; a wrong shape, a read-only array or one sharing memory with an
        input or another output a ValueError. After an error, ``out`` may hold the answers of
        the points before the refused one.
        """
    def city_region(self, city: str) -> Hit:
        """The region of a frame whose city is known but not its position (no GPS): the
        city-level id (``city_level`` True), or in a map from before anyd 0.2 the region a
        lookup of the city's origin gives. RegionMapError for an unknown city."""
    def __len__(self) -> int: ...
    def __reduce__(self) -> tuple[Any, tuple[str, str]]: ...

def seal(text: str) -> str:
    """The text of a region map made by hand (a test fixture, a derived map), sealed as
    ``anyd regions build`` writes one: floats rounded to the file's precision and
    ``content_hash`` set. The schema and vocabulary are checked (RegionMapError), the recorded
    hash is not."""
