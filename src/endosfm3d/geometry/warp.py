"""Inverse warping of a source image into the target view.

Sampling convention: pixel coordinates are continuous (pixel centres at j + 0.5, see
:mod:`endosfm3d.batch`), normalised with ``x_n = 2 u / W - 1`` and sampled with
``grid_sample(align_corners=False)``. The peers mix ``align_corners=True`` with K matrices
built for the other convention, which shifts the warp by half a pixel per pyramid level and
changed results across PyTorch versions; here both sides agree, and tests check that an
identity warp returns the image exactly.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from endosfm3d.geometry.camera import backproject, pixel_grid, project, scale_intrinsics
from endosfm3d.geometry.pose import transform_points


def sample(image: Tensor, pixels: Tensor, padding_mode: str = "border") -> Tensor:
    """Bilinearly sample ``image`` at continuous pixel coordinates.

    Args:
        image: (B, C, Hs, Ws) source image.
        pixels: (B, 2, H, W) where to sample, in the source's pixel coordinates.
        padding_mode: ``grid_sample`` padding for samples outside the image.

    Returns:
        (B, C, H, W) sampled values.
    """
    _, _, hs, ws = image.shape
    size = pixels.new_tensor([ws, hs]).view(1, 2, 1, 1)
    grid = (2.0 * pixels / size - 1.0).permute(0, 2, 3, 1)
    return F.grid_sample(
        image, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False
    )


def reproject(depth: Tensor, T_source_from_target: Tensor, K_target: Tensor, K_source: Tensor):
    """Where each target pixel lands in the source view: ``z' p' = K_s (R K_t^-1 z p + t)``.

    Args:
        depth: (B, 1, H, W) target depth.
        T_source_from_target: (B, 4, 4) transform from the target to the source camera frame.
        K_target: (B, 3, 3) intrinsics of the target (it is backprojected with them).
        K_source: (B, 3, 3) intrinsics of the source (equal to ``K_target`` for one camera).

    Returns:
        source pixel coordinates (B, 2, H, W) and source-frame depth (B, 1, H, W).
    """
    points = backproject(depth, torch.linalg.inv(K_target))
    return project(transform_points(T_source_from_target, points), K_source)


def warp_image(
    source: Tensor,
    depth: Tensor,
    T_source_from_target: Tensor,
    K: Tensor,
    K_source: Tensor | None = None,
    padding_mode: str = "border",
) -> tuple[Tensor, Tensor]:
    """Synthesise the target view from a source image, the target depth and the motion.

    Args:
        source: (B, C, H, W) source image.
        depth: (B, 1, H, W) target depth.
        T_source_from_target: (B, 4, 4).
        K: (B, 3, 3) intrinsics of the target at this resolution (it is backprojected with
            them).
        K_source: (B, 3, 3) intrinsics of the source (it is projected with them); None: the
            same camera, ``K``. A zooming camera has a different K per frame.
        padding_mode: ``grid_sample`` padding.

    Returns:
        warped image (B, C, H, W) and a validity mask (B, 1, H, W): the sample fell inside the
        source image in front of the camera.
    """
    pixels, z = reproject(depth, T_source_from_target, K, K if K_source is None else K_source)
    warped = sample(source, pixels, padding_mode)
    _, _, h, w = source.shape
    inside = (
        (pixels[:, 0:1] >= 0)
        & (pixels[:, 0:1] <= w)
        & (pixels[:, 1:2] >= 0)
        & (pixels[:, 1:2] <= h)
    )
    return warped, (inside & (z > 0)).to(source.dtype)


def pyramid_level(
    image: Tensor, intrinsics: Sequence[Tensor], size: Sequence[int]
) -> tuple[Tensor, list[Tensor]]:
    """An image area-downsampled to ``size`` with its intrinsics scaled to match.

    With continuous pixel coordinates (see :mod:`endosfm3d.batch`) resizing scales K's rows
    by exactly w / W and h / H.

    Args:
        image: (B, C, H, W).
        intrinsics: each (B, 3, 3) at H x W.
        size: (h, w) of the level.
    """
    height, width = image.shape[-2:]
    h, w = int(size[0]), int(size[1])
    small = F.interpolate(image, size=(h, w), mode="area")
    return small, [scale_intrinsics(K, w / width, h / height) for K in intrinsics]


def warp_by_flow(image: Tensor, flow: Tensor, padding_mode: str = "border") -> Tensor:
    """Sample ``image`` at ``pixel + flow`` (flow (B, 2, H, W) in pixels)."""
    _, _, h, w = flow.shape
    grid = pixel_grid(h, w, device=flow.device, dtype=flow.dtype)[:2]
    return sample(image, grid.unsqueeze(0) + flow, padding_mode)
