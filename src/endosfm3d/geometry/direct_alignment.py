"""Direct alignment: a frame pair's rigid motion refined on its photometric error.

The pose net's motion is the weak part of self-supervised training from scratch: on the
synthetic benchmark a ResNet-18 pose net trained by the photometric loss explained frame
pairs no better than no motion, even at the true depth, while the same net learned the
motion quickly when it was supervised with it, and a free motion per pair reached the true
motion by gradient descent on a coarse-to-fine photometric error. So the motion can be
found per pair by optimisation and taught to the net: Wang et al. 2018 ("Learning Depth from
Monocular Videos using Direct Methods", DDVO) refine the pose net's motion with a
differentiable direct visual odometry; this is the classic Lucas-Kanade / Gauss-Newton form
of it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import rotation_matrix_to_axis_angle
from torch import Tensor

from endosfm3d.geometry.pose import pose_from_axis_angle
from endosfm3d.geometry.warp import pyramid_level, warp_image

# the finite-difference step of each motion parameter, in pixels of flow it causes
_STEP_PX = 0.1


class MotionRefinement:
    """Levenberg-Marquardt refinement of a pair's motion at a fixed depth, coarse to fine.

    It minimises the colour residual of the source warped by ``T_source_from_target``.

    The six parameters are the motion's rotation vector and translation. At each pyramid
    level (level l: the frames area-downsampled by ``2**l``, K scaled with them) it takes
    ``iterations`` damped Gauss-Newton steps on the mean squared RGB residual over the pixels
    that warp inside the source, with the Jacobian from forward differences (one warp per
    parameter); a step that does not lower the residual (on the pixels in view before and
    after it) or that loses half of them is refused, and the damping raised.
    The coarse levels see motions of many full-resolution pixels; the fine ones settle it.

    Args:
        levels: pyramid levels, coarse first.
        iterations: Gauss-Newton steps per level.
        damping: the initial Levenberg-Marquardt damping, relative to the diagonal of
            ``J^T J``.
    """

    def __init__(
        self, levels: Sequence[int] = (3, 2, 1), iterations: int = 5, damping: float = 1e-2
    ):
        if not levels or any(int(level) < 0 for level in levels):
            raise ValueError(f"levels must be non-negative pyramid levels, got {levels}")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        self.levels = tuple(int(level) for level in levels)
        self.iterations = int(iterations)
        self.damping = float(damping)

    @torch.no_grad()
    def __call__(
        self,
        target: Tensor,
        source: Tensor,
        depth: Tensor,
        T_source_from_target: Tensor,
        K_target: Tensor,
        K_source: Tensor,
    ) -> Tensor:
        """The refined ``T_source_from_target`` (B, 4, 4).

        Args:
            target: (B, 3, H, W) the frame warped into.
            source: (B, 3, H, W) the frame warped.
            depth: (B, 1, H, W) the target's depth (positive).
            T_source_from_target: (B, 4, 4) the starting motion.
            K_target: (B, 3, 3) the target's intrinsics at H x W.
            K_source: (B, 3, 3) the source's.
        """
        params = torch.cat(
            [
                rotation_matrix_to_axis_angle(T_source_from_target[:, :3, :3].float()),
                T_source_from_target[:, :3, 3].float(),
            ],
            1,
        )
        height, width = target.shape[-2:]
        for level in self.levels:
            size = (max(height // 2**level, 4), max(width // 2**level, 4))
            small_target, (K_t, K_s) = pyramid_level(
                target.float(), (K_target.float(), K_source.float()), size
            )
            small_source, small_depth = (
                F.interpolate(x.float(), size=size, mode="area") for x in (source, depth)
            )
            params = self._refine_level(params, small_target, small_source, small_depth, K_t, K_s)
        return pose_from_axis_angle(params[:, :3], params[:, 3:])

    def _refine_level(
        self, params: Tensor, target: Tensor, source: Tensor, depth: Tensor, K_t, K_s
    ) -> Tensor:
        b = params.shape[0]

        def residual(p: Tensor) -> tuple[Tensor, Tensor]:
            warped, valid = warp_image(
                source, depth, pose_from_axis_angle(p[:, :3], p[:, 3:]), K_t, K_s
            )
            return (warped - target).reshape(b, -1), valid.expand_as(target).reshape(b, -1)

        focal = K_t[:, 0, 0].clamp_min(1e-6)
        mean_depth = depth.mean((1, 2, 3))
        # a step of each parameter that moves the image by about _STEP_PX pixels
        steps = torch.stack([_STEP_PX / focal] * 3 + [_STEP_PX * mean_depth / focal] * 3, 1)
        r, mask = residual(params)

        def mean_square(x: Tensor, m: Tensor) -> Tensor:
            return (x.square() * m).sum(1) / m.sum(1).clamp_min(1.0)

        damping = torch.full((b,), self.damping, device=params.device)
        eye = torch.eye(6, device=params.device)
        for _ in range(self.iterations):
            columns = []
            for k in range(6):
                shifted = params.clone()
                shifted[:, k] += steps[:, k]
                columns.append((residual(shifted)[0] - r) / steps[:, k : k + 1])
            J = torch.stack(columns, -1) * mask[..., None]  # (B, N, 6)
            H = J.transpose(1, 2) @ J
            g = J.transpose(1, 2) @ (r * mask)[..., None]
            diagonal = torch.diagonal(H, dim1=1, dim2=2)
            damped = H + (damping[:, None] * diagonal).diag_embed() + 1e-9 * eye
            delta = -torch.linalg.solve(damped, g)[..., 0]
            candidate = params + delta
            new_r, new_valid = residual(candidate)
            # both errors on the pixels seen from both motions, so that a step cannot look
            # better by pushing pixels out of view; one that loses half of them is refused
            common = mask * new_valid
            new_error = mean_square(new_r, common)
            better = (
                (new_error < mean_square(r, common))
                & torch.isfinite(new_error)
                & (common.sum(1) >= 0.5 * mask.sum(1))
            )
            params = torch.where(better[:, None], candidate, params)
            r = torch.where(better[:, None], new_r, r)
            mask = torch.where(better[:, None], common, mask)
            damping = torch.where(better, damping / 3, damping * 4)
        return params
