"""What the viewer shows, read from a ``reconstruct`` output folder or a training run folder.

Nothing here needs viser: the folders are read into plain arrays, and the camera frustums
are computed from each frame's own intrinsics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endosfm3d.callbacks.images import TRAJECTORY_FORMAT
from endosfm3d.metrics import intrinsics_parameters
from endosfm3d.recon import io

RECONSTRUCTION_FILES = ("cloud.ply", "trajectory_tum.txt", "intrinsics.json", "reconstruction.json")


@dataclass
class Reconstruction:
    """A ``reconstruct`` output folder (layout: :mod:`endosfm3d.recon.pipeline`).

    Attributes:
        folder: the folder.
        points: (N, 3) float32 fused cloud, first camera's frame (x right, y down, z forward).
        colours: (N, 3) uint8 RGB of the points.
        c2w: (F, 4, 4) float64 camera-to-world pose of every selected frame.
        timestamps: (F,) seconds (or frame indices for a folder of frames without fps).
        frame_indices: (F,) index of each selected frame in the video.
        K: (F, 3, 3) each frame's intrinsics, in pixels of ``image_size``: the prediction of
            the pair (frame, next frame), the last frame that of the last pair; the K used
            for the cloud where the model predicts none or K was given.
        image_size: (H, W) the intrinsics refer to (the input video's frames).
        intrinsics: ``intrinsics.json``.
        summary: ``reconstruction.json``.
    """

    folder: Path
    points: np.ndarray
    colours: np.ndarray
    c2w: np.ndarray
    timestamps: np.ndarray
    frame_indices: list[int]
    K: np.ndarray
    image_size: tuple[int, int]
    intrinsics: dict
    summary: dict

    @property
    def source_name(self) -> str:
        """File name of the input video (or frame folder)."""
        return Path(self.summary.get("input", "?")).name

    @property
    def voxel_size(self) -> float | None:
        return self.summary.get("cloud", {}).get("voxel_size")

    def frame_path(self, position: int) -> Path | None:
        """The RGB frame at the network size (reconstructions before ``frames/``: None)."""
        path = self.folder / "frames" / f"{self.frame_indices[position]:06d}.jpg"
        return path if path.is_file() else None

    def depth_path(self, position: int) -> Path:
        return self.folder / "depth" / f"{self.frame_indices[position]:06d}.png"

    def depth_color_path(self, position: int) -> Path:
        return self.folder / "depth_color" / f"{self.frame_indices[position]:06d}.png"


def is_reconstruction(folder: str | Path) -> bool:
    return all((Path(folder) / name).is_file() for name in RECONSTRUCTION_FILES)


def _K(values: dict) -> np.ndarray:
    return np.array(
        [[values["fx"], 0.0, values["cx"]], [0.0, values["fy"], values["cy"]], [0.0, 0.0, 1.0]]
    )


def frame_intrinsics(intrinsics: dict, num_frames: int) -> np.ndarray:
    """(F, 3, 3) per-frame K from ``intrinsics.json`` (see :class:`Reconstruction`)."""
    pairs = intrinsics.get("per_pair") or []
    if not pairs:
        return np.repeat(_K(intrinsics["K"])[None], num_frames, 0)
    if len(pairs) != num_frames - 1:
        raise ValueError(
            f"intrinsics.json has {len(pairs)} frame pairs for {num_frames} frames; "
            f"expected {num_frames - 1}"
        )
    return np.stack([_K(pairs[min(k, len(pairs) - 1)]) for k in range(num_frames)])


def load_reconstruction(folder: str | Path) -> Reconstruction:
    """Read a ``reconstruct`` output folder; errors name the missing or inconsistent file."""
    folder = Path(folder)
    missing = [name for name in RECONSTRUCTION_FILES if not (folder / name).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{folder} is not a reconstruction folder (no {', '.join(missing)}); "
            "make one with python -m endosfm3d.reconstruct"
        )
    vertices = io.read_ply(folder / "cloud.ply")
    points = np.stack([vertices[a] for a in "xyz"], 1).astype(np.float32)
    if all(c in vertices for c in ("red", "green", "blue")):
        colours = np.stack([vertices[c] for c in ("red", "green", "blue")], 1).astype(np.uint8)
    else:
        colours = np.full_like(points, 200, dtype=np.uint8)
    timestamps, c2w = io.read_tum(folder / "trajectory_tum.txt")
    frame_indices = sorted(int(p.stem) for p in (folder / "depth").glob("*.png"))
    if len(frame_indices) != len(c2w):
        raise ValueError(
            f"{folder}: {len(c2w)} poses in trajectory_tum.txt but {len(frame_indices)} "
            "depth maps in depth/"
        )
    intrinsics = json.loads((folder / "intrinsics.json").read_text())
    height, width = intrinsics["input_size"]
    return Reconstruction(
        folder=folder,
        points=points,
        colours=colours,
        c2w=c2w.numpy(),
        timestamps=timestamps.numpy(),
        frame_indices=frame_indices,
        K=frame_intrinsics(intrinsics, len(c2w)),
        image_size=(int(height), int(width)),
        intrinsics=intrinsics,
        summary=json.loads((folder / "reconstruction.json").read_text()),
    )


def subsample(count: int, budget: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``budget`` of ``count`` items, drawn without replacement."""
    if budget < 1:
        raise ValueError(f"the point budget must be >= 1, got {budget}")
    if count <= budget:
        return np.arange(count)
    return np.sort(np.random.default_rng(seed).choice(count, budget, replace=False))


def frustum_corners(K: np.ndarray, image_size: tuple[int, int], depth: float) -> np.ndarray:
    """(4, 3) image corners at z = ``depth`` in the camera's frame (x right, y down, z
    forward): top-left, top-right, bottom-right, bottom-left. Pixel coordinates are
    continuous (the image spans [0, W] x [0, H]), so an off-centre principal point gives an
    oblique frustum and a longer focal length a narrower one."""
    height, width = image_size
    u = np.array([0.0, width, width, 0.0])
    v = np.array([0.0, 0.0, height, height])
    fx, fy, cx, cy = intrinsics_parameters(K)
    x = (u - cx) / fx
    y = (v - cy) / fy
    return np.stack([x, y, np.ones(4)], 1) * depth


def frustum_segments(K: np.ndarray, image_size: tuple[int, int], depth: float) -> np.ndarray:
    """(10, 2, 3) line segments of a camera drawn at ``depth``, in its own frame: apex to the
    four corners, the image rectangle, and a triangle on the top edge that marks "up"."""
    corners = frustum_corners(K, image_size, depth)
    apex = np.zeros(3)
    top_left, top_right = corners[0], corners[1]
    middle = (top_left + top_right) / 2
    height = np.array([0.0, -0.25 * np.linalg.norm(top_right - top_left), 0.0])
    tip = middle + height
    segments = [(apex, c) for c in corners]
    segments += [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    segments += [
        (top_left + (middle - top_left) * 0.5, tip),
        (tip, top_right + (middle - top_right) * 0.5),
    ]
    return np.array(segments)


def transform(c2w: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (..., 3) in a camera's frame moved to the world by its (4, 4) pose."""
    return points @ c2w[:3, :3].T + c2w[:3, 3]


@dataclass
class Validation:
    """One validation's snippet trajectories, from ``val_trajectory_step_XXXXXX.json``.

    Attributes:
        step: the optimiser step of the validation.
        gt, pred: (snippets, frames, 3) camera centres in the GT's world frame.
        alignment, units: how ``pred`` was placed on ``gt``, and the units.
        panel: the validation depth panel PNG of the same step, where it exists.
    """

    step: int
    gt: np.ndarray
    pred: np.ndarray
    alignment: str
    units: str
    panel: Path | None = None


@dataclass
class TrainingRun:
    """A training run folder's validations, oldest first."""

    folder: Path
    validations: list[Validation] = field(default_factory=list)


def is_training_run(folder: str | Path) -> bool:
    return any((Path(folder) / "images").glob("val_trajectory_step_*.json"))


def load_training_run(folder: str | Path) -> TrainingRun:
    """Read every ``images/val_trajectory_step_*.json`` of a run folder (ImageLogger's)."""
    folder = Path(folder)
    validations = []
    for path in sorted((folder / "images").glob("val_trajectory_step_*.json")):
        record = json.loads(path.read_text())
        if record.get("format") != TRAJECTORY_FORMAT:
            raise ValueError(
                f"{path}: format {record.get('format')!r}, expected {TRAJECTORY_FORMAT}"
            )
        panel = folder / "images" / f"val_step_{record['step']:06d}.png"
        validations.append(
            Validation(
                step=int(record["step"]),
                gt=np.asarray(record["gt"], dtype=np.float64).reshape(
                    -1, len(record["frame_ids"]), 3
                ),
                pred=np.asarray(record["pred"], dtype=np.float64).reshape(
                    -1, len(record["frame_ids"]), 3
                ),
                alignment=record["alignment"],
                units=record["units"],
                panel=panel if panel.is_file() else None,
            )
        )
    if not validations:
        raise FileNotFoundError(
            f"{folder} has no images/val_trajectory_step_*.json: the run's validations had no "
            "GT poses, ran without the image callback (callbacks=images), or predate it"
        )
    validations.sort(key=lambda v: v.step)
    return TrainingRun(folder, validations)
