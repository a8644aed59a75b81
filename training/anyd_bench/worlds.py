"""One city's world in a benchmark variant: the one place that knows which class builds which
variant, above ``scene`` and ``patchwork`` so that ``patchwork`` reads ``scene`` and not the other
way round.
"""

from __future__ import annotations

from .behaviour import DEFAULT_VARIANT
from .cities import City
from .patchwork import PatchworkWorld
from .scene import CityWorld


def make_world(city: City, table: dict[str, City], variant: str = DEFAULT_VARIANT, look: str | None = None):
    """The world of ``city`` in a benchmark ``variant``: a ``CityWorld`` of separate neighbourhoods,
    or for ``patchwork`` one street grid of patches (``patchwork.PatchworkWorld``)."""
    if variant == "patchwork":
        return PatchworkWorld(city, table, look=look)
    return CityWorld(city, table, variant=variant, look=look)
