#!/usr/bin/env python3
"""Copies the frames of a manifest as lossless PNGs, decoded by PIL the way training does
(``anyd_train.data._decode``), so both evaluations then read identical pixels.

usage: eval_parity_pixels.py MANIFEST OUT_DIR [HxW]

Without HxW the PNGs keep the source size (both sides still resize: isolates the resize); with the
model's input size (48x80) they are resized by PIL bilinear as for training (neither side resizes:
isolates ONNX Runtime and the metric definitions). Writes OUT_DIR/manifest.jsonl with the same ids
and fields, paths pointing at the PNGs.
"""
import json
import os
import sys
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "training"))
from anyd_train.data import _decode  # noqa: E402


def main():
    manifest, out = Path(sys.argv[1]), Path(sys.argv[2])
    size = tuple(int(v) for v in sys.argv[3].split("x")) if len(sys.argv) > 3 else None
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "manifest.jsonl.tmp", "w") as m:
        for line in open(manifest):
            if not line.strip():
                continue
            rec = json.loads(line)
            src = manifest.parent / rec["path"]
            if size is None:
                with Image.open(src) as im:
                    pixels = np.asarray(im.convert("RGB"))
            else:
                pixels = _decode(src, size, f"frame {rec['id']!r}").transpose(1, 2, 0)
            rel = os.path.splitext(rec["path"])[0] + ".png"
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(pixels).save(out / rel)
            rec["path"] = rel
            m.write(json.dumps(rec) + "\n")
    os.replace(out / "manifest.jsonl.tmp", out / "manifest.jsonl")


if __name__ == "__main__":
    main()
