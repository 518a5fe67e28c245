"""What every dataset shares: sample assembly, resizing with K, augmentation, DataModule.

A dataset subclasses :class:`FrameSequenceDataset` and implements four loaders for its
on-disk layout; this module turns them into the sample dict of :mod:`endosfm3d.batch`.
"""

from __future__ import annotations

import logging
import os
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import DataLoader, Dataset
from torchvision.transforms import ColorJitter

from endosfm3d import batch as keys
from endosfm3d.geometry.camera import intrinsics_pyramid, scale_intrinsics
from endosfm3d.metrics.depth import GT_MAX_DEPTH, GT_MIN_DEPTH

log = logging.getLogger(__name__)

# diag(-1, 1, 1, 1): mirrors x in a camera frame; a flipped pose is FLIP @ T @ FLIP.
_FLIP = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))


class DatasetLayoutError(FileNotFoundError):
    """The files on disk do not match the layout a dataset expects."""


def folder_contents(folder: str | os.PathLike, limit: int = 12) -> str:
    """What ``folder`` holds, files and folders, for error messages: the first ``limit``
    names in sorted order, then how many more; ``nothing`` for an empty folder."""
    names = sorted(os.listdir(folder))
    if not names:
        return "nothing"
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return f"{names[:limit]}{more}"


def read_image(path) -> Tensor:
    """Read an 8-bit colour image as float RGB (3, H, W) in [0, 1]; errors name the file."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetLayoutError(f"cannot read image {path} (missing or corrupt)")
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0


def read_uint16_image(path, what: str, expected: str, hint: str = "") -> np.ndarray:
    """A single-channel 16-bit image (a depth map) as stored, (H, W) uint16.

    Args:
        path: the file.
        what: what it is, named in the errors ("C3VD depth").
        expected: what it should be ("a single-channel 16-bit TIFF").
        hint: appended to the error for another dtype or shape.

    Raises:
        DatasetLayoutError: the file cannot be read, or is not single-channel 16-bit.
    """
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetLayoutError(f"cannot read {what} {path} (missing or corrupt)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetLayoutError(
            f"{what} {path} should be {expected}, got dtype {raw.dtype} shape {raw.shape}{hint}"
        )
    return raw


def resize_image(image: Tensor, height: int, width: int) -> Tensor:
    """Area-averaged down- / bilinear up-sampling of a (C, h, w) image."""
    if image.shape[-2:] == (height, width):
        return image
    mode = "area" if image.shape[-2] > height else "bilinear"
    kwargs = {} if mode == "area" else {"align_corners": False}
    return F.interpolate(image[None], size=(height, width), mode=mode, **kwargs)[0]


def resize_depth(depth: Tensor, height: int, width: int) -> Tensor:
    """Nearest-neighbour resize of (1, h, w) depth so invalid zeros never blend in."""
    if depth.shape[-2:] == (height, width):
        return depth
    return F.interpolate(depth[None], size=(height, width), mode="nearest")[0]


class FrameSequenceDataset(Dataset, ABC):
    """Samples of a target frame and its neighbours from frame sequences.

    Args:
        height, width: network input size; frames are resized and K scaled to match.
        frame_ids: offsets of the frames in a sample, target (0) first.
        num_scales: pyramid levels of K / inv_K in the sample.
        augment: colour jitter (one draw for all frames of a sample) and horizontal flip.
        flip_prob: probability of a horizontal flip when augmenting.
        jitter: ColorJitter strengths (brightness, contrast, saturation, hue); the peers'
            values by default.
        depth_gt_size: (H, W) to resize GT depth to (nearest), or None for the network
            input size (height, width). The evaluation protocols read native GT through
            ``load_depth`` instead.
    """

    def __init__(
        self,
        height: int,
        width: int,
        frame_ids: Sequence[int] = (0, -1, 1),
        num_scales: int = 4,
        augment: bool = False,
        flip_prob: float = 0.5,
        jitter: Sequence[float] = (0.2, 0.2, 0.2, 0.1),
        depth_gt_size: tuple[int, int] | None = None,
    ):
        if frame_ids[0] != 0:
            raise ValueError(f"frame_ids must start with the target 0, got {list(frame_ids)}")
        self.height, self.width = height, width
        self.frame_ids = tuple(frame_ids)
        self.num_scales = num_scales
        self.augment = augment
        self.flip_prob = flip_prob
        self.jitter = ColorJitter(*jitter)
        self.depth_gt_size = depth_gt_size

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def load_color(self, index: int, offset: int) -> Tensor:
        """Frame ``offset`` away from sample ``index``'s target, (3, h, w) in [0, 1]."""

    @abstractmethod
    def native_intrinsics(self, index: int) -> Tensor:
        """K (3, 3) of sample ``index`` in pixels of the native frame size."""

    def frame_intrinsics(self, index: int, offset: int) -> Tensor:
        """K (3, 3) of the frame ``offset`` away from sample ``index``'s target, in pixels of
        that frame's native size.

        One K per sequence by default (the target's, so a dataset whose frames differ in
        native size must override this); a dataset whose K changes between frames (a zooming
        camera) returns that frame's own."""
        return self.native_intrinsics(index)

    def load_depth(self, index: int) -> Tensor | None:
        """GT depth of the target, (1, h, w) in mm with 0 for invalid; None if unknown."""
        return None

    def load_pose(self, index: int, offset: int) -> Tensor | None:
        """GT camera-to-world pose (4, 4) of a frame; None if unknown."""
        return None

    def __getitem__(self, index: int) -> dict:
        frames = [self.load_color(index, offset) for offset in self.frame_ids]
        native_h, native_w = frames[0].shape[-2:]
        K = scale_intrinsics(
            self.native_intrinsics(index).float(), self.width / native_w, self.height / native_h
        )
        # every frame's own K, each scaled by its own native size (row 0 is K)
        K_frames = torch.stack(
            [K]
            + [
                scale_intrinsics(
                    self.frame_intrinsics(index, offset).float(),
                    self.width / frame.shape[-1],
                    self.height / frame.shape[-2],
                )
                for offset, frame in zip(self.frame_ids[1:], frames[1:])
            ]
        )
        frames = torch.stack([resize_image(f, self.height, self.width) for f in frames])
        depth = self.load_depth(index)
        if depth is not None:
            # resize before any flip: nearest resampling does not commute with mirroring
            depth = resize_depth(depth.float(), *(self.depth_gt_size or (self.height, self.width)))
        poses = [self.load_pose(index, offset) for offset in self.frame_ids]

        frames_aug = frames
        if self.augment:
            if torch.rand(()) < self.flip_prob:
                frames = frames.flip(-1)
                K = K.clone()
                K[0, 2] = self.width - K[0, 2]
                K_frames[:, 0, 2] = self.width - K_frames[:, 0, 2]
                depth = None if depth is None else depth.flip(-1)
                poses = [None if p is None else _FLIP @ p @ _FLIP for p in poses]
            frames_aug = self._jitter(frames)

        Ks, inv_Ks = intrinsics_pyramid(K, self.num_scales)
        sample = {
            keys.FRAMES: frames,
            keys.FRAMES_AUG: frames_aug,
            keys.K: Ks,
            keys.INV_K: inv_Ks,
            keys.K_FRAMES: K_frames,
            keys.INDEX: torch.tensor(index),
        }
        if depth is not None:
            sample[keys.DEPTH_GT] = depth
        if all(p is not None for p in poses):
            sample[keys.POSE_GT] = torch.stack(poses).float()
        return sample

    def _jitter(self, frames: Tensor) -> Tensor:
        """Apply one random colour jitter to every frame of the sample.

        Brightness, contrast and saturation follow torchvision. The hue shift is a rotation of
        the chroma plane in YIQ space by ``2 pi h``, which keeps luma exactly; torchvision's
        HSV shift perturbs colours by the same amount but differently, at 40x the cost
        (56 ms vs 1.3 ms per 3-frame 256x320 sample on one core), where it dominated loading.
        """
        order, b, c, s, h = ColorJitter.get_params(
            self.jitter.brightness, self.jitter.contrast, self.jitter.saturation, self.jitter.hue
        )
        out = frames
        for fn_id in order.tolist():
            if fn_id == 0 and b is not None:
                out = out * b
            elif fn_id == 1 and c is not None:
                mean = _grey(out).mean((-2, -1), keepdim=True)
                out = (out - mean) * c + mean
            elif fn_id == 2 and s is not None:
                grey = _grey(out)
                out = (out - grey) * s + grey
            elif fn_id == 3 and h is not None and h != 0:
                out = _rotate_hue(out, h)
            out = out.clamp(0, 1)
        return out


_RGB_TO_YIQ = torch.tensor(
    [[0.299, 0.587, 0.114], [0.5959, -0.2746, -0.3213], [0.2115, -0.5227, 0.3112]]
)


def _grey(images: Tensor) -> Tensor:
    """ITU-R 601 luma of (..., 3, H, W) images, keeping the channel dimension."""
    weights = images.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)
    return (images * weights).sum(-3, keepdim=True)


def _rotate_hue(images: Tensor, hue: float) -> Tensor:
    """Rotate the chroma of (..., 3, H, W) images by ``hue`` turns (torchvision's unit)."""
    angle = 2 * torch.pi * torch.tensor(hue, dtype=images.dtype)
    cos, sin = torch.cos(angle), torch.sin(angle)
    rotation = torch.eye(3, dtype=images.dtype)
    rotation[1, 1], rotation[1, 2], rotation[2, 1], rotation[2, 2] = cos, -sin, sin, cos
    to_yiq = _RGB_TO_YIQ.to(images.dtype)
    matrix = torch.linalg.inv(to_yiq) @ rotation @ to_yiq
    return torch.einsum("ij,...jhw->...ihw", matrix, images)


@dataclass
class Trajectory:
    """A test trajectory for the pose protocol.

    Attributes:
        name: e.g. "sequence1" (SCARED trajectory 1) or a synthetic sequence id.
        dataset: a dataset with ``frame_ids=(0, 1)``: sample k holds frames k and k + 1.
        gt_relative: (N - 1, 4, 4) GT relative poses, ``gt_relative[k]`` = pose of frame
            k + 1 in frame k's camera (the :mod:`endosfm3d.metrics.pose` convention).
        K: (3, 3) the sequence's GT intrinsics at the dataset's resolution, if known.
    """

    name: str
    dataset: FrameSequenceDataset
    gt_relative: Tensor
    K: Tensor | None = None

    def __post_init__(self):
        if len(self.gt_relative) != len(self.dataset):
            raise ValueError(
                f"trajectory {self.name}: {len(self.gt_relative)} GT relative poses but "
                f"{len(self.dataset)} frame pairs"
            )


SPLITS = ("train", "val", "test")


class SfMDataModule(L.LightningDataModule):
    """Serves train / val / test splits of one dataset; subclasses build the datasets.

    Holds the arguments every dataset shares; a subclass takes its own arguments and passes
    the rest on (``**kwargs``), and builds each split's dataset in :meth:`make_dataset` from
    :meth:`sample_arguments`.

    Args:
        batch_size: training batch size (validation and test use ``eval_batch_size``).
        num_workers: DataLoader workers.
        eval_batch_size: batch size for validation and test; None for ``batch_size``.
        height, width: network input size.
        frame_ids: frame offsets of train and validation samples, target (0) first.
        test_frame_ids: frame offsets of test samples.
        num_scales: pyramid levels of K / inv_K in a sample.
        augment: colour jitter and horizontal flips on the training split.
        flip_prob, jitter: augmentation strengths (see :class:`FrameSequenceDataset`).
        min_depth, max_depth: the dataset's valid ground-truth depth range (its units, mm):
            validation and ``eval`` score only GT pixels inside it and clamp the aligned
            prediction to it (the data config's ``data.min_depth``, ``data.max_depth``).
    """

    def __init__(
        self,
        batch_size: int = 12,
        num_workers: int = 0,
        eval_batch_size: int | None = None,
        *,
        height: int = 256,
        width: int = 320,
        frame_ids: Sequence[int] = (0, -1, 1),
        test_frame_ids: Sequence[int] = (0,),
        num_scales: int = 4,
        augment: bool = True,
        flip_prob: float = 0.5,
        jitter: Sequence[float] = (0.2, 0.2, 0.2, 0.1),
        min_depth: float = GT_MIN_DEPTH,
        max_depth: float = GT_MAX_DEPTH,
    ):
        super().__init__()
        if not 0 <= min_depth < max_depth:
            raise ValueError(
                f"data.min_depth, data.max_depth: need 0 <= min_depth < max_depth, got "
                f"{min_depth}, {max_depth}"
            )
        self.batch_size = batch_size
        self.eval_batch_size = eval_batch_size or batch_size
        self.num_workers = num_workers
        self.height, self.width = height, width
        self.frame_ids, self.test_frame_ids = tuple(frame_ids), tuple(test_frame_ids)
        self.num_scales = num_scales
        self.augment, self.flip_prob, self.jitter = augment, flip_prob, tuple(jitter)
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.datasets: dict[str, Dataset] = {}

    def make_dataset(self, split: str) -> Dataset:
        """The dataset of ``split`` in {"train", "val", "test"}."""
        raise NotImplementedError

    def sample_arguments(self, split: str) -> dict:
        """The :class:`FrameSequenceDataset` arguments of ``split``.

        Test samples take ``test_frame_ids``, the others ``frame_ids``; only the training
        split is augmented.

        Raises:
            ValueError: ``split`` is not one of :data:`SPLITS`.
        """
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {list(SPLITS)}")
        return dict(
            height=self.height,
            width=self.width,
            frame_ids=self.test_frame_ids if split == "test" else self.frame_ids,
            num_scales=self.num_scales,
            augment=self.augment and split == "train",
            flip_prob=self.flip_prob,
            jitter=self.jitter,
        )

    def trajectories(self) -> list[Trajectory]:
        """Test trajectories with GT poses for the pose protocol; none by default."""
        return []

    def dataset(self, split: str) -> Dataset:
        if split not in self.datasets:
            self.datasets[split] = self.make_dataset(split)
            log.info(
                "%s %s split: %d samples", type(self).__name__, split, len(self.datasets[split])
            )
        return self.datasets[split]

    def _loader(self, split: str, shuffle: bool, batch_size: int) -> DataLoader:
        return DataLoader(
            self.dataset(split),
            batch_size=batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            drop_last=shuffle,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True, self.batch_size)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False, self.eval_batch_size)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False, self.eval_batch_size)
