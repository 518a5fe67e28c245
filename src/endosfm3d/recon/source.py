"""Input frames for reconstruction: a video or a folder of frames, a time range, a mask.

Frames are read one at a time (by :class:`endosfm3d.data.folder.FrameReader`; a video
keeps only a few decoded frames), so memory does not grow with the video length.

The endoscope mask marks the pixels that show tissue: the circular (or octagonal) image
of the scope inside black borders. :func:`detect_endoscope_mask` takes the temporal
maximum of the brightness over frames spread across the selection (tissue moves, the
border stays black), thresholds it, keeps the largest bright connected region, fills its
holes (a dark lumen seen in every frame is inside the scope's field of view) and erodes it
by a small margin to drop the dim rim.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from endosfm3d.data.folder import FrameReader

log = logging.getLogger(__name__)

MASK_SAMPLES = 32


class FrameSource(FrameReader):
    """Frames of a video file or a folder of images, by index, with their frame rate.

    Args:
        path: video file or folder of ``.png`` / ``.jpg`` frames (natural order).
        fps: frame rate; read from the video when None (folders have none unless given).
        cache_size: decoded video frames kept in memory.

    Attributes:
        fps: frames per second, or None when unknown.
        native_size: (H, W) of the frames.
    """

    def __init__(self, path: str | os.PathLike, fps: float | None = None, cache_size: int = 4):
        if not Path(path).exists():
            raise FileNotFoundError(f"input {Path(path)} does not exist")
        super().__init__(path, cache_size)
        if self.video is not None and fps is None:
            capture = cv2.VideoCapture(str(self.path))
            fps = capture.get(cv2.CAP_PROP_FPS) or None
            capture.release()
        self.fps = float(fps) if fps else None

    def timestamp(self, index: int) -> float:
        """Seconds from the start when the frame rate is known, else the frame index."""
        return index / self.fps if self.fps else float(index)


def _to_frame(value: int | float | str | None, fps: float | None, name: str) -> int | None:
    """A frame number from an int (frames) or a string ending in "s" (seconds)."""
    if value is None:
        return None
    if isinstance(value, str) and value.strip().endswith("s"):
        if not fps:
            raise ValueError(
                f"{name}={value!r} is in seconds but the frame rate is unknown; give fps="
            )
        return int(math.floor(float(value.strip()[:-1]) * fps + 1e-9))
    number = float(value)
    if number != int(number):
        raise ValueError(
            f"{name}={value!r}: frames must be whole numbers; write seconds as '{value}s'"
        )
    return int(number)


def select_frames(
    num_frames: int,
    start: int | str | None = None,
    end: int | str | None = None,
    stride: int = 1,
    fps: float | None = None,
) -> list[int]:
    """Frame indices ``start, start + stride, ...`` before ``end`` (exclusive).

    Args:
        num_frames: frames in the source.
        start, end: frame numbers (int) or times in seconds ("2.5s"); negative frame
            numbers count from the end, None means the first / past the last frame.
        stride: keep every ``stride``-th frame.
        fps: frame rate for times in seconds.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    first = _to_frame(start, fps, "start")
    last = _to_frame(end, fps, "end")
    indices = list(range(num_frames))[slice(first, last, stride)]
    if not indices:
        raise ValueError(
            f"start={start!r}, end={end!r}, stride={stride} select no frames of the "
            f"{num_frames} in the input"
        )
    return indices


def detect_endoscope_mask(
    frames: Iterable[Tensor],
    threshold: float = 0.08,
    margin: float = 0.01,
    min_fraction: float = 0.1,
) -> Tensor:
    """The scope's field of view (H, W) bool from a few frames (see the module docs).

    Args:
        frames: (3, H, W) images in [0, 1], spread over the video (consumed one at a time).
        threshold: temporal-max brightness above which a pixel shows tissue.
        margin: erosion of the region, as a fraction of the shorter image side.
        min_fraction: a region smaller than this fraction of the image is not trusted and
            the whole image is used instead (with a warning).
    """
    brightness = None
    for frame in frames:
        current = frame.mean(0)
        brightness = current if brightness is None else torch.maximum(brightness, current)
    if brightness is None:
        raise ValueError("detect_endoscope_mask needs at least one frame")
    brightness = brightness.numpy()
    height, width = brightness.shape
    bright = (brightness > threshold).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(bright, connectivity=8)
    if count <= 1:
        log.warning("no bright region found for the endoscope mask; using the whole image")
        return torch.ones(height, width, dtype=torch.bool)
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = labels == largest
    # holes: dark components of the complement that do not touch the image border
    count, labels = cv2.connectedComponents((~region).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    region |= ~np.isin(labels, border) & (labels > 0)
    radius = int(round(margin * min(height, width)))
    if radius > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        # cv2's default erosion border counts as inside: a region reaching the image edge
        # (no black border on that side) is not eroded there
        region = cv2.erode(region.astype(np.uint8), kernel).astype(bool)
    if region.mean() < min_fraction:
        log.warning(
            "endoscope mask covers only %.1f%% of the image; using the whole image",
            100 * region.mean(),
        )
        return torch.ones(height, width, dtype=torch.bool)
    return torch.from_numpy(region)


def read_mask(path: str | os.PathLike) -> Tensor:
    """A user mask (H, W) bool from an image file: pixels brighter than 127 are valid."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"cannot read mask image {path} (missing or corrupt)")
    return torch.from_numpy(image > 127)
