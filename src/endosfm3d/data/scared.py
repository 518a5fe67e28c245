"""SCARED (MICCAI EndoVis 2019): frames, point-map depth, kinematic poses, shipped splits.

Layouts (``layout=``), as format patterns under ``ROOT``; ``{index}`` is ``frame - 1``
(images are numbered from 1 by ffmpeg, the ground truth from 0), ``{camera}`` is 2 for
side ``l`` and 3 for ``r``, ``{side}`` is ``left`` / ``right``, ``{part}`` is ``train`` for
datasets 1-7 and ``test`` for 8-9:

* ``afsfm`` (AF-SfMLearner, DARES, Endo-FASt3r; the default)::

    {folder}/image_0{camera}/data/{frame:010d}{ext}
    {folder}/image_0{camera}/data/groundtruth/scene_points{index:06d}.tiff
    {folder}/image_0{camera}/data/frame_data/frame_data{index:06d}.json

* ``endodac`` (EndoDAC's ``SCAREDRAWDataset``; its images reuse the ``frame_data`` stem)::

    {part}/{folder}/data/{side}/frame_data{index:06d}{ext}
    {part}/{folder}/data/scene_points/scene_points{index:06d}.tiff
    {part}/{folder}/data/frame_data/frame_data{index:06d}.json

Any other layout can be given as a mapping with the keys ``image``, ``depth`` and ``pose``
holding such patterns. ``{folder}`` is the split line's ``datasetN/keyframeM``.

Datasets 8 and 9 are distributed with keyframes numbered 0..4 while the split files (and
every peer) number them 1..5. Rename them once, highest first, e.g. for ``afsfm``::

    for d in dataset8 dataset9; do for k in 4 3 2 1 0; do
        mv ROOT/$d/keyframe$k ROOT/$d/keyframe$((k + 1)); done; done

Depth ground truth is a 3-channel float TIFF point map stored as X, Y, Z (mm). OpenCV
returns colour channels reversed, so channel 0 of ``cv2.imread(path, IMREAD_UNCHANGED)``
is **Z**, the depth along the optical axis; only rows ``0..H-1`` (H = image height, 1024)
are kept. Non-finite or non-positive values become 0 (invalid).

Poses: the ``camera-pose`` 4x4 of ``frame_data`` is read as world-to-camera (as EndoDAC
and EndoSurf treat it), so :meth:`ScaredDataset.load_pose` returns its inverse as the
camera-to-world pose, and ``relative_pose(c2w[f + 1], c2w[f])`` equals the exported
``camera-pose[f + 1] @ pinv(camera-pose[f])`` of :mod:`endosfm3d.data.export_gt`.

Intrinsics: the normalised ``K = [[0.82, 0, 0.5], [0, 1.02, 0.5], [0, 0, 1]]`` (averaged over
sub-datasets, unrectified images) scaled by the native frame size, 1280 x 1024.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import zipfile
from collections.abc import Mapping, Sequence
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
)
from endosfm3d.data.splits import (
    SCARED_FOLDER,
    ScaredFrame,
    read_scared_split,
    resolve_split_file,
)
from endosfm3d.geometry.camera import intrinsics_from_normalized

log = logging.getLogger(__name__)

SCARED_K_NORMALIZED = torch.tensor([[0.82, 0.0, 0.5], [0.0, 1.02, 0.5], [0.0, 0.0, 1.0]])

LAYOUTS: dict[str, dict[str, str]] = {
    "afsfm": {
        "image": "{folder}/image_0{camera}/data/{frame:010d}{ext}",
        "depth": "{folder}/image_0{camera}/data/groundtruth/scene_points{index:06d}.tiff",
        "pose": "{folder}/image_0{camera}/data/frame_data/frame_data{index:06d}.json",
    },
    "endodac": {
        "image": "{part}/{folder}/data/{side}/frame_data{index:06d}{ext}",
        "depth": "{part}/{folder}/data/scene_points/scene_points{index:06d}.tiff",
        "pose": "{part}/{folder}/data/frame_data/frame_data{index:06d}.json",
    },
}

_CAMERA = {"l": 2, "r": 3}
_SIDE = {"l": "left", "r": "right"}
_EXPORT_HINT = (
    "export it with `python -m endosfm3d.data.export_gt scared_depth --root ROOT --split SPLIT "
    "--out FILE`"
)


class ScaredLayout:
    """File paths of one on-disk SCARED layout.

    Args:
        layout: a name in :data:`LAYOUTS` or a mapping with ``image``, ``depth`` and ``pose``
            patterns (fields: folder, frame, index, camera, side, part, ext).
        image_ext: extension of the colour frames.
    """

    def __init__(self, layout: str | Mapping[str, str] = "afsfm", image_ext: str = ".png"):
        if isinstance(layout, str):
            if layout not in LAYOUTS:
                raise ValueError(
                    f"unknown SCARED layout {layout!r}; known: {sorted(LAYOUTS)} or a mapping"
                )
            self.name, patterns = layout, LAYOUTS[layout]
        else:
            self.name, patterns = "custom", dict(layout)
        missing = {"image", "depth", "pose"} - set(patterns)
        if missing:
            raise ValueError(f"SCARED layout mapping lacks the patterns {sorted(missing)}")
        self.patterns = {kind: patterns[kind] for kind in ("image", "depth", "pose")}
        self.image_ext = image_ext

    def path(self, kind: str, root: Path, folder: str, frame: int, side: str) -> Path:
        """Path of the ``kind`` ("image", "depth", "pose") file of a frame."""
        match = SCARED_FOLDER.match(folder)
        part = "train" if match and int(match.group(1)) < 8 else "test"
        relative = self.patterns[kind].format(
            folder=folder,
            frame=frame,
            index=frame - 1,
            camera=_CAMERA[side],
            side=_SIDE[side],
            part=part,
            ext=self.image_ext,
        )
        return root / relative

    def describe(self, kind: str = "image") -> str:
        return f"the {self.name} layout (ROOT/{self.patterns[kind]})"


def read_scared_depth(path: str | os.PathLike, rows: int | None = None) -> np.ndarray:
    """Z channel of a SCARED point-map TIFF as depth in mm.

    Args:
        path: ``scene_points*.tiff``, a 3-channel float X, Y, Z map.
        rows: keep rows ``0..rows-1`` (the peers keep 1024).

    Returns:
        (rows, W) float32 depth, 0 where invalid.
    """
    points = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if points is None:
        raise DatasetLayoutError(f"cannot read SCARED point map {path} (missing or corrupt)")
    if points.ndim != 3 or points.shape[2] != 3 or points.dtype.kind != "f":
        raise DatasetLayoutError(
            f"SCARED point map {path} should be a 3-channel float TIFF, got shape {points.shape} "
            f"dtype {points.dtype}"
        )
    if rows is not None and points.shape[0] < rows:
        raise DatasetLayoutError(
            f"SCARED point map {path} has {points.shape[0]} rows, fewer than {rows}"
        )
    depth = np.ascontiguousarray(points[:rows, :, 0], dtype=np.float32)
    depth[~(depth > 0) | ~np.isfinite(depth)] = 0.0
    return depth


def read_camera_pose(path: str | os.PathLike) -> np.ndarray:
    """The 4x4 ``camera-pose`` of a SCARED ``frame_data*.json`` (float64)."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetLayoutError(f"cannot read SCARED frame data {path}: {error}") from error
    if "camera-pose" not in data:
        raise KeyError(f"SCARED frame data {path} has no 'camera-pose' key (keys: {sorted(data)})")
    pose = np.asarray(data["camera-pose"], dtype=np.float64)
    if pose.size != 16:
        raise ValueError(f"'camera-pose' of {path} has {pose.size} values, expected 16")
    return pose.reshape(4, 4)


def load_gt_depths(
    path: str | os.PathLike,
    expected_count: int | None = None,
    split_file: str | os.PathLike | None = None,
) -> np.ndarray:
    """Exported ground-truth depths (key ``data``), memory-mapped when stored uncompressed.

    Args:
        path: ``.npz`` written by ``export_gt scared_depth`` (or any ``.npz`` / ``.npy``).
        expected_count: number of split lines the maps must match one to one.
        split_file: named in the error when the count differs.

    Returns:
        (N, H, W) float32 array (a read-only memmap for stored ``.npz`` and ``.npy`` files).
    """
    data = _load_gt_array(path, "depth")
    if data.ndim != 3:
        raise ValueError(
            f"GT depth file {path} holds an array of shape {data.shape}, expected (N, H, W)"
        )
    _check_count(data, path, expected_count, split_file, "depth maps")
    return data


def load_gt_poses(
    path: str | os.PathLike,
    expected_count: int | None = None,
    split_file: str | os.PathLike | None = None,
) -> np.ndarray:
    """Relative GT poses (key ``data``, (N, 4, 4)) as in the shipped ``gt_poses_sq{1,2}.npz``."""
    data = np.asarray(_load_gt_array(path, "pose"))
    if data.ndim != 3 or data.shape[1:] != (4, 4):
        raise ValueError(
            f"GT pose file {path} holds an array of shape {data.shape}, expected (N, 4, 4)"
        )
    _check_count(data, path, expected_count, split_file, "poses")
    return data


def _check_count(data, path, expected_count, split_file, what):
    if expected_count is not None and len(data) != expected_count:
        source = f"the split {split_file}" if split_file is not None else "the split"
        raise ValueError(
            f"GT file {path} holds {len(data)} {what} but {source} has {expected_count} lines: "
            f"it was exported from another split; re-export it for this split"
        )


def _load_gt_array(path, kind: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"GT {kind} file {path} does not exist; {_EXPORT_HINT}")
    if path.suffix == ".npy":
        return np.load(path, mmap_mode="r")
    with zipfile.ZipFile(path) as archive:
        if "data.npy" not in archive.namelist():
            raise KeyError(
                f"GT {kind} file {path} has no 'data' array (members: {archive.namelist()})"
            )
        info = archive.getinfo("data.npy")
    if info.compress_type != zipfile.ZIP_STORED:
        log.warning("%s is compressed and is read into memory at once", path)
        with np.load(path) as archive:
            return archive["data"]
    return _stored_npz_memmap(path, info)


def _stored_npz_memmap(path: Path, info: zipfile.ZipInfo) -> np.ndarray:
    """Memory-map an uncompressed ``.npy`` member of a zip in place."""
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local_header = f.read(30)
        name_length, extra_length = struct.unpack("<HH", local_header[26:30])
        f.seek(info.header_offset + 30 + name_length + extra_length)
        version = np.lib.format.read_magic(f)
        read_header = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, fortran_order, dtype = read_header(f)
        offset = f.tell()
    return np.memmap(
        path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran_order else "C"
    )


class _DirectoryIndex:
    """Existence checks from one cached ``os.listdir`` per folder (splits list ~15k frames)."""

    def __init__(self):
        self._entries: dict[Path, frozenset[str]] = {}

    def exists(self, path: Path) -> bool:
        folder = path.parent
        if folder not in self._entries:
            self._entries[folder] = (
                frozenset(os.listdir(folder)) if folder.is_dir() else frozenset()
            )
        return path.name in self._entries[folder]


class ScaredDataset(FrameSequenceDataset):
    """Samples of the frames listed in a SCARED split file.

    The split is validated on construction: every target and neighbour frame (and the
    GT files asked for) must exist; the error names the first missing file with its split
    file and line, and a root in another known layout is recognised as such.

    Args:
        root: SCARED root folder.
        split_file: split file (``datasetN/keyframeM frame side`` per line).
        height, width, frame_ids, num_scales, augment: see :class:`FrameSequenceDataset`.
        layout, image_ext: see :class:`ScaredLayout`.
        with_depth: add GT depth (from ``gt_depths`` if given, else from the TIFFs).
        with_pose: add GT camera-to-world poses from the ``frame_data`` json files.
        gt_depths: exported ``gt_depths.npz`` aligned with the split lines.
        depth_gt_native: keep GT depth at the native frame size (the evaluation protocol)
            instead of resizing it to ``height x width``.
        **kwargs: ``flip_prob`` and ``jitter`` of :class:`FrameSequenceDataset`.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split_file: str | os.PathLike,
        height: int = 256,
        width: int = 320,
        frame_ids: Sequence[int] = (0, -1, 1),
        num_scales: int = 4,
        augment: bool = False,
        layout: str | Mapping[str, str] = "afsfm",
        image_ext: str = ".png",
        with_depth: bool = False,
        with_pose: bool = False,
        gt_depths: str | os.PathLike | None = None,
        depth_gt_native: bool = False,
        **kwargs,
    ):
        super().__init__(height, width, frame_ids, num_scales, augment, **kwargs)
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetLayoutError(f"SCARED root {self.root} is not a folder")
        self.split_file = Path(split_file)
        self.layout = ScaredLayout(layout, image_ext)
        self.with_depth, self.with_pose = with_depth, with_pose
        self.lines = read_scared_split(self.split_file)
        self._check_layout(self.lines[0])
        self._check_files(use_tiffs=with_depth and gt_depths is None)
        first = self.lines[0]
        self.native_size = tuple(read_image(self._path("image", first, 0)).shape[-2:])
        self.gt_depths = None
        if with_depth and gt_depths is not None:
            self.gt_depths = load_gt_depths(gt_depths, len(self.lines), self.split_file)
        if depth_gt_native:
            self.depth_gt_size = self.native_size

    def __len__(self) -> int:
        return len(self.lines)

    def _path(self, kind: str, line: ScaredFrame, offset: int) -> Path:
        return self.layout.path(kind, self.root, line.folder, line.frame + offset, line.side)

    def _check_layout(self, first: ScaredFrame) -> None:
        expected = self._path("image", first, 0)
        if expected.is_file():
            return
        for name in LAYOUTS:
            for ext in dict.fromkeys((self.layout.image_ext, ".png", ".jpg")):
                other = ScaredLayout(name, ext)
                found = other.path("image", self.root, first.folder, first.frame, first.side)
                if found.is_file() and (name, ext) != (self.layout.name, self.layout.image_ext):
                    raise DatasetLayoutError(
                        f"{self.root} is not in {self.layout.describe()} with image_ext="
                        f"{self.layout.image_ext!r}: {expected} is missing ({first.line.where}), "
                        f"but {found} exists, which is {other.describe()}; "
                        f"pass layout={name} image_ext={ext}"
                    )
        raise DatasetLayoutError(
            f"{first.line.where}: expected {expected} in {self.layout.describe()}, and no other "
            f"known layout ({sorted(LAYOUTS)}) matches either; {self.root} contains "
            f"{folder_contents(self.root)}{_renaming_hint(first.folder)}"
        )

    def _check_files(self, use_tiffs: bool) -> None:
        index = _DirectoryIndex()
        first_missing, count = None, 0
        for line in self.lines:
            needed = [("image", offset) for offset in self.frame_ids]
            if use_tiffs:
                needed.append(("depth", 0))
            if self.with_pose:
                needed += [("pose", offset) for offset in self.frame_ids]
            for kind, offset in needed:
                path = self._path(kind, line, offset)
                if not index.exists(path):
                    count += 1
                    if first_missing is None:
                        first_missing = (line, kind, offset, path)
        if first_missing is None:
            return
        line, kind, offset, path = first_missing
        relation = (
            f"offset {offset:+d} of target frame {line.frame}" if offset else f"frame {line.frame}"
        )
        more = f"; {count - 1} more files of this split are missing" if count > 1 else ""
        hint = f"; {_EXPORT_HINT} or drop GT depth" if kind == "depth" else ""
        raise DatasetLayoutError(
            f"{line.line.where}: missing {kind} file {path} ({relation}, "
            f"{self.layout.describe(kind)}){more}{hint}{_renaming_hint(line.folder)}"
        )

    def load_color(self, index: int, offset: int) -> Tensor:
        path = self._path("image", self.lines[index], offset)
        image = read_image(path)
        if tuple(image.shape[-2:]) != self.native_size:
            raise DatasetLayoutError(
                f"frame {path} is {tuple(image.shape[-2:])}, the split's first frame is "
                f"{self.native_size}: SCARED frames must share one size"
            )
        return image

    def native_intrinsics(self, index: int) -> Tensor:
        return intrinsics_from_normalized(SCARED_K_NORMALIZED, *self.native_size)

    def load_depth(self, index: int) -> Tensor | None:
        if not self.with_depth:
            return None
        if self.gt_depths is not None:
            depth = np.array(self.gt_depths[index], dtype=np.float32)
        else:
            depth = read_scared_depth(
                self._path("depth", self.lines[index], 0), rows=self.native_size[0]
            )
        return torch.from_numpy(depth)[None]

    def load_pose(self, index: int, offset: int) -> Tensor | None:
        if not self.with_pose:
            return None
        world_to_camera = read_camera_pose(self._path("pose", self.lines[index], offset))
        return torch.from_numpy(np.linalg.inv(world_to_camera)).float()


def _renaming_hint(folder: str) -> str:
    match = SCARED_FOLDER.match(folder)
    if match and match.group(1) in ("8", "9"):
        return (
            "; note: datasets 8 and 9 ship keyframes 0..4 but the splits use 1..5, rename them "
            "(see endosfm3d.data.scared)"
        )
    return ""


class ScaredDataModule(SfMDataModule):
    """SCARED train / val / test splits (defaults: the shipped AF-SfMLearner files).

    Args:
        root: SCARED root folder.
        layout, image_ext: see :class:`ScaredLayout`.
        train_split, val_split, test_split: split file paths or shipped split names; the
            validation split may never share a line with the test split.
        depth_gt_splits, pose_gt_splits: splits whose samples carry GT depth / poses.
        gt_depths: exported ``gt_depths.npz`` of the test split (else the TIFFs are read).
        test_depth_native: keep test GT depth at 1280 x 1024 (the community protocol).
        pose_sequences: test trajectories of :meth:`trajectories` (1 = dataset5/keyframe4,
            2 = dataset3/keyframe4), scored against the shipped ``gt_poses_sq{1,2}.npz``.
        **kwargs: the arguments every dataset shares (sample size, frame ids, augmentation,
            batch sizes), see :class:`SfMDataModule`. ``test_frame_ids`` is ``(0,)`` for
            depth evaluation, ``(0, 1)`` with ``test_files_sequence{1,2}.txt`` for poses.
    """

    def __init__(
        self,
        root: str,
        layout: str | Mapping[str, str] = "afsfm",
        image_ext: str = ".png",
        train_split: str = "train_files.txt",
        val_split: str = "val_files.txt",
        test_split: str = "test_files.txt",
        depth_gt_splits: Sequence[str] = ("test",),
        pose_gt_splits: Sequence[str] = (),
        gt_depths: str | None = None,
        test_depth_native: bool = True,
        pose_sequences: Sequence[int] = (1, 2),
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.root = root
        self.layout = layout if isinstance(layout, str) else dict(layout)
        self.image_ext = image_ext
        self.split_files = {
            "train": resolve_split_file("scared", train_split),
            "val": resolve_split_file("scared", val_split),
            "test": resolve_split_file("scared", test_split),
        }
        self.depth_gt_splits, self.pose_gt_splits = tuple(depth_gt_splits), tuple(pose_gt_splits)
        self.gt_depths = gt_depths
        self.test_depth_native = test_depth_native
        self.pose_sequences = tuple(pose_sequences)
        check_disjoint_splits(self.split_files["val"], self.split_files["test"])

    def make_dataset(self, split: str) -> ScaredDataset:
        sample_arguments = self.sample_arguments(split)  # refuses an unknown split first
        return ScaredDataset(
            self.root,
            self.split_files[split],
            layout=self.layout,
            image_ext=self.image_ext,
            with_depth=split in self.depth_gt_splits,
            with_pose=split in self.pose_gt_splits,
            gt_depths=self.gt_depths if split == "test" else None,
            depth_gt_native=self.test_depth_native and split == "test",
            **sample_arguments,
        )

    def trajectories(self) -> list[Trajectory]:
        """The pose test sequences with frame pairs (f, f + 1) and the shipped relative GT.

        The shipped arrays hold ``camera-pose[f + 1] @ pinv(camera-pose[f])`` (see
        :mod:`endosfm3d.data.export_gt`); ``camera-pose`` is world-to-camera, so each entry
        maps frame f's camera into frame f + 1's. :class:`Trajectory` wants the pose of
        frame f + 1 in frame f, the inverse.
        """
        trajectories = []
        for sequence in self.pose_sequences:
            split_file = resolve_split_file("scared", f"test_files_sequence{sequence}.txt")
            try:
                dataset = ScaredDataset(
                    self.root,
                    split_file,
                    self.height,
                    self.width,
                    (0, 1),
                    self.num_scales,
                    layout=self.layout,
                    image_ext=self.image_ext,
                )
            except DatasetLayoutError as error:
                raise DatasetLayoutError(
                    f"pose sequence {sequence}: {error}; pass pose_sequences=[] to skip it"
                ) from error
            gt = load_gt_poses(
                resolve_split_file("scared", f"gt_poses_sq{sequence}.npz"), len(dataset), split_file
            )
            K = intrinsics_from_normalized(SCARED_K_NORMALIZED, self.height, self.width)
            gt_relative = torch.linalg.inv(torch.from_numpy(gt).double())
            trajectories.append(Trajectory(f"sequence{sequence}", dataset, gt_relative, K))
        return trajectories


def check_disjoint_splits(val_file: str | os.PathLike, test_file: str | os.PathLike) -> None:
    """Refuse a validation split that is, or shares a frame with, the test split.

    Checkpoints selected on test frames report optimistic numbers (a known peer problem).
    """
    if Path(val_file).resolve() == Path(test_file).resolve():
        raise ValueError(
            f"the validation split is the test split ({test_file}); pick another val_split"
        )
    test_frames = {(line.folder, line.frame) for line in read_scared_split(test_file)}
    for line in read_scared_split(val_file):
        if (line.folder, line.frame) in test_frames:
            raise ValueError(
                f"{line.line.where}: validation frame {line.folder} {line.frame} is in the test "
                f"split {test_file}; validation must not use test frames"
            )
