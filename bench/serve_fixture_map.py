#!/usr/bin/env python3
"""Writes the pseudo-labeller's fixture region map with a real content hash (the fixture file
records a placeholder, which `anyd serve` rightly refuses), so bench/serve.sh can run on the tiny
fixture ensemble when data/models/ has no real models yet.

Mirrors `RegionMap::seal` (regions/src/map.rs): degrees rounded to 7 decimals and inertia to 3
(half away from zero), then sha256 over the compact JSON with `content_hash` empty, fields in the
file's (= the Rust struct's) order. Usage: serve_fixture_map.py IN OUT
"""
import hashlib
import json
import math
import sys


def rnd(v, d):
    s = 10.0 ** d
    r = math.copysign(math.floor(abs(v) * s + 0.5), v) / s
    return 0.0 if r == 0 else r


def main(src, dst):
    m = json.load(open(src))
    for c in m["cities"]:
        for k in ("west", "south", "east", "north"):
            c["extent"][k] = rnd(c["extent"][k], 7)
        for k in ("lat", "lon"):
            c["origin"][k] = rnd(c["origin"][k], 7)
        c["inertia"] = rnd(float(c["inertia"]), 3)
        for r in c["regions"]:
            for k in ("lat", "lon"):
                r["centroid"][k] = rnd(r["centroid"][k], 7)
    m["content_hash"] = ""
    canonical = json.dumps(m, separators=(",", ":"), ensure_ascii=False).encode()
    m["content_hash"] = "sha256:" + hashlib.sha256(canonical).hexdigest()
    with open(dst, "w") as f:
        f.write(json.dumps(m, indent=2) + "\n")


if __name__ == "__main__":
    main(*sys.argv[1:3])
