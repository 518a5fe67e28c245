"""Any folder of frames or a video file: no ground truth, intrinsics given or guessed.

``path`` is either a folder of ``.png`` / ``.jpg`` / ``.jpeg`` frames, sorted naturally
(``frame2`` before ``frame10``), or a video file read with ``cv2.VideoCapture``. Video
frames are decoded lazily by index: sequential reads continue the stream, other indices
seek, and only the last ``cache_size`` decoded frames are kept, so memory stays bounded
whatever the video length.

Intrinsics: ``intrinsics=(fx, fy, cx, cy)`` in pixels of the frames (continuous pixel
coordinates), or normalised by the frame size with ``intrinsics_normalized=True``
(fx, cx times W; fy, cy times H). Without them the guess is ``fx = fy = 0.8 W`` with the
principal point at the image centre, a wide-angle endoscope's order of magnitude; use a
model that predicts K, or calibrate, when metric geometry matters.
"""

from __future__ import annotations

import logging
import os
import re
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from endosfm3d.data.base import (
    DatasetLayoutError,
    FrameSequenceDataset,
    SfMDataModule,
    read_image,
    resize_image,
)
from endosfm3d.geometry.camera import make_intrinsics

log = logging.getLogger(__name__)

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_FOCAL_FRACTION = 0.8


class VideoFrames:
    """Random access to the frames of a video with a small LRU cache.

    Args:
        path: video file.
        cache_size: decoded frames kept in memory.
    """

    def __init__(self, path: str | os.PathLike, cache_size: int = 8):
        self.path = Path(path)
        self.cache_size = cache_size
        self._capture = None
        self._next_index = 0
        self._cache: OrderedDict[int, Tensor] = OrderedDict()
        capture = self._open()
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        if count <= 0:
            count = 0
            while capture.grab():
                count += 1
            self._release()
        self.num_frames = count
        if count == 0:
            raise DatasetLayoutError(f"video {self.path} has no frames")

    def _open(self):
        if self._capture is None:
            capture = cv2.VideoCapture(str(self.path))
            if not capture.isOpened():
                raise DatasetLayoutError(
                    f"cannot open video {self.path} (unreadable or unsupported codec)"
                )
            self._capture, self._next_index = capture, 0
        return self._capture

    def _release(self):
        if self._capture is not None:
            self._capture.release()
        self._capture = None

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, index: int) -> Tensor:
        """Frame ``index`` as float RGB (3, H, W) in [0, 1]."""
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        capture = self._open()
        if index != self._next_index:
            capture.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, frame = capture.read()
        if not ok:
            self._release()
            raise DatasetLayoutError(
                f"cannot decode frame {index} of video {self.path} ({self.num_frames} frames)"
            )
        self._next_index = index + 1
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
        self._cache[index] = image
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return image

    def __getstate__(self):
        # A VideoCapture cannot cross into DataLoader workers; each worker reopens the file.
        state = self.__dict__.copy()
        state.update(_capture=None, _next_index=0, _cache=OrderedDict())
        return state


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_frames(folder: Path) -> list[Path]:
    """Image files of ``folder`` in natural order."""
    frames = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in FRAME_SUFFIXES]
    if not frames:
        raise DatasetLayoutError(f"no frames ({', '.join(FRAME_SUFFIXES)}) in {folder}")
    return sorted(frames, key=lambda p: natural_key(p.name))


def folder_intrinsics(
    height: int, width: int, intrinsics: Sequence[float] | None = None, normalized: bool = False
) -> Tensor:
    """K (3, 3) for frames of ``height x width`` from user values or the default guess."""
    if intrinsics is None:
        focal = DEFAULT_FOCAL_FRACTION * width
        values = [focal, focal, width / 2, height / 2]
    else:
        values = [float(v) for v in intrinsics]
        if len(values) != 4:
            raise ValueError(f"intrinsics must be (fx, fy, cx, cy), got {list(intrinsics)}")
        if normalized:
            values = [values[0] * width, values[1] * height, values[2] * width, values[3] * height]
    return make_intrinsics(*torch.tensor(values, dtype=torch.float32))


class FrameReader:
    """Frames of a folder of images (natural order) or of a video file, by position.

    Every frame must have the size of the first; another size is an error naming the frame.

    Args:
        path: folder of frames or video file.
        cache_size: decoded video frames kept in memory.

    Attributes:
        native_size: (H, W) of the frames.
    """

    def __init__(self, path: str | os.PathLike, cache_size: int = 8):
        self.path = Path(path)
        if self.path.is_dir():
            self.files = list_frames(self.path)
            self.video = None
        elif self.path.is_file():
            self.files = None
            self.video = VideoFrames(self.path, cache_size)
        else:
            raise DatasetLayoutError(f"{self.path} is neither a folder of frames nor a video file")
        self.native_size = tuple(self._decode(0).shape[-2:])

    def __len__(self) -> int:
        return len(self.files) if self.video is None else len(self.video)

    def _decode(self, position: int) -> Tensor:
        return read_image(self.files[position]) if self.video is None else self.video[position]

    def describe(self, position: int) -> str:
        """The frame at ``position`` for messages: its file, or its index in the video."""
        if self.video is None:
            return f"frame {position} ({self.files[position]})"
        return f"frame {position} of video {self.path}"

    def __getitem__(self, position: int) -> Tensor:
        """Frame ``position`` as float RGB (3, H, W) in [0, 1]."""
        image = self._decode(position)
        if tuple(image.shape[-2:]) != self.native_size:
            raise DatasetLayoutError(
                f"{self.describe(position)} is {tuple(image.shape[-2:])}, the first is "
                f"{self.native_size}"
            )
        return image


class FolderDataset(FrameSequenceDataset):
    """Samples of consecutive frames of a frame folder or a video.

    Args:
        path: folder of frames or video file.
        height, width, frame_ids, num_scales, augment: see :class:`FrameSequenceDataset`.
        intrinsics: (fx, fy, cx, cy), or None for the default guess (see module docs).
        intrinsics_normalized: ``intrinsics`` are fractions of the frame size.
        cache_size: decoded video frames kept in memory.
        **kwargs: ``flip_prob`` and ``jitter`` of :class:`FrameSequenceDataset`.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        height: int = 256,
        width: int = 320,
        frame_ids: Sequence[int] = (0, -1, 1),
        num_scales: int = 4,
        augment: bool = False,
        intrinsics: Sequence[float] | None = None,
        intrinsics_normalized: bool = False,
        cache_size: int = 8,
        **kwargs,
    ):
        super().__init__(height, width, frame_ids, num_scales, augment, **kwargs)
        self.reader = FrameReader(path, cache_size)
        self.path = self.reader.path
        num_frames = len(self.reader)
        self.offset_range = (-min(self.frame_ids), num_frames - max(self.frame_ids))
        if self.offset_range[1] <= self.offset_range[0]:
            raise DatasetLayoutError(
                f"{self.path} has {num_frames} frames, too few for frame ids {list(self.frame_ids)}"
            )
        height_native, width_native = self.reader.native_size
        if intrinsics is None:
            log.warning(
                "%s: no intrinsics given, guessing fx = fy = %.1f W, principal point at the centre",
                self.path,
                DEFAULT_FOCAL_FRACTION,
            )
        self.K = folder_intrinsics(height_native, width_native, intrinsics, intrinsics_normalized)
        self.native_size = (height_native, width_native)

    def __len__(self) -> int:
        return self.offset_range[1] - self.offset_range[0]

    def load_color(self, index: int, offset: int) -> Tensor:
        return self.reader[self.offset_range[0] + index + offset]

    def native_intrinsics(self, index: int) -> Tensor:
        return self.K


class FolderDataModule(SfMDataModule):
    """One folder or video serving every split (there is no ground truth to hold out).

    Args:
        path: folder of frames or video file.
        intrinsics, intrinsics_normalized, cache_size: see :class:`FolderDataset`.
        **kwargs: the arguments every dataset shares (sample size, frame ids, augmentation,
            batch sizes), see :class:`SfMDataModule`; ``test_frame_ids`` are the frame ids
            of test / prediction samples.
    """

    def __init__(
        self,
        path: str,
        intrinsics: Sequence[float] | None = None,
        intrinsics_normalized: bool = False,
        cache_size: int = 8,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.path = path
        self.intrinsics = None if intrinsics is None else tuple(intrinsics)
        self.intrinsics_normalized = intrinsics_normalized
        self.cache_size = cache_size

    def camera_videos(self, max_frames: int = 60) -> dict[int, list[Tensor]]:
        """The video as camera 0's only clip, for self-calibration rounds: at most
        ``max_frames`` consecutive frames from its middle, at the sample size."""
        reader = FrameReader(self.path, self.cache_size)
        count = min(len(reader), max_frames)
        first = (len(reader) - count) // 2
        frames = [
            resize_image(reader[i], self.height, self.width) for i in range(first, first + count)
        ]
        return {0: [torch.stack(frames)]}

    def make_dataset(self, split: str) -> FolderDataset:
        return FolderDataset(
            self.path,
            intrinsics=self.intrinsics,
            intrinsics_normalized=self.intrinsics_normalized,
            cache_size=self.cache_size,
            **self.sample_arguments(split),
        )
