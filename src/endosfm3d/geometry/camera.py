"""Pinhole camera helpers: K construction, scaling, backprojection and projection.

Pixel coordinates are continuous (pixel centre of column j at u = j + 0.5); see
:mod:`endosfm3d.batch`. Under that convention resizing by a factor s scales fx, fy, cx, cy
by exactly s.
"""

from __future__ import annotations

import torch
from torch import Tensor

# the depth range of disp_to_depth: Monodepth2's, which the endoscopy methods keep (mm on
# SCARED); the model's min_depth / max_depth (conf/model/sfm.yaml)
MIN_DEPTH = 0.1
MAX_DEPTH = 150.0


def make_intrinsics(fx: Tensor, fy: Tensor, cx: Tensor, cy: Tensor) -> Tensor:
    """Build pinhole matrices with zero skew.

    Args:
        fx: (...,) horizontal focal length in pixels.
        fy: (...,) vertical focal length in pixels.
        cx: (...,) principal point, horizontal coordinate in pixels.
        cy: (...,) principal point, vertical coordinate in pixels.

    Returns:
        (..., 3, 3) intrinsics.
    """
    zero = torch.zeros_like(fx)
    one = torch.ones_like(fx)
    rows = [
        torch.stack([fx, zero, cx], -1),
        torch.stack([zero, fy, cy], -1),
        torch.stack([zero, zero, one], -1),
    ]
    return torch.stack(rows, -2)


def intrinsics_from_normalized(K_norm: Tensor, height: int, width: int) -> Tensor:
    """Multiply row 0 of a normalised K by the width and row 1 by the height.

    Args:
        K_norm: (..., 3, 3) intrinsics for an image of size 1 x 1.
        height: target image height in pixels.
        width: target image width in pixels.

    Returns:
        (..., 3, 3) intrinsics in pixels.
    """
    return scale_intrinsics(K_norm, width, height)


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """Intrinsics of the same camera after resizing the image by (sx, sy).

    Args:
        K: (..., 3, 3) intrinsics.
        sx: horizontal resize factor (new width / old width).
        sy: vertical resize factor (new height / old height).

    Returns:
        (..., 3, 3) scaled intrinsics.
    """
    scale = K.new_tensor([sx, sy, 1.0]).unsqueeze(-1)
    return K * scale


def intrinsics_pyramid(K: Tensor, num_scales: int) -> tuple[Tensor, Tensor]:
    """K and K^-1 at pyramid scales 0..S-1 (scale s has resolution / 2**s).

    Args:
        K: (..., 3, 3) intrinsics at scale 0.
        num_scales: S.

    Returns:
        (K_s, inv_K_s), each (..., S, 3, 3).
    """
    Ks = torch.stack([scale_intrinsics(K, 0.5**s, 0.5**s) for s in range(num_scales)], -3)
    return Ks, torch.linalg.inv(Ks)


def pixel_grid(height: int, width: int, *, device=None, dtype=None) -> Tensor:
    """Homogeneous pixel centres (3, H, W): rows u = j + 0.5, v = i + 0.5, 1."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], 0)


def backproject(depth: Tensor, inv_K: Tensor) -> Tensor:
    """Lift every pixel to a 3D point in the camera frame: X = depth * K^-1 [u, v, 1]^T.

    Args:
        depth: (B, 1, H, W) z-depth.
        inv_K: (B, 3, 3) inverse intrinsics.

    Returns:
        (B, 3, H, W) camera-frame points.
    """
    b, _, h, w = depth.shape
    pix = pixel_grid(h, w, device=depth.device, dtype=depth.dtype).reshape(1, 3, h * w)
    rays = inv_K @ pix.expand(b, -1, -1)
    return (rays * depth.reshape(b, 1, h * w)).reshape(b, 3, h, w)


def project(points: Tensor, K: Tensor, eps: float = 1e-7) -> tuple[Tensor, Tensor]:
    """Project camera-frame points with K.

    Args:
        points: (B, 3, H, W) points in the camera frame.
        K: (B, 3, 3) intrinsics.
        eps: lower bound on |z| to keep the division finite.

    Returns:
        pixels (B, 2, H, W) in continuous pixel coordinates, and z (B, 1, H, W).
    """
    b, _, h, w = points.shape
    cam = K @ points.reshape(b, 3, h * w)
    z = cam[:, 2:3]
    z_safe = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    pixels = cam[:, :2] / z_safe
    return pixels.reshape(b, 2, h, w), z.reshape(b, 1, h, w)


def disp_to_depth(disp: Tensor, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH):
    """Map a sigmoid disparity in [0, 1] to depth, as Monodepth2 and the peers do.

    ``s = 1/max + (1/min - 1/max) * disp``; ``depth = 1 / s``.

    Args:
        disp: sigmoid disparity in [0, 1], any shape.
        min_depth: the depth of disparity 1.
        max_depth: the depth of disparity 0.

    Returns:
        (scaled_disp, depth), same shape as ``disp``.
    """
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled
