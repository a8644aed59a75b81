"""GPS traces of simulated drives as GPX 1.1 (one ``<trk>`` per drive, timed trackpoints), which
``anyd regions build`` reads from ``traces/<CITY>/sim-drives.gpx`` to derive neighbourhoods.

>>> import io, time
>>> out = io.StringIO()
>>> n = write_gpx(out, "PIT", [("PIT-drive-0", [(1700000000.0, 40.44, -79.99), (1700000002.0, 40.4401, -79.99)])])
>>> text = out.getvalue()
>>> text.count("<trkpt"), "<time>2023-11-14T22:13:22Z</time>" in text
(2, True)
"""

from __future__ import annotations

import time
from xml.sax.saxutils import escape

from . import GENERATOR_VERSION


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(round(t)))


def write_gpx(f, city: str, tracks) -> int:
    """Write ``tracks`` = ``[(name, [(unix_time, lat, lon), ...]), ...]`` to the text stream ``f``;
    returns the number of trackpoints written."""
    f.write('<?xml version="1.0" encoding="UTF-8"?>\n')
    f.write(f'<gpx version="1.1" creator="{escape(GENERATOR_VERSION)}" xmlns="http://www.topografix.com/GPX/1/1">\n')
    f.write(f"  <metadata><name>{escape(city)} simulated drives</name>"
            "<desc>Simulated by training/anyd_bench (see training/README.md, Benchmark).</desc></metadata>\n")
    n = 0
    for name, points in tracks:
        f.write(f"  <trk><name>{escape(name)}</name><trkseg>\n")
        for t, lat, lon in points:
            f.write(f'    <trkpt lat="{lat:.7f}" lon="{lon:.7f}"><time>{_iso(t)}</time></trkpt>\n')
            n += 1
        f.write("  </trkseg></trk>\n")
    f.write("</gpx>\n")
    return n
