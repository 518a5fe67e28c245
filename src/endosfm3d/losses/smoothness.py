"""Edge-aware smoothness of disparity."""

from __future__ import annotations

import torch
from torch import Tensor


def image_gradients(x: Tensor) -> tuple[Tensor, Tensor]:
    """Forward differences along x (B, C, H, W-1) and y (B, C, H-1, W)."""
    return x[..., :, 1:] - x[..., :, :-1], x[..., 1:, :] - x[..., :-1, :]


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """First-order disparity smoothness down-weighted at image edges (Monodepth2).

    The disparity is divided by its per-image mean first, so the term does not push the
    scale-ambiguous depth towards infinity.

    Args:
        disp: (B, 1, H, W) disparity.
        image: (B, 3, H, W) image at the same resolution.

    Returns:
        scalar loss.
    """
    disp = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    dx, dy = image_gradients(disp)
    ix, iy = image_gradients(image)
    wx = torch.exp(-ix.abs().mean(1, keepdim=True))
    wy = torch.exp(-iy.abs().mean(1, keepdim=True))
    return (dx.abs() * wx).mean() + (dy.abs() * wy).mean()
