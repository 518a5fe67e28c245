"""Trajectory evaluation: 5-frame snippet ATE, Sim(3)-aligned APE, rotation error, a Metric.

Relative-pose convention (the SfMLearner / Monodepth2 protocol the endoscopy peers use):
``rel_poses[k]`` is the pose of frame k+1 expressed in the camera frame of frame k, i.e.
``T_k_from_k+1 = inv(c2w_k) @ c2w_k+1`` (``relative_pose(c2w_k, c2w_k+1)`` in
:mod:`endosfm3d.geometry`). The peers get it from a Monodepth2-style pose net fed
``cat(frame k+1, frame k)``, and chain poses by right-multiplication,
``c2w_k+1 = c2w_k @ rel_poses[k]`` (their ``np.dot(cam_to_world, pose)``). The SCARED ground
truth ``gt_poses_sq*.npz`` holds ``T = pose[f] @ pinv(pose[f-1])`` and is chained the same way.
Ground truth and prediction must follow the same convention: snippet alignment has no rotation,
so a prediction in the inverse direction is penalised.

All computations run in float64; inputs may be tensors or numpy arrays.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

# the pose metrics of a trajectory in eval's metrics.json and the tables, in this order
# (validation logs all but ape_sim3_rmse under the same names)
POSE_COLUMNS = ("snippet_ate", "snippet_ate_std", "ape_sim3_rmse", "rotation_error")


def _as_float64(x: Tensor | np.ndarray, name: str, trailing: tuple[int, ...]) -> Tensor:
    t = torch.as_tensor(x).to(torch.float64)
    if t.ndim != len(trailing) + 1 or tuple(t.shape[1:]) != trailing:
        raise ValueError(
            f"{name} must have shape (N, {', '.join(map(str, trailing))}), got {tuple(t.shape)}"
        )
    return t


def _positions(x: Tensor | np.ndarray, name: str) -> Tensor:
    t = torch.as_tensor(x)
    if t.ndim == 3 and tuple(t.shape[1:]) == (4, 4):
        return t.to(torch.float64)[:, :3, 3]
    return _as_float64(t, name, (3,))


def accumulate_trajectory(rel_poses: Tensor | np.ndarray) -> Tensor:
    """Chain relative poses into poses relative to the first frame.

    Args:
        rel_poses: (N, 4, 4) relative poses, ``rel_poses[k] = T_k_from_k+1``.

    Returns:
        (N + 1, 4, 4) float64 poses: identity first, then ``abs[k+1] = abs[k] @ rel_poses[k]``.
    """
    rel = _as_float64(rel_poses, "rel_poses", (4, 4))
    poses = [torch.eye(4, dtype=torch.float64, device=rel.device)]
    for T in rel:
        poses.append(poses[-1] @ T)
    return torch.stack(poses)


def chain_snippets(rel_poses: Tensor | np.ndarray, snippet_length: int = 5) -> list[Tensor]:
    """The SfMLearner snippets: for each start i = 0..N-2, chain ``rel_poses[i : i+L-1]``.

    Snippet i holds ``min(L, N - i + 1)`` poses starting with the identity (full snippets of
    L poses first, shorter ones at the end: the last has 3). The positions are ``[:, :3, 3]``.

    Args:
        rel_poses: (N, 4, 4) relative poses (N >= 2), see the module convention.
        snippet_length: L, poses per snippet (5 in the protocol).

    Returns:
        N - 1 float64 tensors of shape (n_i, 4, 4).
    """
    rel = _as_float64(rel_poses, "rel_poses", (4, 4))
    if rel.shape[0] < 2:
        raise ValueError(f"need at least 2 relative poses for a snippet, got {rel.shape[0]}")
    if snippet_length < 2:
        raise ValueError(f"snippet_length must be >= 2, got {snippet_length}")
    return [accumulate_trajectory(rel[i : i + snippet_length - 1]) for i in range(len(rel) - 1)]


def snippet_ate(gt_xyz: Tensor | np.ndarray, pred_xyz: Tensor | np.ndarray) -> Tensor:
    """SfMLearner's absolute trajectory error of one snippet.

    ``pred += gt[0] - pred[0]``; ``s = sum(gt * pred) / sum(pred**2)`` (0 if the shifted
    prediction is all zeros); ``ate = sqrt(sum((s * pred - gt)**2)) / n``. The division by the
    number of points n is outside the root, so this is not an RMSE; it is kept for comparison
    with the published numbers.

    Args:
        gt_xyz: (n, 3) ground-truth positions.
        pred_xyz: (n, 3) predicted positions.

    Returns:
        Scalar float64 tensor.
    """
    gt = _as_float64(gt_xyz, "gt_xyz", (3,))
    pred = _as_float64(pred_xyz, "pred_xyz", (3,))
    if gt.shape != pred.shape:
        raise ValueError(f"gt_xyz {tuple(gt.shape)} and pred_xyz {tuple(pred.shape)} differ")
    pred = pred + (gt[0] - pred[0])
    norm = (pred**2).sum()
    scale = (gt * pred).sum() / norm if norm > 0 else norm
    return ((scale * pred - gt) ** 2).sum().sqrt() / gt.shape[0]


def snippet_ate_stats(
    gt_rel: Tensor | np.ndarray, pred_rel: Tensor | np.ndarray, snippet_length: int = 5
) -> tuple[float, float]:
    """Mean and population std (``np.std``) of :func:`snippet_ate` over all snippets.

    Args:
        gt_rel, pred_rel: (N, 4, 4) relative poses of the same frame pairs.
        snippet_length: poses per snippet.
    """
    gt_snippets, pred_snippets = _snippet_pairs(gt_rel, pred_rel, snippet_length)
    ates = torch.stack(
        [snippet_ate(g[:, :3, 3], p[:, :3, 3]) for g, p in zip(gt_snippets, pred_snippets)]
    )
    return ates.mean().item(), ates.std(correction=0).item()


def rotation_angles(gt: Tensor | np.ndarray, pred: Tensor | np.ndarray) -> Tensor:
    """Angle of the residual rotation ``R = R_gt @ inv(R_pred)`` per pose, in radians.

    As the peers' ``compute_re``: ``s = ||(R01 - R10, R12 - R21, R02 - R20)||``,
    ``c = trace(R) - 1``, angle ``arctan2(s, c)`` (both are twice sin and cos of the angle),
    in [0, pi].

    Args:
        gt, pred: (N, 4, 4) poses or (N, 3, 3) rotations.

    Returns:
        (N,) float64 angles.
    """
    R_gt = _rotations(gt, "gt")
    R_pred = _rotations(pred, "pred")
    if R_gt.shape != R_pred.shape:
        raise ValueError(f"gt {tuple(R_gt.shape)} and pred {tuple(R_pred.shape)} differ")
    R = R_gt @ torch.linalg.inv(R_pred)
    s = torch.stack(
        [R[:, 0, 1] - R[:, 1, 0], R[:, 1, 2] - R[:, 2, 1], R[:, 0, 2] - R[:, 2, 0]], -1
    ).norm(dim=-1)
    c = R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1
    return torch.atan2(s, c)


def _rotations(x: Tensor | np.ndarray, name: str) -> Tensor:
    t = torch.as_tensor(x)
    if t.ndim == 3 and tuple(t.shape[1:]) == (4, 4):
        return t.to(torch.float64)[:, :3, :3]
    return _as_float64(t, name, (3, 3))


def rotation_error(gt_rel: Tensor | np.ndarray, pred_rel: Tensor | np.ndarray) -> Tensor:
    """Mean of :func:`rotation_angles` over the given poses (radians), scalar float64."""
    return rotation_angles(gt_rel, pred_rel).mean()


def snippet_rotation_error_stats(
    gt_rel: Tensor | np.ndarray, pred_rel: Tensor | np.ndarray, snippet_length: int = 5
) -> tuple[float, float]:
    """The peers' reported rotation error: mean and population std over snippets (radians).

    Per snippet, :func:`rotation_error` of the chained rotations (the identity first included,
    so a snippet of n poses averages n angles), as AF-SfMLearner and EndoDAC compute it.
    """
    gt_snippets, pred_snippets = _snippet_pairs(gt_rel, pred_rel, snippet_length)
    errors = torch.stack([rotation_error(g, p) for g, p in zip(gt_snippets, pred_snippets)])
    return errors.mean().item(), errors.std(correction=0).item()


def _snippet_pairs(gt_rel, pred_rel, snippet_length):
    gt = _as_float64(gt_rel, "gt_rel", (4, 4))
    pred = _as_float64(pred_rel, "pred_rel", (4, 4))
    if gt.shape != pred.shape:
        raise ValueError(f"gt_rel {tuple(gt.shape)} and pred_rel {tuple(pred.shape)} differ")
    return chain_snippets(gt, snippet_length), chain_snippets(pred, snippet_length)


def umeyama_sim3(
    src: Tensor | np.ndarray, dst: Tensor | np.ndarray
) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares similarity transform (Umeyama 1991) with ``dst ~ s * R @ src + t``.

    Args:
        src: (N, 3) points to align.
        dst: (N, 3) target points.

    Returns:
        (s, R, t): scalar scale, (3, 3) proper rotation (det +1) and (3,) translation, float64.
    """
    x = _as_float64(src, "src", (3,))
    y = _as_float64(dst, "dst", (3,))
    if x.shape != y.shape:
        raise ValueError(f"src {tuple(x.shape)} and dst {tuple(y.shape)} differ")
    mean_x, mean_y = x.mean(0), y.mean(0)
    xc, yc = x - mean_x, y - mean_y
    variance_x = (xc**2).sum(-1).mean()
    if variance_x <= 0:
        raise ValueError("umeyama_sim3: the source points all coincide; no scale is defined")
    covariance = yc.T @ xc / x.shape[0]
    U, D, Vh = torch.linalg.svd(covariance)
    sign = torch.ones(3, dtype=torch.float64, device=x.device)
    if torch.linalg.det(U) * torch.linalg.det(Vh) < 0:
        sign[2] = -1.0
    R = U @ torch.diag(sign) @ Vh
    scale = (D * sign).sum() / variance_x
    return scale, R, mean_y - scale * R @ mean_x


def ape_sim3_rmse(gt_abs: Tensor | np.ndarray, pred_abs: Tensor | np.ndarray) -> Tensor:
    """Full-trajectory APE RMSE of the positions after a Sim(3) alignment of pred onto gt.

    What evo's ``evo_ape --align --correct_scale`` reports for the translation part (and what
    the EndoSfM3D reference code calls "ATE"); distinct from :func:`snippet_ate`.

    Args:
        gt_abs, pred_abs: (N, 4, 4) poses or (N, 3) positions of the same frames.

    Returns:
        Scalar float64 ``sqrt(mean(||s R p + t - g||^2))``.
    """
    gt = _positions(gt_abs, "gt_abs")
    pred = _positions(pred_abs, "pred_abs")
    scale, R, t = umeyama_sim3(pred, gt)
    aligned = scale * pred @ R.T + t
    return ((aligned - gt) ** 2).sum(-1).mean().sqrt()


class PoseMetrics(Metric):
    """Pose errors of one trajectory from its consecutive relative poses.

    ``update`` takes batches of relative poses (module convention) with their pair index in
    the trajectory; ``compute`` orders them by index and returns ``snippet_ate`` /
    ``snippet_ate_std`` (:func:`snippet_ate_stats`), ``ape_sim3_rmse`` (:func:`ape_sim3_rmse`
    of the chained trajectories), ``rotation_error`` (mean residual angle of the relative
    poses, radians), ``snippet_re_mean`` / ``snippet_re_std``
    (:func:`snippet_rotation_error_stats`) and ``num_pairs``.

    Under DDP pass ``pair_index``: a DistributedSampler interleaves pairs across processes and
    pads with repeats. Repeated indices are kept once if their ground truth agrees and rejected
    otherwise; the indices must then be consecutive. Without ``pair_index`` the arrival order
    on this process numbers the pairs.

    Args:
        snippet_length: poses per snippet for ATE and snippet rotation error.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, snippet_length: int = 5, **kwargs) -> None:
        super().__init__(**kwargs)
        self.snippet_length = snippet_length
        self.add_state("pred_rel", [], "cat")
        self.add_state("gt_rel", [], "cat")
        self.add_state("pair_index", [], "cat")
        self.add_state("num_seen", torch.zeros((), dtype=torch.long), "sum")

    def update(self, pred_rel: Tensor, gt_rel: Tensor, pair_index: Tensor | None = None) -> None:
        """Add relative poses.

        Args:
            pred_rel: (B, 4, 4) predicted ``T_k_from_k+1``.
            gt_rel: (B, 4, 4) ground truth of the same pairs.
            pair_index: (B,) int position k of each pair in the trajectory.
        """
        pred = _as_float64(pred_rel, "pred_rel", (4, 4))
        gt = _as_float64(gt_rel, "gt_rel", (4, 4))
        if pred.shape != gt.shape:
            raise ValueError(f"pred_rel {tuple(pred.shape)} and gt_rel {tuple(gt.shape)} differ")
        if pair_index is None:
            pair_index = self.num_seen + torch.arange(len(pred), device=pred.device)
        elif pair_index.shape != (len(pred),):
            raise ValueError(f"pair_index must be ({len(pred)},), got {tuple(pair_index.shape)}")
        self.pred_rel.append(pred)
        self.gt_rel.append(gt)
        self.pair_index.append(pair_index.long())
        self.num_seen += len(pred)

    def compute(self) -> dict[str, Tensor]:
        pred, gt = self._ordered_pairs()
        ate, ate_std = snippet_ate_stats(gt, pred, self.snippet_length)
        re_mean, re_std = snippet_rotation_error_stats(gt, pred, self.snippet_length)
        as_tensor = pred.new_tensor
        return {
            "snippet_ate": as_tensor(ate),
            "snippet_ate_std": as_tensor(ate_std),
            "ape_sim3_rmse": ape_sim3_rmse(accumulate_trajectory(gt), accumulate_trajectory(pred)),
            "rotation_error": rotation_error(gt, pred),
            "snippet_re_mean": as_tensor(re_mean),
            "snippet_re_std": as_tensor(re_std),
            "num_pairs": torch.tensor(len(pred)),
        }

    def _ordered_pairs(self) -> tuple[Tensor, Tensor]:
        if not self.pred_rel:
            raise RuntimeError("PoseMetrics.compute called before any update")
        index = dim_zero_cat(self.pair_index)
        pred, gt = dim_zero_cat(self.pred_rel), dim_zero_cat(self.gt_rel)
        order = torch.argsort(index, stable=True)
        index, pred, gt = index[order], pred[order], gt[order]
        first = torch.ones_like(index, dtype=torch.bool)
        first[1:] = index[1:] != index[:-1]
        repeat_of = torch.cumsum(first, 0) - 1
        if not torch.allclose(gt, gt[first][repeat_of]):
            raise ValueError(
                "PoseMetrics: a pair index occurs with different ground truth; pass pair_index "
                "when evaluating over several processes"
            )
        index, pred, gt = index[first], pred[first], gt[first]
        gaps = (index[1:] - index[:-1] != 1).nonzero().flatten()
        if len(gaps):
            k = gaps[0].item()
            raise ValueError(
                f"PoseMetrics: pair indices are not consecutive (jump from {index[k].item()} to "
                f"{index[k + 1].item()}); every pair of the trajectory is needed"
            )
        return pred, gt
