#!/usr/bin/env python3
"""The benchmark's Python peer: a straightforward pseudo-labelling pipeline doing the same work as
`anyd pseudolabel run` (read, decode, resize, three-model ensemble, statistics, JSONL out) with
PIL + numpy + onnxruntime, one batch at a time. Prints one JSON line with frames/s.

usage: pseudolabel_py.py --manifest M --ensemble ensemble.toml --regions regions.json --out labels.jsonl
       [--batch-size 32] [--threads 2] [--draft]

--draft does what `anyd pseudolabel run --jpeg-decoding draft` does: PIL's Image.draft("RGB",
size) before convert, so libjpeg shrinks large JPEGs while decoding.
"""
import argparse
import json
import math
import os
import time
import tomllib

import numpy as np
import onnxruntime as ort
from PIL import Image

COMMANDS = ["left", "forward", "right"]
R = 6371008.8


def region_of(rmap, city_by_code, e):
    """Nearest top-level centroid in the city's local projection (GPS), else the city's origin."""
    city = city_by_code[e["city"]]
    lat0, lon0 = city["origin"]["lat"], city["origin"]["lon"]
    lat, lon = e.get("lat", lat0), e.get("lon", lon0)
    x = R * math.radians(lon - lon0) * math.cos(math.radians(lat0))
    y = R * math.radians(lat - lat0)
    best = None
    for reg in city["regions"]:
        if reg.get("parent"):
            continue
        rx = R * math.radians(reg["centroid"]["lon"] - lon0) * math.cos(math.radians(lat0))
        ry = R * math.radians(reg["centroid"]["lat"] - lat0)
        d = (x - rx) ** 2 + (y - ry) ** 2
        if best is None or d < best[0]:
            best = (d, reg["id"])
    return rmap["vocabulary"].index(best[1])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--manifest", required=True)
    p.add_argument("--ensemble", required=True)
    p.add_argument("--regions", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--default-speed", type=float, default=8.0)
    p.add_argument("--draft", action="store_true", help="PIL Image.draft before convert")
    a = p.parse_args()

    start = time.perf_counter()
    ens = tomllib.loads(open(a.ensemble).read())
    base = os.path.dirname(a.ensemble)
    sessions = []
    for m in ens["members"]:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = a.threads
        sessions.append(ort.InferenceSession(os.path.join(base, m), opts, providers=["CPUExecutionProvider"]))
    meta = sessions[0].get_modelmeta().custom_metadata_map
    h, w = json.loads(meta["anyd.input_size"])
    one_branch = len(sessions[0].get_outputs()[0].shape) == 3
    rmap = json.load(open(a.regions))
    city_by_code = {c["code"]: c for c in rmap["cities"]}
    mdir = os.path.dirname(a.manifest)
    entries = [json.loads(l) for l in open(a.manifest) if l.strip()]

    frames = 0
    with open(a.out, "w") as out:
        for b in range(0, len(entries), a.batch_size):
            batch = entries[b : b + a.batch_size]
            imgs = []
            for e in batch:
                with Image.open(os.path.join(mdir, e["path"])) as im:
                    if a.draft:
                        im.draft("RGB", (w, h))
                    im = im.convert("RGB").resize((w, h), Image.BILINEAR)
                    imgs.append(np.asarray(im, dtype=np.float32).transpose(2, 0, 1) / 255.0)
            image = np.stack(imgs)
            n = len(batch)
            speed = np.array([e.get("speed", a.default_speed) for e in batch], np.float32)
            region = np.array([region_of(rmap, city_by_code, e) for e in batch], np.int64)
            outs = []
            for s in sessions:
                if one_branch:
                    per = []
                    for c in range(3):
                        cmd = np.zeros((n, 3), np.float32)
                        cmd[:, c] = 1
                        per.append(s.run(["waypoints"], {"image": image, "command": cmd, "speed": speed, "region": region})[0])
                    outs.append(np.stack(per, axis=1))
                else:
                    cmd = np.tile(np.array([0, 1, 0], np.float32), (n, 1))
                    outs.append(s.run(["waypoints"], {"image": image, "command": cmd, "speed": speed, "region": region})[0])
            outs = np.stack(outs)  # [M,N,3,5,2]
            mean = outs.mean(0)
            var = outs.var(0).sum(-1)  # [N,3,5]
            for i, e in enumerate(batch):
                for c, cmd in enumerate(COMMANDS):
                    out.write(json.dumps({
                        "id": e["id"], "city": e["city"], "command": cmd, "region_index": int(region[i]),
                        "speed": float(speed[i]), "waypoints": mean[i, c].tolist(), "variance": var[i, c].tolist(),
                        "score": float(var[i, c].mean()), "max_variance": float(var[i, c].max()),
                    }) + "\n")
            frames += n
    secs = time.perf_counter() - start
    # What onnxruntime ran with (reported, not tuned: spinning and the graph level are its defaults).
    so = sessions[0].get_session_options()
    try:
        spin = so.get_session_config_entry("session.intra_op.allow_spinning")
    except Exception:  # not set: onnxruntime's default, spinning on
        spin = "on (default)"
    setting = (f"members in turn, intra-op threads {so.intra_op_num_threads}, spinning {spin}, "
               f"graph optimisation {so.graph_optimization_level.name}, execution mode {so.execution_mode.name}")
    print(json.dumps({"frames": frames, "seconds": secs, "frames_per_s": frames / secs, "batch_size": a.batch_size,
                      "threads": a.threads, "ort": setting}))


if __name__ == "__main__":
    main()
