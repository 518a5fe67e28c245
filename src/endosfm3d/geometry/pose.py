"""Rigid transforms: axis-angle + translation to SE(3), inversion, relative poses."""

from __future__ import annotations

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import Tensor


def pose_from_axis_angle(axis_angle: Tensor, translation: Tensor, invert: bool = False) -> Tensor:
    """SE(3) matrices from an axis-angle rotation and a translation.

    Args:
        axis_angle: (B, 3) rotation vectors (angle = norm, in radians).
        translation: (B, 3) translations.
        invert: return the inverse transform, as Monodepth2 does for the frame that comes
            before the target.

    Returns:
        (B, 4, 4) transforms ``[R | t]``.
    """
    R = axis_angle_to_rotation_matrix(axis_angle)
    if invert:
        R = R.transpose(-1, -2)
        translation = -(R @ translation.unsqueeze(-1)).squeeze(-1)
    return compose(R, translation)


def compose(R: Tensor, t: Tensor) -> Tensor:
    """Stack (..., 3, 3) rotations and (..., 3) translations into (..., 4, 4) matrices."""
    top = torch.cat([R, t.unsqueeze(-1)], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def invert_pose(T: Tensor) -> Tensor:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    R = T[..., :3, :3].transpose(-1, -2)
    t = -(R @ T[..., :3, 3:]).squeeze(-1)
    return compose(R, t)


def relative_pose(c2w_target: Tensor, c2w_source: Tensor) -> Tensor:
    """``T_target_from_source`` from two camera-to-world poses (..., 4, 4)."""
    return invert_pose(c2w_target) @ c2w_source


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply (B, 4, 4) transforms to (B, 3, H, W) points."""
    b, _, h, w = points.shape
    flat = points.reshape(b, 3, h * w)
    out = T[:, :3, :3] @ flat + T[:, :3, 3:]
    return out.reshape(b, 3, h, w)
