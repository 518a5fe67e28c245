"""Frame selection, frame sources and endoscope-mask detection."""

import cv2
import numpy as np
import pytest
import torch

from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.recon import FrameSource, detect_endoscope_mask, select_frames
from endosfm3d.recon.source import read_mask


def test_select_frames_by_frames_and_seconds():
    assert select_frames(10) == list(range(10))
    assert select_frames(10, start=2, end=8, stride=2) == [2, 4, 6]
    assert select_frames(100, start="1s", end="2.5s", stride=5, fps=20.0) == [
        20,
        25,
        30,
        35,
        40,
        45,
    ]
    assert select_frames(10, start=-3) == [7, 8, 9]
    with pytest.raises(ValueError, match="frame rate is unknown"):
        select_frames(10, start="1s")
    with pytest.raises(ValueError, match="select no frames of the 10"):
        select_frames(10, start=12)
    with pytest.raises(ValueError, match="stride must be >= 1"):
        select_frames(10, stride=0)
    with pytest.raises(ValueError, match="whole numbers"):
        select_frames(10, start=1.5)


def _scope_frames(n: int = 8, h: int = 60, w: int = 80, radius: float = 26.0, seed: int = 0):
    """Frames of moving texture inside a disc, black outside; a dark blob sits in the centre."""
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    r = ((u - 41.0) ** 2 + (v - 29.0) ** 2).sqrt()
    disc = r < radius
    frames = []
    for _ in range(n):
        texture = 0.3 + 0.6 * torch.rand(3, h, w, generator=g)
        frames.append(torch.where(disc & (r > 4.0), texture, torch.zeros_like(texture)))
    return frames, disc


def test_mask_detection_finds_the_disc_and_fills_the_dark_lumen():
    frames, disc = _scope_frames()
    mask = detect_endoscope_mask(iter(frames), margin=0.0)
    assert torch.equal(mask, disc)
    eroded = detect_endoscope_mask(frames, margin=0.05)
    assert not (eroded & ~disc).any() and eroded.sum() < disc.sum() and eroded[29, 41]


def test_mask_detection_without_borders_keeps_the_whole_image():
    frames = [0.2 + 0.5 * torch.rand(3, 30, 40) for _ in range(3)]
    assert detect_endoscope_mask(frames).all()
    assert detect_endoscope_mask([torch.zeros(3, 30, 40)]).all()


def test_read_mask(tmp_path):
    image = np.zeros((6, 8), np.uint8)
    image[2:4, 3:6] = 255
    cv2.imwrite(str(tmp_path / "m.png"), image)
    assert torch.equal(read_mask(tmp_path / "m.png"), torch.from_numpy(image > 0))
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_mask(tmp_path / "nope.png")


def test_folder_source_reads_frames_in_natural_order(tmp_path):
    for i in (10, 2, 1):
        cv2.imwrite(str(tmp_path / f"frame{i}.png"), np.full((4, 6, 3), 10 * i, np.uint8))
    source = FrameSource(tmp_path, fps=25)
    assert len(source) == 3 and source.native_size == (4, 6) and source.fps == 25.0
    assert [round(float(source[i][0, 0, 0]) * 255) for i in range(3)] == [10, 20, 100]
    assert source.timestamp(2) == pytest.approx(0.08)
    cv2.imwrite(str(tmp_path / "frame11.png"), np.zeros((5, 6, 3), np.uint8))
    with pytest.raises(DatasetLayoutError, match=r"frame 3 .* is \(5, 6\), the first is \(4, 6\)"):
        FrameSource(tmp_path)[3]
