"""Hamlyn (rectified stereo, stereo-derived depth), for zero-shot depth tests; no poses.

Supported layout: the rectified release used by Endo-Depth-and-Motion and EndoDAC::

    ROOT/rectifiedXX/image01/0000000000.jpg     left rectified frames (any zero padding)
    ROOT/rectifiedXX/depth01/0000000000.png     16-bit depth of the left frame in mm, 0 = invalid
    ROOT/rectifiedXX/intrinsics.txt             left camera K in pixels

EndoDAC's copy nests each sequence once more (``ROOT/rectifiedXX/rectifiedXX/...``); a
sequence is any folder one or two levels below ``ROOT`` that holds ``image01``. The folder
names are options (``image_dir``, ``depth_dir``, ``intrinsics_file``) for copies that use
``color`` / ``depth``. ``intrinsics.txt`` holds whitespace-separated numbers: a 3x3 K, a
3x4 projection matrix (its left 3x3 is used) or ``fx fy cx cy``. These come from OpenCV's
rectification, whose pixel centres are integers, so ``0.5`` is added to cx and cy for our
continuous convention. A frame is a sample when its neighbours exist and, with GT depth,
when its depth file exists. EndoDAC crops sequences 14 and above to columns 180..590;
``crop`` offers the same on all chosen sequences.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from endosfm3d.data.base import (
    DatasetLayoutError,
    FrameSequenceDataset,
    SfMDataModule,
    folder_contents,
    read_image,
    read_uint16_image,
)
from endosfm3d.data.folder import natural_key
from endosfm3d.geometry.camera import make_intrinsics
from endosfm3d.metrics.intrinsics import intrinsics_parameters

log = logging.getLogger(__name__)

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def read_hamlyn_intrinsics(path: str | os.PathLike) -> Tensor:
    """K (3, 3) in continuous pixel coordinates from an ``intrinsics.txt``."""
    try:
        values = [float(v) for v in Path(path).read_text().replace(",", " ").split()]
    except (OSError, ValueError) as error:
        raise DatasetLayoutError(f"cannot read Hamlyn intrinsics {path}: {error}") from error
    if len(values) == 4:
        fx, fy, cx, cy = values
    elif len(values) in (9, 12):
        fx, fy, cx, cy = intrinsics_parameters(np.asarray(values).reshape(3, -1)[:, :3])
    else:
        raise DatasetLayoutError(
            f"Hamlyn intrinsics {path} has {len(values)} numbers; expected 9 (3x3), 12 (3x4) or "
            "4 (fx fy cx cy)"
        )
    return make_intrinsics(*torch.tensor([fx, fy, cx + 0.5, cy + 0.5], dtype=torch.float32))


def read_depth_png(path: str | os.PathLike) -> np.ndarray:
    """A 16-bit depth PNG in mm as (H, W) float32 (0 = invalid); errors name the file."""
    return read_uint16_image(path, "depth", "a single-channel 16-bit PNG in mm").astype(np.float32)


@dataclass
class _Sequence:
    name: str
    images: list[Path]
    depths: list[Path]
    K: Tensor


def find_hamlyn_sequences(root: Path, image_dir: str = "image01") -> dict[str, Path]:
    """Sequence name -> folder, for every folder with ``image_dir`` one or two levels down."""
    if not root.is_dir():
        raise DatasetLayoutError(f"Hamlyn root {root} is not a folder")
    found = {}
    for pattern in (f"*/{image_dir}", f"*/*/{image_dir}"):
        for images in sorted(root.glob(pattern)):
            found.setdefault(images.parent.name, images.parent)
    if not found:
        raise DatasetLayoutError(
            f"no Hamlyn sequence under {root}: expected ROOT/rectifiedXX/{image_dir}/ (or one "
            f"level deeper); {root} holds {folder_contents(root)}"
        )
    return dict(sorted(found.items(), key=lambda item: natural_key(item[0])))


class HamlynDataset(FrameSequenceDataset):
    """Frames of rectified Hamlyn sequences with their stereo depth.

    Args:
        root: Hamlyn root folder.
        sequences: sequence folder names, or None for all found.
        height, width, frame_ids, num_scales, augment: see :class:`FrameSequenceDataset`.
        with_depth: add GT depth and keep only frames that have a depth file.
        image_dir, depth_dir, intrinsics_file: names inside each sequence folder.
        intrinsics: (fx, fy, cx, cy) in continuous pixels for all sequences, overriding files.
        crop: (left, top, right, bottom) in pixels, or None.
        depth_gt_native: keep GT depth at the (cropped) frame size.
        **kwargs: ``flip_prob`` and ``jitter`` of :class:`FrameSequenceDataset`.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        sequences: Sequence[str] | None = None,
        height: int = 256,
        width: int = 320,
        frame_ids: Sequence[int] = (0,),
        num_scales: int = 4,
        augment: bool = False,
        with_depth: bool = True,
        image_dir: str = "image01",
        depth_dir: str = "depth01",
        intrinsics_file: str = "intrinsics.txt",
        intrinsics: Sequence[float] | None = None,
        crop: Sequence[int] | None = None,
        depth_gt_native: bool = False,
        **kwargs,
    ):
        super().__init__(height, width, frame_ids, num_scales, augment, **kwargs)
        self.root = Path(root)
        self.with_depth = with_depth
        self.crop = tuple(int(c) for c in crop) if crop is not None else None
        available = find_hamlyn_sequences(self.root, image_dir)
        names = list(available) if sequences is None else list(sequences)
        unknown = [n for n in names if n not in available]
        if unknown:
            raise DatasetLayoutError(
                f"Hamlyn sequences {unknown} not found under {self.root}; found {list(available)}"
            )
        override = None
        if intrinsics is not None:
            override = make_intrinsics(*torch.tensor(list(intrinsics), dtype=torch.float32))
        self.sequences = [
            self._load_sequence(
                name, available[name], image_dir, depth_dir, intrinsics_file, override
            )
            for name in names
        ]
        self.samples = self._index_samples()
        if depth_gt_native:
            sizes = {
                tuple(self.load_color(i, 0).shape[-2:])
                for i in self._first_sample_of_each_sequence()
            }
            if len(sizes) > 1:
                raise ValueError(
                    f"native-size GT depth needs sequences of one frame size, got {sorted(sizes)}"
                )
            self.depth_gt_size = sizes.pop()

    def _first_sample_of_each_sequence(self) -> list[int]:
        firsts = {}
        for i, (s, _) in enumerate(self.samples):
            firsts.setdefault(s, i)
        return list(firsts.values())

    def _load_sequence(
        self, name, folder, image_dir, depth_dir, intrinsics_file, override
    ) -> _Sequence:
        images = sorted(
            (p for p in (folder / image_dir).iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES),
            key=lambda p: natural_key(p.name),
        )
        if not images:
            raise DatasetLayoutError(
                f"no frames in {folder / image_dir} (expected {_IMAGE_SUFFIXES})"
            )
        depths = [folder / depth_dir / f"{p.stem}.png" for p in images]
        if override is not None:
            K = override
        elif (folder / intrinsics_file).is_file():
            K = read_hamlyn_intrinsics(folder / intrinsics_file)
        else:
            raise DatasetLayoutError(
                f"Hamlyn sequence {folder} has no {intrinsics_file}; pass "
                "intrinsics=(fx, fy, cx, cy)"
            )
        return _Sequence(name, images, depths, K)

    def _index_samples(self) -> list[tuple[int, int]]:
        low, high = min(self.frame_ids), max(self.frame_ids)
        samples, without_depth = [], 0
        for s, sequence in enumerate(self.sequences):
            depth_names = (
                set(os.listdir(sequence.depths[0].parent))
                if sequence.depths[0].parent.is_dir()
                else set()
            )
            for p in range(-low, len(sequence.images) - high):
                if self.with_depth and sequence.depths[p].name not in depth_names:
                    without_depth += 1
                    continue
                samples.append((s, p))
        if without_depth:
            log.warning("Hamlyn: skipped %d frames without a depth file", without_depth)
        if not samples:
            raise DatasetLayoutError(
                f"Hamlyn sequences {[s.name for s in self.sequences]} give no sample with frame "
                f"ids {list(self.frame_ids)}" + (" and a depth file" if self.with_depth else "")
            )
        return samples

    def __len__(self) -> int:
        return len(self.samples)

    def _crop(self, array):
        if self.crop is None:
            return array
        left, top, right, bottom = self.crop
        if right > array.shape[-1] or bottom > array.shape[-2]:
            raise ValueError(
                f"crop {self.crop} does not fit in a frame of size {tuple(array.shape[-2:])}"
            )
        return array[..., top:bottom, left:right]

    def load_color(self, index: int, offset: int) -> Tensor:
        s, p = self.samples[index]
        return self._crop(read_image(self.sequences[s].images[p + offset]))

    def native_intrinsics(self, index: int) -> Tensor:
        K = self.sequences[self.samples[index][0]].K
        if self.crop is None:
            return K
        K = K.clone()
        K[0, 2] -= self.crop[0]
        K[1, 2] -= self.crop[1]
        return K

    def load_depth(self, index: int) -> Tensor | None:
        if not self.with_depth:
            return None
        s, p = self.samples[index]
        return self._crop(torch.from_numpy(read_depth_png(self.sequences[s].depths[p]))[None])


class HamlynDataModule(SfMDataModule):
    """Hamlyn as a zero-shot test set (optionally train / val sequences too).

    Args:
        root: Hamlyn root folder.
        test_sequences: sequences of the test split; None for all found.
        train_sequences, val_sequences: sequences for training / validation (none by default;
            validation may not share a sequence with the test split).
        image_dir, depth_dir, intrinsics_file, intrinsics, crop: see :class:`HamlynDataset`.
        test_depth_native: keep test GT depth at the frame size (sizes differ between
            sequences, so only with ``eval_batch_size=1`` or one sequence).
        **kwargs: the arguments every dataset shares (sample size, frame ids, augmentation,
            batch sizes), see :class:`SfMDataModule`.
    """

    def __init__(
        self,
        root: str,
        test_sequences: Sequence[str] | None = None,
        train_sequences: Sequence[str] = (),
        val_sequences: Sequence[str] = (),
        image_dir: str = "image01",
        depth_dir: str = "depth01",
        intrinsics_file: str = "intrinsics.txt",
        intrinsics: Sequence[float] | None = None,
        crop: Sequence[int] | None = None,
        test_depth_native: bool = False,
        **kwargs,
    ):
        super().__init__(**kwargs)
        if test_sequences is not None and set(val_sequences) & set(test_sequences):
            raise ValueError(
                f"validation sequences {sorted(set(val_sequences) & set(test_sequences))} are in "
                "the test split"
            )
        self.root = root
        self.sequences = {
            "train": list(train_sequences),
            "val": list(val_sequences),
            "test": None if test_sequences is None else list(test_sequences),
        }
        self.layout_kwargs = dict(
            image_dir=image_dir,
            depth_dir=depth_dir,
            intrinsics_file=intrinsics_file,
            intrinsics=None if intrinsics is None else tuple(intrinsics),
            crop=None if crop is None else tuple(crop),
        )
        self.test_depth_native = test_depth_native

    def make_dataset(self, split: str) -> HamlynDataset:
        sample_arguments = self.sample_arguments(split)  # refuses an unknown split first
        sequences = self.sequences[split]
        if split != "test" and not sequences:
            raise ValueError(
                f"Hamlyn is a zero-shot test set here: pass {split}_sequences to use it for {split}"
            )
        if split == "val" and self.sequences["test"] is None:
            raise ValueError(
                "Hamlyn: with test_sequences=None every sequence is a test sequence; name them"
            )
        return HamlynDataset(
            self.root,
            sequences,
            with_depth=split != "train",
            depth_gt_native=self.test_depth_native and split == "test",
            **sample_arguments,
            **self.layout_kwargs,
        )
