"""Camera trajectory from chained relative poses, with a skip-one consistency check.

Convention (:mod:`endosfm3d.metrics.pose`): ``rel[k] = T_k_from_k+1``, the pose of frame
k + 1 in frame k's camera, chained as ``c2w[k + 1] = c2w[k] @ rel[k]`` from the identity,
so the trajectory is expressed in the first frame's camera
(:func:`endosfm3d.metrics.pose.accumulate_trajectory`).

Consistency check (``trajectory_refine``): with the direct predictions of every pair
(k, k + 1) and every skip-one pair (k, k + 2), pair k has up to three estimates of
``T_k_from_k+1``:

1. the direct prediction ``rel[k]``;
2. via the skip-one pair starting at k: ``skip[k] @ inv(rel[k + 1])``;
3. via the skip-one pair ending at k + 1: ``inv(rel[k - 1]) @ skip[k - 1]``.

Two estimates agree when their rotations differ by at most ``rot_tol_deg`` and their
translations by at most ``trans_tol`` times the pair's typical translation length. The
estimate that agrees with the most others (ties: the direct one) is the anchor; the estimates
that agree with it are averaged (mean translation, rotation = the mean rotation matrix
projected onto SO(3)). When the anchor is not the direct prediction, or the direct one
disagrees with it, the pair is flagged ``inconsistent``; a pair whose estimates all
disagree keeps its direct prediction and is flagged ``unresolved``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from endosfm3d.geometry import compose, invert_pose
from endosfm3d.metrics.pose import rotation_angles


@dataclass
class ConsistencyReport:
    """Outcome of :func:`consistent_relative_poses`.

    Attributes:
        status: per pair, "consistent", "inconsistent" (direct estimate replaced) or
            "unresolved" (no two estimates agree; the direct one is kept).
        loop_rotation_deg: per skip-one triplet k, the rotation angle of
            ``inv(skip[k]) @ rel[k] @ rel[k + 1]`` in degrees.
        loop_translation: the same loop's translation length over the mean pair translation.
        num_estimates: per pair, how many estimates were available.
    """

    status: list[str] = field(default_factory=list)
    loop_rotation_deg: list[float] = field(default_factory=list)
    loop_translation: list[float] = field(default_factory=list)
    num_estimates: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        flagged = [k for k, s in enumerate(self.status) if s != "consistent"]
        return {
            "method": "skip-one loop check; see endosfm3d.recon.trajectory",
            "num_pairs": len(self.status),
            "flagged_pairs": flagged,
            "status": self.status,
            "loop_rotation_deg": self.loop_rotation_deg,
            "loop_translation_relative": self.loop_translation,
        }


def _mean_pose(poses: Tensor) -> Tensor:
    """Average (M, 4, 4) rigid transforms: mean translation, chordal-mean rotation."""
    U, _, Vh = torch.linalg.svd(poses[:, :3, :3].mean(0))
    sign = torch.ones(3, dtype=poses.dtype)
    sign[2] = torch.sign(torch.linalg.det(U @ Vh))
    return compose(U @ torch.diag(sign) @ Vh, poses[:, :3, 3].mean(0))


def _agreement(poses: Tensor, rot_tol_deg: float, trans_tol: float) -> Tensor:
    """(M, M) bool: estimates i and j agree within the tolerances."""
    m = len(poses)
    first = poses.repeat_interleave(m, 0)
    second = poses.repeat(m, 1, 1)
    angle = torch.rad2deg(rotation_angles(first, second)).reshape(m, m)
    t = poses[:, :3, 3]
    length = t.norm(dim=-1).mean().clamp_min(1e-12)
    gap = (t[:, None] - t[None]).norm(dim=-1) / length
    return (angle <= rot_tol_deg) & (gap <= trans_tol)


def consistent_relative_poses(
    rel: Tensor, skip: Tensor, rot_tol_deg: float = 2.0, trans_tol: float = 0.5
) -> tuple[Tensor, ConsistencyReport]:
    """Check and average consecutive relative poses against skip-one predictions.

    Args:
        rel: (N, 4, 4) direct ``T_k_from_k+1``.
        skip: (N - 1, 4, 4) direct ``T_k_from_k+2``.
        rot_tol_deg: rotation agreement tolerance in degrees.
        trans_tol: translation agreement tolerance, relative to the estimates' mean length.

    Returns:
        refined (N, 4, 4) float64 relative poses and the report (see the module docs).
    """
    rel = torch.as_tensor(rel, dtype=torch.float64)
    skip = torch.as_tensor(skip, dtype=torch.float64)
    n = len(rel)
    if skip.shape != (max(n - 1, 0), 4, 4):
        raise ValueError(
            f"skip must be ({n - 1}, 4, 4) for {n} relative poses, got {tuple(skip.shape)}"
        )
    inv_rel = invert_pose(rel)
    report = ConsistencyReport()
    if n >= 2:
        loops = invert_pose(skip) @ rel[:-1] @ rel[1:]
        report.loop_rotation_deg = torch.rad2deg(
            rotation_angles(loops, torch.eye(4, dtype=torch.float64).expand(n - 1, 4, 4))
        ).tolist()
        mean_length = rel[:, :3, 3].norm(dim=-1).mean().clamp_min(1e-12)
        report.loop_translation = (loops[:, :3, 3].norm(dim=-1) / mean_length).tolist()
    refined = rel.clone()
    for k in range(n):
        estimates = [rel[k]]
        if k + 1 < n:
            estimates.append(skip[k] @ inv_rel[k + 1])
        if k >= 1:
            estimates.append(inv_rel[k - 1] @ skip[k - 1])
        estimates = torch.stack(estimates)
        report.num_estimates.append(len(estimates))
        agree = _agreement(estimates, rot_tol_deg, trans_tol)
        support = agree.sum(1)
        # argmax returns the first maximum: the direct estimate wins ties
        anchor = int(torch.argmax(support))
        if support[anchor] < 2:
            report.status.append("consistent" if len(estimates) == 1 else "unresolved")
            continue
        refined[k] = _mean_pose(estimates[agree[anchor]])
        direct_agrees = bool(agree[anchor, 0])
        report.status.append("consistent" if direct_agrees else "inconsistent")
    return refined, report
