"""Rendered sequences on disk, and the cache of them keyed by their config.

See the package docstring (:mod:`endosfm3d.data.synthetic`) for the layout and units.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from endosfm3d.data.base import DatasetLayoutError, read_image
from endosfm3d.data.synthetic.renderer import SequenceConfig, SyntheticSequence, render_sequence
from endosfm3d.metrics.intrinsics import intrinsics_parameters

# bump whenever rendering changes, so that cached sequences are rendered again
RENDER_VERSION = 1
FORMAT = "endosfm3d-synthetic"
META_FILE = "meta.json"
POSES_FILE = "poses.txt"
INTRINSICS_FILE = "intrinsics.txt"
# depth PNG value = round(depth_mm * DEPTH_PNG_SCALE): steps of 1/256 mm up to 255.99 mm
DEPTH_PNG_SCALE = 256.0


def frame_name(index: int) -> str:
    return f"{index:06d}.png"


def default_cache_dir() -> Path:
    return Path("~/.cache/endosfm3d/synthetic").expanduser()


def config_key(config: SequenceConfig) -> str:
    """Hex digest that changes with every field of the config and with RENDER_VERSION."""
    payload = json.dumps({"version": RENDER_VERSION, **asdict(config)}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _write_rows(path: Path, rows: Tensor) -> None:
    # 9 significant digits round-trip float32 exactly
    lines = [" ".join(f"{v:.9g}" for v in row) for row in rows.float().tolist()]
    path.write_text("\n".join(lines) + "\n")


def _read_rows(path: Path, columns: int) -> Tensor:
    if not path.is_file():
        raise DatasetLayoutError(f"missing {path}")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as error:
            raise DatasetLayoutError(f"{path}:{number}: not a list of numbers ({error})") from None
        if len(values) != columns:
            raise DatasetLayoutError(
                f"{path}:{number}: expected {columns} numbers, got {len(values)}"
            )
        rows.append(values)
    return torch.tensor(rows, dtype=torch.float32).reshape(-1, columns)


def read_poses(path: Path) -> Tensor:
    """Camera-to-world poses (F, 4, 4) float32 from one row-major 4x4 matrix per line."""
    return _read_rows(Path(path), 16).reshape(-1, 4, 4)


def read_intrinsics(path: Path) -> Tensor:
    """K (F, 3, 3) float32 from one ``fx fy cx cy`` line per frame."""
    fx, fy, cx, cy = _read_rows(Path(path), 4).unbind(-1)
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], -1).reshape(-1, 3, 3)


def read_depth(path: Path) -> Tensor:
    """Depth (1, H, W) in mm from a 16-bit PNG (0 = invalid)."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
        raise DatasetLayoutError(f"cannot read {path} as a single-channel 16-bit depth PNG")
    return torch.from_numpy(depth.astype(np.float32) / DEPTH_PNG_SCALE)[None]


def read_meta(root: Path) -> dict:
    """The meta.json of a sequence folder, checked for format and completeness."""
    path = Path(root) / META_FILE
    if not path.is_file():
        raise DatasetLayoutError(f"missing {path}: not a synthetic sequence folder")
    meta = json.loads(path.read_text())
    if meta.get("format") != FORMAT:
        raise DatasetLayoutError(f"{path}: format {meta.get('format')!r} is not {FORMAT!r}")
    return meta


def write_sequence(sequence: SyntheticSequence, root: Path) -> Path:
    """Write a sequence into folder ``root`` (created); meta.json is written last."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    images = (sequence.images * 255.0).round().clamp(0, 255).to(torch.uint8)
    depths = (sequence.depths * DEPTH_PNG_SCALE).round().clamp(0, 65535)
    for index, (image, depth) in enumerate(zip(images, depths)):
        bgr = cv2.cvtColor(image.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(root / "images" / frame_name(index)), bgr)
        cv2.imwrite(str(root / "depth" / frame_name(index)), depth[0].numpy().astype(np.uint16))
    _write_rows(root / POSES_FILE, sequence.poses.reshape(-1, 16))
    _write_rows(root / INTRINSICS_FILE, intrinsics_parameters(sequence.intrinsics))
    config = sequence.config
    meta = {
        "format": FORMAT,
        "version": RENDER_VERSION,
        "config": asdict(config),
        "num_frames": config.num_frames,
        "height": config.height,
        "width": config.width,
        "depth_png_scale": DEPTH_PNG_SCALE,
        "units": {
            "depth": "z along the optical axis in mm = png value / depth_png_scale; 0 = invalid",
            "poses": "camera-to-world 4x4, row-major, one per line; mm; x right, y down, z forward",
            "intrinsics": "fx fy cx cy per line, pixels, pixel centre of column j at u = j + 0.5",
        },
    }
    (root / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return root


def read_sequence(root: Path) -> SyntheticSequence:
    """Load a whole sequence written by :func:`write_sequence` (no albedo, no scene)."""
    root = Path(root)
    meta = read_meta(root)
    frames = range(meta["num_frames"])
    return SyntheticSequence(
        config=SequenceConfig(**meta["config"]),
        images=torch.stack([read_image(root / "images" / frame_name(i)) for i in frames]),
        depths=torch.stack([read_depth(root / "depth" / frame_name(i)) for i in frames]),
        poses=read_poses(root / POSES_FILE),
        intrinsics=read_intrinsics(root / INTRINSICS_FILE),
    )


def ensure_sequence(config: SequenceConfig, cache_dir: Path | str | None = None) -> Path:
    """Folder of the rendered sequence for ``config``, rendering it into the cache if absent.

    The folder is ``cache_dir / f"{scene}-{config_key}"``; rendering goes to a temporary
    sibling that is renamed into place, so concurrent processes never see half a sequence.
    """
    cache_dir = default_cache_dir() if cache_dir is None else Path(cache_dir).expanduser()
    root = cache_dir / f"{config.scene}-{config_key(config)}"
    if (root / META_FILE).is_file():
        return root
    cache_dir.mkdir(parents=True, exist_ok=True)
    staging = cache_dir / f".{root.name}-{uuid.uuid4().hex}"
    try:
        write_sequence(render_sequence(config), staging)
        try:
            os.rename(staging, root)
        except OSError:
            if not (root / META_FILE).is_file():
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return root
