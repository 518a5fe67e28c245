"""How well a video determines the focal length: the identifiability report.

Monocular video fixes the focal length only through camera rotation: under translation the
flow depends on f only through ``f * t`` (Gordon et al., "Depth from Videos in the Wild",
ICCV 2019), and even with rotation the first-order flow ``f * omega`` is absorbed by
rescaling the rotation; only the second-order term ``omega (u - c)^2 / f`` identifies f, and
a tilt of the depth map absorbs part of that. A clip of mostly forward motion therefore
leaves f undetermined, whatever method estimates it (COLMAP's reprojection error stays flat
over a wide range of fixed focals on such clips), and a focal length reported for it is a
prior, not a measurement.

:func:`focal_identifiability` measures this from a reconstruction (or from exact ground
truth): the correspondences that the depth, motion and K of frame pairs imply are re-fitted
with the focal length scaled by ``1 +- relative_change``, the motion of every pair and an
affine correction of its inverse depth (offset and tilt) free. The RMS reprojection error
that is left, in pixels, is what that focal error costs on this video: large means f is
determined, near zero means any f explains the video as well. From it,
``focal_tolerance`` is the focal error (in %) whose cost reaches ``threshold_px`` (linear in
the error for small errors), and the focal length counts as *not determined* when that
tolerance exceeds ``max_tolerance`` (%).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from endosfm3d.geometry import pixel_grid

# A focal error whose re-fitted reprojection error stays below this many pixels counts as
# undetectable: a fraction of the sub-pixel precision of dense photometric matching.
DEFAULT_THRESHOLD_PX = 0.05
# focal tolerances above this (%) are reported as "not determined by this video"
DEFAULT_MAX_TOLERANCE = 10.0


@dataclass
class IdentifiabilityReport:
    """What a focal error costs on a set of frame pairs.

    Attributes:
        relative_change: the focal error tried (0.05 = 5 %).
        residual_px: RMS reprojection error (pixels) left after re-fitting, mean of the
            ``1 + change`` and ``1 - change`` hypotheses.
        residual_px_per_pair: the same per pair.
        focal_tolerance: the focal error (%) whose re-fitted cost reaches ``threshold_px``.
        threshold_px: the detection threshold used.
        determined: ``focal_tolerance <= max_tolerance``.
        num_pairs, num_points: pairs and correspondences used.
        rotation_deg: mean rotation angle of the pairs (degrees).
        message: one line for logs and reports.
    """

    relative_change: float
    residual_px: float
    residual_px_per_pair: list[float]
    focal_tolerance: float
    threshold_px: float
    max_tolerance: float
    determined: bool
    num_pairs: int
    num_points: int
    rotation_deg: float
    message: str

    def to_dict(self) -> dict:
        return asdict(self)


def _rotation(axis_angle: Tensor) -> Tensor:
    """Rotation matrices (P, 3, 3) of axis-angle vectors (P, 3), Rodrigues' formula."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    axis = axis_angle / angle.clamp_min(1e-12)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype).expand_as(cross)
    sin, cos = angle.sin()[..., None], angle.cos()[..., None]
    return eye + sin * cross + (1 - cos) * (cross @ cross)


def _reprojection(
    params: Tensor, rays: Tensor, inv_depth: Tensor, xy: Tensor, K_source: Tensor
) -> Tensor:
    """Source pixels (P, N, 2) of target rays (N, 3) for P sets of pose + inverse-depth
    parameters (P, 9).

    ``1 / z' = 1 / z + (d0 + b x + c y) * scale`` with ``(x, y)`` the normalised pixel offsets
    from the principal point and ``scale`` the median inverse depth.
    """
    R, t = _rotation(params[:, :3]), params[:, 3:6]
    offset = params[:, 6:7] + params[:, 7:8] * xy[:, 0] + params[:, 8:9] * xy[:, 1]
    scale = inv_depth.median()
    corrected = (inv_depth + offset * scale).clamp_min(1e-3 * scale)
    points = rays / corrected[..., None]
    camera = (points @ R.transpose(1, 2) + t[:, None]) @ K_source.T
    return camera[..., :2] / camera[..., 2:3].clamp_min(1e-9)


def _refit(
    target_px: Tensor,
    rays: Tensor,
    inv_depth: Tensor,
    xy: Tensor,
    K_source: Tensor,
    start: Tensor,
    iterations: int,
) -> float:
    """Levenberg-Marquardt over the 9 pose + inverse-depth parameters, with central
    finite-difference Jacobians (all 18 probes in one batched evaluation); returns the RMS
    residual in pixels."""
    step_size = 1e-6
    probes = torch.cat([torch.eye(9), -torch.eye(9)]).to(start) * step_size

    def residual(p: Tensor) -> Tensor:
        return (_reprojection(p, rays, inv_depth, xy, K_source) - target_px).reshape(len(p), -1)

    params = start.clone()
    damping = 1e-3
    error = residual(params[None])[0]
    cost = float(error.square().sum())
    for _ in range(iterations):
        probed = residual(params + probes)
        J = ((probed[:9] - probed[9:]) / (2 * step_size)).T
        JtJ = J.T @ J
        gradient = J.T @ error
        diagonal = torch.diag(JtJ.diagonal().clamp_min(1e-12))
        improved = False
        for _ in range(8):
            step = torch.linalg.solve(JtJ + damping * diagonal, -gradient)
            candidate = params + step
            new_error = residual(candidate[None])[0]
            new_cost = float(new_error.square().sum())
            if new_cost < cost:
                params, error, cost = candidate, new_error, new_cost
                damping = max(damping / 3, 1e-9)
                improved = True
                break
            damping *= 4
        if not improved or float(step.abs().max()) < 1e-10:
            break
    return math.sqrt(cost / max(1, error.numel() // 2))


def _axis_angle(R: Tensor) -> Tensor:
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    return rotation_matrix_to_axis_angle(R[None])[0]


def focal_identifiability(
    depths: Sequence[Tensor],
    T_source_from_target: Sequence[Tensor],
    K_target: Sequence[Tensor],
    K_source: Sequence[Tensor] | None = None,
    relative_change: float = 0.05,
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    max_tolerance: float = DEFAULT_MAX_TOLERANCE,
    points_per_pair: int = 600,
    iterations: int = 25,
) -> IdentifiabilityReport:
    """What a focal error of ``relative_change`` costs on frame pairs (see the module docs).

    Args:
        depths: per pair, the target's z-depth (H, W); 0 or less = invalid.
        T_source_from_target: per pair, (4, 4) motion.
        K_target: per pair, (3, 3) intrinsics of the target, pixels of the depth map.
        K_source: per pair, the source's intrinsics (a zooming camera); default K_target.
        relative_change: the focal error tried (both signs).
        threshold_px: the reprojection error a focal error must cause to be detectable.
        max_tolerance: focal tolerances above this (%) count as not determined.
        points_per_pair: correspondences sampled on a regular grid per pair.
        iterations: Levenberg-Marquardt iterations per fit.
    """
    if not depths or not len(depths) == len(T_source_from_target) == len(K_target):
        raise ValueError(
            f"need as many depths ({len(depths)}), motions ({len(T_source_from_target)}) and "
            f"intrinsics ({len(K_target)}) as pairs, at least one"
        )
    K_source = K_target if K_source is None else K_source
    residuals, rotations, total_points = [], [], 0
    for depth, T, K_t, K_s in zip(depths, T_source_from_target, K_target, K_source):
        depth, T, K_t, K_s = (x.detach().double().cpu() for x in (depth, T, K_t, K_s))
        height, width = depth.shape[-2:]
        stride = max(1, int(math.sqrt(height * width / points_per_pair)))
        grid = pixel_grid(height, width, dtype=torch.float64)[
            :, stride // 2 :: stride, stride // 2 :: stride
        ]
        z = depth.reshape(height, width)[stride // 2 :: stride, stride // 2 :: stride]
        rays = (torch.linalg.inv(K_t) @ grid.reshape(3, -1)).T
        points = rays * z.reshape(-1, 1)
        source_points = points @ T[:3, :3].T + T[:3, 3]
        source_px = source_points @ K_s.T
        source_px = source_px[:, :2] / source_px[:, 2:3].clamp_min(1e-9)
        keep = (
            (z.reshape(-1) > 0)
            & (source_points[:, 2] > 1e-6)
            & (source_px[:, 0] >= 0)
            & (source_px[:, 0] <= width)
            & (source_px[:, 1] >= 0)
            & (source_px[:, 1] <= height)
        )
        if int(keep.sum()) < 20:
            continue
        pixels = grid.reshape(3, -1)[:, keep]
        source_px = source_px[keep]
        inv_depth = 1.0 / z.reshape(-1)[keep]
        xy = (pixels[:2].T - K_t[:2, 2]) / width
        rotation = _axis_angle(T[:3, :3])
        rotations.append(float(rotation.norm()) * 180.0 / math.pi)
        start = torch.cat([rotation, T[:3, 3], torch.zeros(3, dtype=torch.float64)])
        pair_residual = []
        for sign in (1.0, -1.0):
            scale = torch.tensor(
                [1.0 + sign * relative_change, 1.0 + sign * relative_change, 1.0],
                dtype=torch.float64,
            )
            K_t_h, K_s_h = K_t.clone(), K_s.clone()
            K_t_h[:2, :2] *= scale[:2, None]
            K_s_h[:2, :2] *= scale[:2, None]
            rays_h = (torch.linalg.inv(K_t_h) @ pixels).T
            pair_residual.append(_refit(source_px, rays_h, inv_depth, xy, K_s_h, start, iterations))
        residuals.append(sum(pair_residual) / len(pair_residual))
        total_points += pixels.shape[1]
    if not residuals:
        raise ValueError("no frame pair has 20 valid correspondences inside both images")
    residual = sum(residuals) / len(residuals)
    tolerance = math.inf if residual <= 0 else 100.0 * relative_change * threshold_px / residual
    determined = tolerance <= max_tolerance
    rotation_deg = sum(rotations) / len(rotations)
    if determined:
        message = (
            f"focal length determined to about +-{tolerance:.1f} % by this video (a "
            f"{100 * relative_change:.0f} % focal error leaves {residual:.3f} px of reprojection "
            f"error after re-fitting motion and depth tilt; mean rotation {rotation_deg:.2f} deg "
            "per pair)"
        )
    else:
        message = (
            f"focal length NOT determined by this video: a {100 * relative_change:.0f} % focal "
            f"error leaves only {residual:.4f} px of reprojection error after re-fitting motion "
            f"and depth tilt (detectable: {threshold_px} px; mean rotation {rotation_deg:.2f} deg "
            "per pair). The reported focal length is the prior / initial value, not a "
            "measurement: the camera needs to rotate (pitch, yaw) for f to be observable."
        )
    return IdentifiabilityReport(
        relative_change=relative_change,
        residual_px=residual,
        residual_px_per_pair=residuals,
        focal_tolerance=tolerance,
        threshold_px=threshold_px,
        max_tolerance=max_tolerance,
        determined=determined,
        num_pairs=len(residuals),
        num_points=total_points,
        rotation_deg=rotation_deg,
        message=message,
    )
