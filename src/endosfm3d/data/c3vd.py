"""C3VD (colonoscopy phantom, Bobrow et al. 2023): raw release, Scaramuzza camera, splits.

Per sequence folder (the registered video release)::

    {i}_color.png or {i:04d}_color.png   8-bit RGB, 1350 x 1080 (both namings accepted)
    {i:04d}_depth.tiff                   uint16 z-depth: mm = value / 65535 * 100,
                                         0 (black corners) and 65535 (saturated) invalid
    pose.txt                             line i: 16 comma-separated floats, the 4x4
                                         camera-to-world matrix of frame i in COLUMN-MAJOR
                                         order (translation = values 13-15), mm

Split files list sequence names (Paruchuri et al.: 15 train, 8 test, shipped in
``splits/c3vd``); they end in ``_under_review``, so a name also matches the folder named
without that suffix, or a unique folder starting with ``<that name>_``.

Camera: Scaramuzza's omnidirectional model (:mod:`endosfm3d.geometry.omnidirectional`),
calibrated in MATLAB (``W H cx cy a0 a2 a3 a4 c d e`` = 1350 1080 679.5448 543.9759 769.2436
-8.1277e-4 6.2567e-7 -1.1966e-9 0.999987 0.0028827 -0.0029632). MATLAB puts the first pixel
centre at (1, 1), our continuous convention at (0.5, 0.5), so ``u_cont = u_matlab - 0.5``: the
distortion centre becomes (679.0448, 543.4759). A ray ``(x', y', a0 + a2 rho^2 + a3 rho^3 +
a4 rho^4)`` with ``rho = |(x', y')|`` lands at ``[u; v] = [[c, d], [e, 1]] [x'; y'] + [cx; cy]``.

Two camera modes (``camera=``):

* ``undistort`` (default): frames are remapped to a pinhole camera with ``f = a0`` (769.24,
  so the centre keeps its resolution and the focal length matches the paper's table),
  principal point at the exact image centre and the native size (1350 x 1080); both are
  options. At that focal length the output spans about +-41 degrees horizontally, so the
  outer fisheye periphery is cut; a smaller ``undistort_focal`` keeps more of it. Colour is
  sampled bilinearly, depth by nearest neighbour. Depth is z along the optical axis, which the
  pinhole and the fisheye camera share, so depth values are unchanged by the remap. The remap
  maps are computed once.
* ``pinhole_approx``: raw frames with the paper's pinhole approximation fx = fy = 769.24,
  (cx, cy) = the distortion centre above; it holds near the centre only.

Frames whose size is a uniform scale of 1350 x 1080 use the calibration scaled to match.
An optional ``crop = (left, top, right, bottom)`` in pixels of the (remapped) frame is
applied last, e.g. EndoDAC's (200, 180, 1150, 900) on raw frames.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from endosfm3d.data.base import (
    DatasetLayoutError,
    FrameSequenceDataset,
    SfMDataModule,
    Trajectory,
    folder_contents,
    read_image,
    read_uint16_image,
)
from endosfm3d.data.splits import read_sequence_split, resolve_split_file
from endosfm3d.geometry.camera import make_intrinsics, scale_intrinsics
from endosfm3d.geometry.omnidirectional import ScaramuzzaCamera, undistortion_maps
from endosfm3d.geometry.pose import relative_pose

DEPTH_SCALE_MM = 100.0 / 65535.0
CAMERA_MODES = ("undistort", "pinhole_approx")
_COLOR = re.compile(r"^(\d+)_color\.png$")
_SPLIT_SUFFIX = "_under_review"

# The calibration of the module docstring, with the distortion centre in continuous coordinates.
C3VD_CAMERA = ScaramuzzaCamera(
    width=1350,
    height=1080,
    cx=679.5448 - 0.5,
    cy=543.9759 - 0.5,
    coefficients=(769.2436, -8.1277e-4, 6.2567e-7, -1.1966e-9),
    stretch=(0.999987, 0.0028827, -0.0029632),
)


def read_c3vd_depth(path: str | os.PathLike) -> np.ndarray:
    """A C3VD ``*_depth.tiff`` as (H, W) float32 mm, 0 where invalid (0 or 65535 on disk)."""
    raw = read_uint16_image(
        path,
        "C3VD depth",
        "a single-channel 16-bit TIFF",
        "; the mm conversion value / 65535 * 100 needs the original 16-bit file",
    )
    depth = raw.astype(np.float32) * np.float32(DEPTH_SCALE_MM)
    depth[(raw == 0) | (raw == 65535)] = 0.0
    return depth


def read_c3vd_poses(path: str | os.PathLike) -> np.ndarray:
    """``pose.txt`` as (N, 4, 4) float64 camera-to-world matrices (column-major on disk, mm)."""
    poses = []
    with open(path, encoding="utf-8") as f:
        for number, text in enumerate(f, 1):
            if not text.strip():
                continue
            try:
                values = [float(v) for v in text.replace(",", " ").split()]
            except ValueError as error:
                raise ValueError(
                    f"{path}:{number}: not a list of numbers: {text.strip()!r}"
                ) from error
            if len(values) != 16:
                raise ValueError(f"{path}:{number}: expected 16 values, got {len(values)}")
            pose = np.asarray(values).reshape(4, 4).T
            if not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
                raise ValueError(
                    f"{path}:{number}: last row {pose[3]} of the column-major matrix is not "
                    "(0, 0, 0, 1)"
                )
            poses.append(pose)
    return np.stack(poses)


def find_sequence_folder(root: Path, name: str) -> Path:
    """The folder of split entry ``name`` (exact, without ``_under_review``, or ``<stem>_*``)."""
    stem = name.removesuffix(_SPLIT_SUFFIX)
    for candidate in (name, stem):
        if (root / candidate).is_dir():
            return root / candidate
    folders = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    prefixed = [f for f in folders if f.startswith(stem + "_")]
    if len(prefixed) == 1:
        return root / prefixed[0]
    if prefixed:
        reason = f"several folders start with {stem}_: {prefixed}"
    elif root.is_dir():
        reason = f"{root} holds {folder_contents(root)}"
    else:
        reason = f"{root} is not a folder"
    raise DatasetLayoutError(f"no C3VD sequence folder for {name!r} under {root}; {reason}")


@dataclass
class _Sequence:
    folder: Path
    colour: dict[int, Path]
    frames: list[int]
    poses: np.ndarray | None


class C3VDDataset(FrameSequenceDataset):
    """Samples of C3VD sequences, raw or undistorted to a pinhole camera.

    Args:
        root: folder holding the sequence folders.
        sequences: sequence names (split entries).
        height, width, frame_ids, num_scales, augment: see :class:`FrameSequenceDataset`.
        camera: ``"undistort"`` or ``"pinhole_approx"`` (see the module docs).
        undistort_focal: pinhole focal length in output pixels; default ``a0``.
        undistort_size: (H, W) of the undistorted frames; default the native size.
        crop: (left, top, right, bottom) applied after the camera mode, or None.
        with_depth: add GT depth of the target.
        with_pose: add GT poses from ``pose.txt``.
        frame_range: (start, end) fractions of each sequence's frames to use; neighbours
            stay inside the range (used to hold out validation frames).
        depth_gt_native: keep GT depth at the (remapped, cropped) frame size.
        **kwargs: ``flip_prob`` and ``jitter`` of :class:`FrameSequenceDataset`.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        sequences: Sequence[str],
        height: int = 256,
        width: int = 320,
        frame_ids: Sequence[int] = (0, -1, 1),
        num_scales: int = 4,
        augment: bool = False,
        camera: str = "undistort",
        undistort_focal: float | None = None,
        undistort_size: Sequence[int] | None = None,
        crop: Sequence[int] | None = None,
        with_depth: bool = False,
        with_pose: bool = True,
        frame_range: Sequence[float] = (0.0, 1.0),
        depth_gt_native: bool = False,
        **kwargs,
    ):
        super().__init__(height, width, frame_ids, num_scales, augment, **kwargs)
        if camera not in CAMERA_MODES:
            raise ValueError(f"camera must be one of {CAMERA_MODES}, got {camera!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetLayoutError(f"C3VD root {self.root} is not a folder")
        if not sequences:
            raise ValueError("no C3VD sequences given")
        self.camera_mode = camera
        self.with_depth, self.with_pose = with_depth, with_pose
        self.sequences = [
            self._load_sequence(find_sequence_folder(self.root, name)) for name in sequences
        ]
        self.samples = self._index_samples(frame_range)

        first = self.sequences[0]
        self.raw_size = tuple(read_image(first.colour[first.frames[0]]).shape[-2:])
        self.fisheye = _calibration_for(self.raw_size, first.colour[first.frames[0]])
        self.maps = None
        if camera == "undistort":
            out_h, out_w = tuple(undistort_size) if undistort_size else self.raw_size
            focal = undistort_focal or self.fisheye.coefficients[0]
            self.maps = undistortion_maps(
                self.fisheye, float(focal), out_w / 2, out_h / 2, out_h, out_w
            )
            fx = fy = focal
            cx, cy, size = out_w / 2, out_h / 2, (out_h, out_w)
        else:
            fx = fy = self.fisheye.coefficients[0]
            cx, cy, size = self.fisheye.cx, self.fisheye.cy, self.raw_size
        self.crop = None
        if crop is not None:
            left, top, right, bottom = (int(c) for c in crop)
            if not (0 <= left < right <= size[1] and 0 <= top < bottom <= size[0]):
                raise ValueError(f"crop {tuple(crop)} does not fit in frames of size {size}")
            self.crop = (left, top, right, bottom)
            cx, cy, size = cx - left, cy - top, (bottom - top, right - left)
        self.frame_size = size
        self.K = make_intrinsics(*torch.tensor([fx, fy, cx, cy], dtype=torch.float32))
        if depth_gt_native:
            self.depth_gt_size = size

    def _load_sequence(self, folder: Path) -> _Sequence:
        colour = {}
        for name in os.listdir(folder):
            match = _COLOR.match(name)
            if match:
                colour[int(match.group(1))] = folder / name
        if not colour:
            raise DatasetLayoutError(
                f"no colour frames in C3VD sequence {folder}: expected {{i}}_color.png or "
                "{i:04d}_color.png"
            )
        frames = sorted(colour)
        poses = None
        if self.with_pose:
            pose_file = folder / "pose.txt"
            if not pose_file.is_file():
                raise DatasetLayoutError(
                    f"C3VD sequence {folder} has no pose.txt (pass with_pose=False)"
                )
            poses = read_c3vd_poses(pose_file)
            if len(poses) <= frames[-1]:
                raise DatasetLayoutError(
                    f"{pose_file} has {len(poses)} poses but the sequence has frame {frames[-1]}"
                )
        if self.with_depth:
            for frame in frames:
                if not self._depth_path(folder, frame).is_file():
                    raise DatasetLayoutError(
                        f"missing C3VD depth {self._depth_path(folder, frame)}"
                    )
        return _Sequence(folder, colour, frames, poses)

    @staticmethod
    def _depth_path(folder: Path, frame: int) -> Path:
        return folder / f"{frame:04d}_depth.tiff"

    def _index_samples(self, frame_range: Sequence[float]) -> list[tuple[int, int]]:
        start, end = frame_range
        low, high = min(self.frame_ids), max(self.frame_ids)
        samples = []
        for s, sequence in enumerate(self.sequences):
            n = len(sequence.frames)
            first, stop = math.floor(start * n), math.floor(end * n)
            samples += [(s, p) for p in range(first - low, stop - high)]
        if not samples:
            raise DatasetLayoutError(
                f"C3VD sequences {[s.folder.name for s in self.sequences]} give no sample with "
                "frame ids "
                f"{list(self.frame_ids)} in the frame range {tuple(frame_range)}"
            )
        return samples

    def __len__(self) -> int:
        return len(self.samples)

    def _frame(self, index: int, offset: int) -> tuple[_Sequence, int]:
        s, position = self.samples[index]
        sequence = self.sequences[s]
        return sequence, sequence.frames[position + offset]

    def _to_camera(self, array: np.ndarray, interpolation: int) -> np.ndarray:
        if self.maps is not None:
            array = cv2.remap(
                array, *self.maps, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0
            )
        if self.crop is not None:
            left, top, right, bottom = self.crop
            array = array[top:bottom, left:right]
        return np.ascontiguousarray(array)

    def load_color(self, index: int, offset: int) -> Tensor:
        sequence, frame = self._frame(index, offset)
        path = sequence.colour[frame]
        image = read_image(path)
        if tuple(image.shape[-2:]) != self.raw_size:
            raise DatasetLayoutError(
                f"frame {path} is {tuple(image.shape[-2:])}, expected {self.raw_size}"
            )
        out = self._to_camera(image.permute(1, 2, 0).numpy(), cv2.INTER_LINEAR)
        return torch.from_numpy(out).permute(2, 0, 1)

    def native_intrinsics(self, index: int) -> Tensor:
        return self.K

    def load_depth(self, index: int) -> Tensor | None:
        if not self.with_depth:
            return None
        sequence, frame = self._frame(index, 0)
        path = self._depth_path(sequence.folder, frame)
        depth = read_c3vd_depth(path)
        if depth.shape != self.raw_size:
            raise DatasetLayoutError(
                f"depth {path} is {depth.shape}, the frames are {self.raw_size}"
            )
        return torch.from_numpy(self._to_camera(depth, cv2.INTER_NEAREST))[None]

    def load_pose(self, index: int, offset: int) -> Tensor | None:
        if not self.with_pose:
            return None
        sequence, frame = self._frame(index, offset)
        return torch.from_numpy(sequence.poses[frame]).float()


def _calibration_for(size: tuple[int, int], path: Path) -> ScaramuzzaCamera:
    """The C3VD calibration scaled to frames of ``size`` (H, W); errors name ``path``."""
    s = size[1] / C3VD_CAMERA.width
    if abs(size[0] / C3VD_CAMERA.height - s) > 1e-3:
        raise DatasetLayoutError(
            f"C3VD frame {path} is {size[1]}x{size[0]}; the calibration is for "
            f"{C3VD_CAMERA.width}x{C3VD_CAMERA.height} or a uniformly scaled copy"
        )
    return C3VD_CAMERA if s == 1 else C3VD_CAMERA.scaled(s)


class C3VDDataModule(SfMDataModule):
    """C3VD train / val / test (defaults: the shipped Paruchuri split).

    Args:
        root: folder holding the sequence folders.
        train_split, test_split: split files (paths or shipped names) of sequence names.
        val_split: split file of validation sequences; if None, the last ``val_fraction``
            of every training sequence is held out for validation.
        val_fraction: see ``val_split``.
        camera, undistort_focal, undistort_size, crop: see :class:`C3VDDataset`.
        depth_gt_splits: splits whose samples carry GT depth.
        test_depth_native: keep test GT depth at the frame size rather than height x width.
        **kwargs: the arguments every dataset shares (sample size, frame ids, augmentation,
            batch sizes), see :class:`SfMDataModule`.
    """

    def __init__(
        self,
        root: str,
        train_split: str = "train.txt",
        val_split: str | None = None,
        test_split: str = "test.txt",
        val_fraction: float = 0.1,
        camera: str = "undistort",
        undistort_focal: float | None = None,
        undistort_size: Sequence[int] | None = None,
        crop: Sequence[int] | None = None,
        depth_gt_splits: Sequence[str] = ("val", "test"),
        test_depth_native: bool = True,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.root = root
        train = read_sequence_split(resolve_split_file("c3vd", train_split))
        test = read_sequence_split(resolve_split_file("c3vd", test_split))
        if val_split is not None:
            val = read_sequence_split(resolve_split_file("c3vd", val_split))
            shared = {s.removesuffix(_SPLIT_SUFFIX) for s in val} & {
                s.removesuffix(_SPLIT_SUFFIX) for s in test
            }
            if shared:
                raise ValueError(
                    f"validation sequences {sorted(shared)} are in the test split; pick others"
                )
            ranges = {"train": (0.0, 1.0), "val": (0.0, 1.0)}
        else:
            val = train
            ranges = {"train": (0.0, 1.0 - val_fraction), "val": (1.0 - val_fraction, 1.0)}
        self.sequences = {"train": train, "val": val, "test": test}
        self.ranges = {**ranges, "test": (0.0, 1.0)}
        self.camera_kwargs = dict(
            camera=camera,
            undistort_focal=undistort_focal,
            undistort_size=tuple(undistort_size) if undistort_size else None,
            crop=tuple(crop) if crop else None,
        )
        self.depth_gt_splits = tuple(depth_gt_splits)
        self.test_depth_native = test_depth_native

    def make_dataset(self, split: str) -> C3VDDataset:
        sample_arguments = self.sample_arguments(split)  # refuses an unknown split first
        return C3VDDataset(
            self.root,
            self.sequences[split],
            with_depth=split in self.depth_gt_splits,
            frame_range=self.ranges[split],
            depth_gt_native=self.test_depth_native and split == "test",
            **sample_arguments,
            **self.camera_kwargs,
        )

    def trajectories(self) -> list[Trajectory]:
        """Every test sequence as frame pairs (k, k + 1), ``inv(c2w_k) @ c2w_k+1`` from pose.txt."""
        trajectories = []
        for name in self.sequences["test"]:
            dataset = C3VDDataset(
                self.root,
                [name],
                self.height,
                self.width,
                (0, 1),
                self.num_scales,
                **self.camera_kwargs,
            )
            sequence = dataset.sequences[0]
            c2w = torch.from_numpy(sequence.poses[sequence.frames])
            gt_relative = relative_pose(c2w[:-1], c2w[1:]).float()
            frame_h, frame_w = dataset.frame_size
            K = scale_intrinsics(dataset.K, self.width / frame_w, self.height / frame_h)
            trajectories.append(
                Trajectory(name.removesuffix(_SPLIT_SUFFIX), dataset, gt_relative, K)
            )
        return trajectories
