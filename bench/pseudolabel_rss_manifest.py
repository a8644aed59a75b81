#!/usr/bin/env python3
"""Writes an N-line pseudo-labelling manifest that reuses the sample JPEGs of data/frames by path.

Ids are what the pipeline requires to be unique (`frames::work_order` refuses a repeated id; paths
may repeat, and every item is read and decoded from its file again: nothing is cached by path), so
line i gets id `rss-{i:07d}` and the path of sample frame i mod (number of sample frames).

usage: pseudolabel_rss_manifest.py FRAMES_DIR OUT_MANIFEST N [CITY,CITY...]   (only these cities)

Paths are written relative to OUT_MANIFEST's directory (the manifest's base), as the pipeline
resolves them.
"""
import json
import os
import sys

from pseudolabel_frames import sample_entries  # same folder: on sys.path when run as a script


def main():
    src, out, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    entries = sample_entries(src, sys.argv[4] if len(sys.argv) > 4 else None)
    base = os.path.dirname(os.path.abspath(out))
    rel_src = os.path.relpath(os.path.abspath(src), base)
    fields = ("city", "lat", "lon", "speed", "command", "timestamp")
    with open(out + ".tmp", "w") as m:
        for i in range(n):
            e = entries[i % len(entries)]
            rec = {"id": f"rss-{i:07d}", "path": os.path.join(rel_src, e["path"])}
            rec.update({k: e[k] for k in fields if k in e})
            m.write(json.dumps(rec) + "\n")
    os.replace(out + ".tmp", out)


if __name__ == "__main__":
    main()
