"""Video frames as the models see them: the reference of ``anyd pseudolabel``'s video pixels
(``pseudolabel/src/pixels/yuv.rs``, ``pseudolabel/src/video.rs``), byte for byte
(``cargo test -p anyd-pseudolabel --test pixels video``).

ffmpeg decodes a clip to planar YUV 4:2:0 as Y4M (``-pix_fmt yuv420p``, or ``yuvj420p`` for a
full-range clip: what H.264 and HEVC decoders make, so nothing is converted; other formats are
converted by swscale with its ``bitexact`` flags). Each plane is resized to the model input with
PIL's bilinear (mode ``L``: the same resampling as the training frames' RGB), and only then
converted to RGB, with integers (16 fractional bits; ``>>`` rounds down, clip to 0..255)::

    y = (Y - y0) * cy + 2**15;  u = U - 128;  v = V - 128
    R = (y + crv * v) >> 16;  G = (y - cgu * u - cgv * v) >> 16;  B = (y + cbu * u) >> 16

Limited ("TV") range: ``y0 = 16``, ``cy = 76309`` (255/219 * 2**16) and ffmpeg's chroma
coefficients (its ``ff_yuv2rgb_coeffs``: the matrix's entries * 255/224 * 2**16); full range
(``yuvj``, or Y4M's ``XCOLORRANGE=FULL``): ``y0 = 0``, ``cy = 2**16`` and those * 224/255. The
matrix is the clip's (ffprobe's ``color_space``, as ffmpeg's own conversion chooses it): BT.709,
FCC, SMPTE 240M, BT.2020, else BT.601. A small frame, whose luma is less than
``CHROMA_ENLARGED_BELOW`` (4) times the model input's width or height, has its chroma planes
enlarged to the luma's size with PIL's bicubic first (resized straight to about their own size,
their hard colour edges would not be filtered at all, unlike the interpolated chroma decoders
and JPEG give the training frames). Converting a few thousand resized pixels instead of every
full-size one is what lets ``anyd pseudolabel`` keep up with the decoder; it differs from
converting first and resizing the RGB only by rounding and clipping (±1-2 levels).

numpy and PIL only (no torch), so tests and tools can import it on their own.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Iterator

import numpy as np
from PIL import Image

from .data import DataError

# (crv, cbu, cgu, cgv), 16 fractional bits, per matrix; limited range first, then full range.
CHROMA = {
    ("bt601", False): (104597, 132201, 25675, 53279),
    ("bt709", False): (117489, 138438, 13975, 34925),
    ("fcc", False): (104448, 132798, 24759, 53109),
    ("smpte240m", False): (117579, 136230, 16907, 35559),
    ("bt2020nc", False): (110013, 140363, 12277, 42626),
    ("bt601", True): (91881, 116130, 22554, 46802),
    ("bt709", True): (103206, 121608, 12276, 30679),
    ("fcc", True): (91750, 116654, 21749, 46653),
    ("smpte240m", True): (103285, 119669, 14852, 31236),
    ("bt2020nc", True): (96639, 123299, 10785, 37444),
}
# (y0, cy) per range (True: full).
LUMA = {False: (16, 76309), True: (0, 1 << 16)}
SWS_FLAGS = "bitexact+accurate_rnd+full_chroma_int"
CHROMA_ENLARGED_BELOW = 4


def matrix_of(color_space: str) -> str:
    """The matrix of a clip whose ffprobe ``color_space`` is this (BT.601 for any other name)."""
    name = color_space.strip()
    if name in ("bt2020nc", "bt2020c"):
        return "bt2020nc"
    return name if name in ("bt709", "fcc", "smpte240m") else "bt601"


def _ffmpeg() -> str:
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise DataError("ffmpeg not found on PATH: install it (scripts/setup.sh)")
    return ffmpeg


def probe(path: str | Path) -> tuple[str, bool]:
    """(matrix, full-range pixel format) of a clip's first video stream."""
    ffprobe = _ffmpeg().replace("ffmpeg", "ffprobe")
    out = subprocess.run([ffprobe, "-v", "error", "-select_streams", "v:0", "-show_entries",
                          "stream=pix_fmt,color_space", "-of", "default=noprint_wrappers=1", str(path)],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise DataError(f"clip {path} cannot be read: {out.stderr.strip()}")
    fields = dict(line.split("=", 1) for line in out.stdout.splitlines() if "=" in line)
    return matrix_of(fields.get("color_space", "")), fields.get("pix_fmt", "").startswith("yuvj")


def y4m_frames(data: bytes) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, bool]]:
    """The (Y, U, V, full range) of each frame of a Y4M stream of 8-bit 4:2:0 frames."""
    end = data.find(b"\n")
    header = data[:end].decode("ascii", "replace").split(" ")
    if end < 0 or header[0] != "YUV4MPEG2":
        raise DataError(f"ffmpeg wrote no Y4M stream header: {data[:80]!r}")
    fields = {t[:1]: t[1:] for t in header[1:] if t}
    w, h = int(fields["W"]), int(fields["H"])
    if fields.get("C", "420") not in ("420", "420jpeg", "420mpeg2", "420paldv"):
        raise DataError(f"ffmpeg wrote {fields['C']} frames, not 8-bit 4:2:0")
    full = "XCOLORRANGE=FULL" in header
    cw, ch = (w + 1) // 2, (h + 1) // 2
    size = w * h + 2 * cw * ch
    at = end + 1
    while at < len(data):
        at = data.index(b"\n", at) + 1  # the FRAME line
        planes = np.frombuffer(data, np.uint8, size, at)
        at += size
        yield (planes[:w * h].reshape(h, w), planes[w * h:w * h + cw * ch].reshape(ch, cw),
               planes[w * h + cw * ch:].reshape(ch, cw), full)


def resize_plane(plane: np.ndarray, size: tuple[int, int], enlarge_to: tuple[int, int] | None = None) -> np.ndarray:
    """One plane resized to ``size`` = (H, W) with PIL's bilinear, as int64; enlarged to
    ``enlarge_to`` = (h, w) with PIL's bicubic first when given."""
    im = Image.fromarray(np.ascontiguousarray(plane), "L")
    if enlarge_to is not None and im.size != (enlarge_to[1], enlarge_to[0]):
        im = im.resize((enlarge_to[1], enlarge_to[0]), Image.BICUBIC)
    if im.size != (size[1], size[0]):
        im = im.resize((size[1], size[0]), Image.BILINEAR)
    return np.asarray(im).astype(np.int64)


def frame_to_rgb(y: np.ndarray, u: np.ndarray, v: np.ndarray, full_range: bool, matrix: str,
                 size: tuple[int, int]) -> np.ndarray:
    """One frame's planes → uint8 [H, W, 3] RGB at the model's ``size`` = (H, W)."""
    crv, cbu, cgu, cgv = CHROMA[(matrix, full_range)]
    y0, cy = LUMA[full_range]
    small = y.shape[1] < CHROMA_ENLARGED_BELOW * size[1] or y.shape[0] < CHROMA_ENLARGED_BELOW * size[0]
    enlarge_to = y.shape if small else None
    luma = (resize_plane(y, size) - y0) * cy + (1 << 15)
    cb, cr = resize_plane(u, size, enlarge_to) - 128, resize_plane(v, size, enlarge_to) - 128
    rgb = np.stack([luma + crv * cr, luma - cgu * cb - cgv * cr, luma + cbu * cb], -1) >> 16
    return np.clip(rgb, 0, 255).astype(np.uint8)


def decode_clip(path: str | Path, size: tuple[int, int]) -> np.ndarray:
    """Every frame of a clip as uint8 [F, 3, H, W] at the model's input size ``size`` = (H, W):
    the pixels ``anyd pseudolabel`` feeds its models for the same frames."""
    matrix, full_format = probe(path)
    raw = subprocess.run([_ffmpeg(), "-v", "error", "-nostdin", "-i", str(path), "-sws_flags", SWS_FLAGS,
                          "-pix_fmt", "yuvj420p" if full_format else "yuv420p", "-f", "yuv4mpegpipe", "-"],
                         capture_output=True)
    if raw.returncode != 0:
        raise DataError(f"clip {path} cannot be decoded: {raw.stderr.decode(errors='replace').strip()}")
    frames = [frame_to_rgb(y, u, v, full, matrix, size) for y, u, v, full in y4m_frames(raw.stdout)]
    if not frames:
        return np.empty((0, 3, *size), np.uint8)
    return np.stack(frames).transpose(0, 3, 1, 2).copy()
