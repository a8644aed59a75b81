"""`anyd_train.video_frames`: the video pixels the trainer reads for pseudo-labelled frames, which
``anyd pseudolabel`` must equal byte for byte (checked from the Rust side: ``cargo test -p
anyd-pseudolabel --test pixels video_frames``). Here: the formula on known colours, the table
against the matrices, and a clip of the sample data decoded at the model size."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyd_train import video_frames as vf  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
KR_KB = {"bt601": (0.299, 0.114), "bt709": (0.2126, 0.0722), "fcc": (0.30, 0.11), "smpte240m": (0.212, 0.087),
         "bt2020nc": (0.2627, 0.0593)}


def one(y: int, u: int, v: int, full: bool, matrix: str = "bt601") -> list[int]:
    planes = [np.full((1, 1), c, np.uint8) for c in (y, u, v)]
    return vf.frame_to_rgb(*planes, full, matrix, (1, 1))[0, 0].tolist()


def test_known_colours_at_both_ranges():
    assert one(16, 128, 128, False) == [0, 0, 0]
    assert one(235, 128, 128, False) == [255, 255, 255]
    assert one(0, 128, 128, True) == [0, 0, 0]
    assert one(255, 128, 128, True) == [255, 255, 255]
    assert one(81, 90, 240, False) == [254, 0, 0]  # BT.601 red, Y rounded from 81.48
    assert one(235, 255, 255, False) == [255, 102, 255]  # out of gamut: clipped, not wrapped


def test_the_table_is_the_matrices():
    for (matrix, full), coefficients in vf.CHROMA.items():
        kr, kb = KR_KB[matrix]
        kg = 1 - kr - kb
        exact = [2 * (1 - kr), 2 * (1 - kb), 2 * kb * (1 - kb) / kg, 2 * kr * (1 - kr) / kg]
        scale = 1.0 if full else 255 / 224
        for got, want in zip(coefficients, exact):
            assert abs(got - want * scale * 65536) <= 1, (matrix, full)
    assert vf.matrix_of("bt709") == "bt709" and vf.matrix_of("unknown") == "bt601"
    assert vf.matrix_of("bt2020c") == "bt2020nc"


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg (scripts/setup.sh)")
def test_a_sample_clip_at_the_model_size():
    clip = REPO / "data" / "videos" / "PIT-0.mp4"
    frames = vf.decode_clip(clip, (48, 80))
    assert frames.shape == (50, 3, 48, 80) and frames.dtype == np.uint8
    assert vf.probe(clip) == ("bt601", False)
    # Frames differ (a drive), and the picture is not flat.
    assert (frames[0] != frames[-1]).any() and frames[0].std() > 10
