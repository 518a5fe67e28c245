"""Reconstruction files: 16-bit depth PNGs, PLY point clouds, TUM and 4x4 trajectories, JSON.

Units and conventions of what :func:`endosfm3d.recon.reconstruct` writes:

* depth PNG: uint16, ``value * DEPTH_UNIT_MM`` = z-depth in mm (0.01 mm per count, so
  0..655.35 mm; larger depths saturate), 0 = invalid (outside the endoscope mask or the
  depth range);
* PLY: ``binary_little_endian 1.0`` (or ``ascii``) with float ``x y z`` and uchar
  ``red green blue`` vertex properties;
* TUM trajectory: one ``timestamp tx ty tz qx qy qz qw`` line per frame (camera-to-world,
  Hamilton quaternion with the scalar last), ``#`` comment lines allowed;
* 4x4 trajectory: one row-major camera-to-world matrix (16 numbers) per line.

Numbers are written with 17 significant digits, so float64 values read back exactly.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion
from torch import Tensor

from endosfm3d.geometry import compose

DEPTH_UNIT_MM = 0.01
DEPTH_MAX_COUNT = 65535

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _format(value: float) -> str:
    return f"{value:.17g}"


def write_depth_png(path: str | Path, depth_mm: Tensor | np.ndarray) -> None:
    """Write (H, W) or (1, H, W) depth in mm as a uint16 PNG of ``DEPTH_UNIT_MM`` steps.

    Non-finite and non-positive depths become 0 (invalid); depths above
    ``DEPTH_MAX_COUNT * DEPTH_UNIT_MM`` saturate.
    """
    depth = np.asarray(
        torch.as_tensor(depth_mm).detach().cpu().float().squeeze(0).numpy(), np.float64
    )
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W) or (1, H, W), got {depth.shape}")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    counts = np.clip(np.rint(depth / DEPTH_UNIT_MM), 0, DEPTH_MAX_COUNT).astype(np.uint16)
    if not cv2.imwrite(str(path), counts):
        raise OSError(f"cannot write depth PNG {path}")


def read_depth_png(path: str | Path) -> Tensor:
    """Depth (1, H, W) float32 in mm from a PNG written by :func:`write_depth_png`."""
    counts = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if counts is None:
        raise FileNotFoundError(f"cannot read depth PNG {path} (missing or corrupt)")
    if counts.dtype != np.uint16 or counts.ndim != 2:
        raise ValueError(
            f"{path} is not a single-channel 16-bit depth PNG ({counts.dtype}, {counts.shape})"
        )
    return torch.from_numpy(counts.astype(np.float32) * DEPTH_UNIT_MM)[None]


def write_ply(
    path: str | Path,
    points: Tensor | np.ndarray,
    colours: Tensor | np.ndarray | None = None,
    binary: bool = True,
) -> None:
    """Write a point cloud as PLY.

    Args:
        points: (N, 3) coordinates (stored as float32).
        colours: (N, 3) RGB in [0, 1] (stored as uchar), or None for no colour.
        binary: ``binary_little_endian`` (else ``ascii``).
    """
    xyz = np.asarray(torch.as_tensor(points).detach().cpu().numpy(), np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colours is not None:
        rgb = np.asarray(torch.as_tensor(colours).detach().cpu().float().numpy()).reshape(-1, 3)
        if len(rgb) != len(xyz):
            raise ValueError(f"{len(xyz)} points but {len(rgb)} colours")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(xyz), dtype=fields)
    for i, axis in enumerate("xyz"):
        vertices[axis] = xyz[:, i]
    if colours is not None:
        for i, channel in enumerate(("red", "green", "blue")):
            vertices[channel] = np.clip(np.rint(rgb[:, i] * 255.0), 0, 255).astype(np.uint8)
    kinds = {"<f4": "float", "u1": "uchar"}
    header = [
        "ply",
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
        "comment written by endosfm3d",
        f"element vertex {len(xyz)}",
        *(f"property {kinds[kind]} {name}" for name, kind in fields),
        "end_header",
    ]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            f.write(vertices.tobytes())
        else:
            columns = [vertices[name] for name, _ in fields]
            lines = (" ".join(str(c[i]) for c in columns) for i in range(len(vertices)))
            f.write(("\n".join(lines) + ("\n" if len(vertices) else "")).encode("ascii"))


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Vertex properties of a PLY file (ascii or binary little endian) by name.

    Only the ``vertex`` element is read; it must come first, and list properties are not
    supported (point clouds have none).
    """
    path = Path(path)
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file (no 'ply' magic line)")
        fmt, count, properties = None, None, []
        for number, raw in enumerate(f, 2):
            words = raw.decode("ascii", errors="replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                if count is not None:
                    raise ValueError(f"{path}:{number}: only a single vertex element is supported")
                if words[1] != "vertex":
                    raise ValueError(
                        f"{path}:{number}: first element is {words[1]!r}, expected 'vertex'"
                    )
                count = int(words[2])
            elif words[0] == "property":
                if words[1] == "list" or words[1] not in _PLY_TYPES:
                    raise ValueError(
                        f"{path}:{number}: unsupported property {' '.join(words[1:])!r}"
                    )
                properties.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError(f"{path}:{number}: unexpected header line {raw.strip()!r}")
        else:
            raise ValueError(f"{path}: header has no end_header line")
        if fmt not in ("ascii", "binary_little_endian") or count is None:
            raise ValueError(
                f"{path}: need format ascii or binary_little_endian and a vertex element"
            )
        if fmt == "ascii":
            rows = [f.readline().split() for _ in range(count)]
            if any(len(r) != len(properties) for r in rows):
                raise ValueError(f"{path}: a vertex line does not have {len(properties)} values")
            table = np.array(rows, dtype=np.float64).reshape(count, len(properties))
            return {name: table[:, i].astype(kind) for i, (name, kind) in enumerate(properties)}
        dtype = np.dtype([(name, "<" + kind) for name, kind in properties])
        data = f.read(dtype.itemsize * count)
        if len(data) != dtype.itemsize * count:
            raise ValueError(f"{path}: truncated, expected {count} vertices")
        vertices = np.frombuffer(data, dtype=dtype)
        return {name: vertices[name].copy() for name, _ in properties}


def write_tum(path: str | Path, timestamps, poses: Tensor) -> None:
    """Write camera-to-world poses (N, 4, 4) in TUM format, one line per timestamp."""
    poses = torch.as_tensor(poses, dtype=torch.float64)
    timestamps = [float(t) for t in timestamps]
    if len(timestamps) != len(poses):
        raise ValueError(f"{len(timestamps)} timestamps but {len(poses)} poses")
    wxyz = rotation_matrix_to_quaternion(poses[:, :3, :3].contiguous(), eps=1e-300)
    # one hemisphere (w >= 0) so that equal rotations give equal lines
    wxyz = torch.where(wxyz[:, :1] < 0, -wxyz, wxyz)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T, q in zip(timestamps, poses, wxyz):
        values = [t, *T[:3, 3].tolist(), *q[1:].tolist(), q[0].item()]
        lines.append(" ".join(_format(v) for v in values))
    Path(path).write_text("\n".join(lines) + "\n")


def _number_rows(path: Path, columns: int) -> list[list[float]]:
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file {path} does not exist")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError as error:
            raise ValueError(f"{path}:{number}: not a list of numbers ({error})") from None
        if len(values) != columns:
            raise ValueError(f"{path}:{number}: expected {columns} numbers, got {len(values)}")
        rows.append(values)
    return rows


def read_tum(path: str | Path) -> tuple[Tensor, Tensor]:
    """Timestamps (N,) and camera-to-world poses (N, 4, 4), float64, from a TUM file."""
    rows = torch.tensor(_number_rows(Path(path), 8), dtype=torch.float64).reshape(-1, 8)
    xyzw = rows[:, 4:]
    norm = xyzw.norm(dim=-1, keepdim=True)
    if (norm < 1e-6).any():
        raise ValueError(f"{path}: a quaternion has zero norm")
    wxyz = torch.cat([xyzw[:, 3:], xyzw[:, :3]], -1) / norm
    return rows[:, 0], compose(quaternion_to_rotation_matrix(wxyz), rows[:, 1:4])


def write_matrices(path: str | Path, poses: Tensor) -> None:
    """Write (N, 4, 4) poses, one row-major matrix (16 numbers) per line."""
    rows = torch.as_tensor(poses, dtype=torch.float64).reshape(-1, 16).tolist()
    Path(path).write_text("".join(" ".join(_format(v) for v in row) + "\n" for row in rows))


def read_matrices(path: str | Path) -> Tensor:
    """(N, 4, 4) float64 poses from :func:`write_matrices`' format."""
    return torch.tensor(_number_rows(Path(path), 16), dtype=torch.float64).reshape(-1, 4, 4)


def write_json(path: str | Path, payload: dict) -> None:
    """Write JSON with NaN / inf replaced by null (strict JSON readers reject them)."""

    def clean(value):
        if isinstance(value, dict):
            return {str(k): clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        if isinstance(value, float) and not math.isfinite(value):
            return None
        return value

    Path(path).write_text(json.dumps(clean(payload), indent=2) + "\n")
