#!/usr/bin/env python3
"""Builds the pseudo-labelling benchmark's frames: N JPEGs made by repeating and resizing the sample
frames in data/frames (or a given directory with the same layout), plus a manifest.jsonl, and, when
SRC_DIR has a truth.jsonl, a truth.jsonl for the copies (each copy has its source frame's truth).

usage: pseudolabel_frames.py SRC_DIR OUT_DIR N [CITY,CITY...]   (only frames of these cities)
Env: SCALES (comma-separated size factors the frames cycle through, one factor per pass over the
     sample; default "1": the benchmark generator's own 160x96 frames, re-encoded).
"""
import json
import os
import sys

from PIL import Image


def sample_entries(src, cities=None):
    """The entries of SRC/manifest.jsonl, only those of `cities` (a "CITY,CITY" string) if given."""
    entries = [json.loads(l) for l in open(os.path.join(src, "manifest.jsonl")) if l.strip()]
    if cities:
        keep = set(cities.split(","))
        entries = [e for e in entries if e["city"] in keep]
    if not entries:
        sys.exit(f"{src}/manifest.jsonl lists no frames")
    return entries


def main():
    src, out, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    entries = sample_entries(src, sys.argv[4] if len(sys.argv) > 4 else None)
    # "1,2,4,0.75" gives sizes from 120x72 to 640x384 (one factor per pass over the sample: at
    # N=5000, 1320 frames each of the first three sizes and 1040 of 120x72).
    scales = [float(v) for v in os.environ.get("SCALES", "1").split(",")]
    os.makedirs(out, exist_ok=True)
    truth_src = os.path.join(src, "truth.jsonl")
    truth = {}
    if os.path.exists(truth_src):
        truth = {t["id"]: t for t in map(json.loads, filter(str.strip, open(truth_src)))}
    t_out = open(os.path.join(out, "truth.jsonl"), "w") if truth else None
    with open(os.path.join(out, "manifest.jsonl"), "w") as m:
        for i in range(n):
            e = entries[i % len(entries)]
            s = scales[(i // len(entries)) % len(scales)]
            with Image.open(os.path.join(src, e["path"])) as im:
                im = im.convert("RGB")
                if s != 1.0:
                    im = im.resize((int(im.width * s), int(im.height * s)), Image.BILINEAR)
                rel = f"{e['city']}/bench-{i:06d}.jpg"
                os.makedirs(os.path.join(out, e["city"]), exist_ok=True)
                im.save(os.path.join(out, rel), quality=90)
            rec = {k: v for k, v in e.items() if k in ("city", "lat", "lon", "speed", "command", "timestamp")}
            rec.update({"id": f"bench-{i:06d}", "path": rel})
            m.write(json.dumps(rec) + "\n")
            if t_out and e["id"] in truth:
                t_out.write(json.dumps({**truth[e["id"]], "id": rec["id"]}) + "\n")
    if t_out:
        t_out.close()


if __name__ == "__main__":
    main()
