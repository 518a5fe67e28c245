import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from endosfm3d.geometry import compose
from endosfm3d.metrics import (
    PoseMetrics,
    accumulate_trajectory,
    ape_sim3_rmse,
    chain_snippets,
    rotation_angles,
    rotation_error,
    snippet_ate,
    snippet_ate_stats,
    snippet_rotation_error_stats,
    umeyama_sim3,
)

F64 = torch.float64


def rotation(axis, angle):
    axis = torch.tensor(axis, dtype=F64)
    return axis_angle_to_rotation_matrix((axis / axis.norm() * angle)[None])[0]


def pose(R=None, t=(0.0, 0.0, 0.0)):
    R = torch.eye(3, dtype=F64) if R is None else R
    return compose(R, torch.tensor(t, dtype=F64))


def translations(*xs):
    return torch.stack([pose(t=(x, 0.0, 0.0)) for x in xs])


def random_relative_poses(n, seed):
    g = torch.Generator().manual_seed(seed)
    R = axis_angle_to_rotation_matrix(0.1 * torch.randn(n, 3, generator=g, dtype=F64))
    return compose(R, torch.randn(n, 3, generator=g, dtype=F64))


def test_accumulate_trajectory_right_multiplies():
    rel = torch.stack([pose(rotation((0, 0, 1), math.pi / 2)), pose(t=(1.0, 0.0, 0.0))])
    traj = accumulate_trajectory(rel)
    assert traj.shape == (3, 4, 4) and traj.dtype == F64
    assert torch.equal(traj[0], torch.eye(4, dtype=F64))
    # frame 2 sits one unit along frame 1's x axis, which is world y after the 90 degree yaw
    assert torch.allclose(traj[2, :3, 3], torch.tensor([0.0, 1.0, 0.0], dtype=F64), atol=1e-15)


def test_chain_snippets_lengths_and_content():
    rel = translations(1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    snippets = chain_snippets(rel)
    # starts i = 0..N-2, min(5, N - i + 1) poses
    assert [len(s) for s in snippets] == [5, 5, 5, 4, 3]
    assert torch.allclose(snippets[1][:, 0, 3], torch.tensor([0, 2, 5, 9, 14], dtype=F64))
    assert torch.allclose(snippets[4][:, 0, 3], torch.tensor([0, 5, 11], dtype=F64))
    assert all(torch.equal(s[0], torch.eye(4, dtype=F64)) for s in snippets)
    assert [len(s) for s in chain_snippets(rel, snippet_length=3)] == [3, 3, 3, 3, 3]


def test_snippet_ate_hand_computed():
    gt = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=F64)
    pred = torch.tensor([[1.0, 1, 1], [2, 1, 1], [4, 1, 1]], dtype=F64)
    # shifted pred x = (0, 1, 3); scale = 7 / 10; residual x = (0, -0.3, 0.1)
    assert snippet_ate(gt, pred).item() == pytest.approx(math.sqrt(0.1) / 3, abs=1e-15)
    assert snippet_ate(gt.numpy(), pred.numpy()).item() == pytest.approx(math.sqrt(0.1) / 3)


def test_snippet_ate_stats_hand_computed():
    gt = translations(1.0, 1.0, 1.0)
    pred = translations(1.0, 1.0, 2.0)
    # snippet 0: gt x (0, 1, 2, 3), pred x (0, 1, 2, 4): scale 17/21,
    #   residual (0, -4, -8, 5) / 21 -> sqrt(105) / 21 / 4
    # snippet 1: gt x (0, 1, 2), pred x (0, 1, 3): sqrt(0.1) / 3
    ates = np.array([math.sqrt(105) / 21 / 4, math.sqrt(0.1) / 3])
    mean, std = snippet_ate_stats(gt, pred)
    assert mean == pytest.approx(ates.mean(), abs=1e-15)
    assert std == pytest.approx(ates.std(), abs=1e-15)


def test_snippet_ate_zero_up_to_scale():
    gt = random_relative_poses(12, seed=0)
    pred = gt.clone()
    pred[:, :3, 3] *= 0.37
    mean, std = snippet_ate_stats(gt, pred)
    assert mean == pytest.approx(0.0, abs=1e-14) and std == pytest.approx(0.0, abs=1e-14)
    assert snippet_ate_stats(gt, random_relative_poses(12, seed=1))[0] > 0.01


def test_rotation_error_identity_and_known_angles():
    eye = torch.eye(4, dtype=F64).expand(3, 4, 4)
    assert rotation_error(eye, eye).item() == 0.0
    for angle in (1e-4, 0.3, 2.0, 3.1):
        R = pose(rotation((1.0, -2.0, 0.5), angle))[None]
        assert rotation_error(R, eye[:1]).item() == pytest.approx(angle, abs=1e-12)
        assert rotation_error(eye[:1], R).item() == pytest.approx(angle, abs=1e-12)
    # R_gt @ inv(R_pred) for two yaws differing by 0.2, and the mean over poses
    gt = torch.stack([pose(rotation((0, 0, 1), 0.5)), pose(rotation((0, 1, 0), 0.4))])
    pred = torch.stack([pose(rotation((0, 0, 1), 0.3)), pose(rotation((0, 1, 0), 0.4))])
    assert torch.allclose(rotation_angles(gt, pred), torch.tensor([0.2, 0.0], dtype=F64))
    assert rotation_error(gt[:, :3, :3], pred[:, :3, :3]).item() == pytest.approx(0.1)


def test_snippet_rotation_error_hand_computed():
    a = 0.1
    gt = torch.eye(4, dtype=F64).expand(3, 4, 4)
    pred = torch.stack([pose(rotation((0, 0, 1), a))] * 3)
    # snippet 0 angles (0, a, 2a, 3a), snippet 1 (0, a, 2a): means 1.5a and a
    mean, std = snippet_rotation_error_stats(gt, pred)
    assert mean == pytest.approx(1.25 * a, abs=1e-14)
    assert std == pytest.approx(0.25 * a, abs=1e-14)


def square_with_offsets():
    """GT corners of a square; pred = GT + (0, 0, +-1) with zero mean and zero moment."""
    gt = torch.tensor([[1.0, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0]], dtype=F64)
    pred = gt + torch.tensor([[0.0, 0, 1], [0, 0, -1], [0, 0, 1], [0, 0, -1]], dtype=F64)
    return gt, pred


def test_ape_sim3_hand_computed():
    gt, pred = square_with_offsets()
    # covariance = diag(1, 1, 0) -> R = I, t = 0; scale = trace(D) / var(pred) = 2 / 3;
    # per point |(s - 1) g + s e|^2 = 2/9 + 4/9 -> RMSE sqrt(2/3)
    scale, R, t = umeyama_sim3(pred, gt)
    assert scale.item() == pytest.approx(2 / 3, abs=1e-14)
    assert torch.allclose(R, torch.eye(3, dtype=F64), atol=1e-14)
    assert torch.allclose(t, torch.zeros(3, dtype=F64), atol=1e-14)
    assert ape_sim3_rmse(gt, pred).item() == pytest.approx(math.sqrt(2 / 3), abs=1e-14)
    # the result is invariant to a similarity transform of the prediction, and takes poses
    moved = 2.5 * pred @ rotation((0.3, 1.0, -0.2), 1.1).T + torch.tensor([4.0, -1, 2], dtype=F64)
    poses = torch.eye(4, dtype=F64).repeat(4, 1, 1)
    poses[:, :3, 3] = moved
    assert ape_sim3_rmse(gt, poses).item() == pytest.approx(math.sqrt(2 / 3), abs=1e-12)


def test_umeyama_recovers_similarity_and_ape_is_zero():
    g = torch.Generator().manual_seed(3)
    src = torch.randn(20, 3, generator=g, dtype=F64)
    R_true = rotation((0.2, -0.7, 0.4), 2.3)
    t_true = torch.tensor([0.5, -3.0, 7.0], dtype=F64)
    dst = 0.25 * src @ R_true.T + t_true
    scale, R, t = umeyama_sim3(src, dst)
    assert scale.item() == pytest.approx(0.25, abs=1e-12)
    assert torch.allclose(R, R_true, atol=1e-12) and torch.allclose(t, t_true, atol=1e-12)
    assert ape_sim3_rmse(dst, src).item() == pytest.approx(0.0, abs=1e-12)


def test_umeyama_returns_a_rotation_for_a_mirrored_cloud():
    g = torch.Generator().manual_seed(4)
    src = torch.randn(10, 3, generator=g, dtype=F64)
    dst = src * torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    _, R, _ = umeyama_sim3(src, dst)
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="coincide"):
        umeyama_sim3(torch.ones(4, 3), torch.randn(4, 3))


def test_pose_metrics_matches_functions_and_accumulates():
    gt = random_relative_poses(9, seed=5)
    pred = random_relative_poses(9, seed=6)
    expected_ate = snippet_ate_stats(gt, pred)
    expected_re = snippet_rotation_error_stats(gt, pred)
    expected_ape = ape_sim3_rmse(accumulate_trajectory(gt), accumulate_trajectory(pred))

    once = PoseMetrics()
    once.update(pred, gt)
    chunks = PoseMetrics()
    chunks.update(pred[:4], gt[:4])
    chunks.update(pred[4:], gt[4:])
    # interleaved, out of order and padded with a repeat, as a DistributedSampler would deliver
    shuffled = PoseMetrics()
    odd, even = torch.arange(1, 9, 2), torch.cat([torch.arange(0, 9, 2), torch.tensor([0])])
    shuffled.update(pred[odd], gt[odd], odd)
    shuffled.update(pred[even], gt[even], even)
    for metric in (once, chunks, shuffled):
        out = metric.compute()
        assert out["snippet_ate"].item() == pytest.approx(expected_ate[0], abs=1e-14)
        assert out["snippet_ate_std"].item() == pytest.approx(expected_ate[1], abs=1e-14)
        assert out["snippet_re_mean"].item() == pytest.approx(expected_re[0], abs=1e-14)
        assert out["snippet_re_std"].item() == pytest.approx(expected_re[1], abs=1e-14)
        assert out["ape_sim3_rmse"].item() == pytest.approx(expected_ape.item(), abs=1e-12)
        assert out["rotation_error"].item() == pytest.approx(rotation_error(gt, pred).item())
        assert out["num_pairs"].item() == 9


def test_pose_metrics_rejects_gaps_and_conflicting_repeats():
    gt = random_relative_poses(4, seed=7)
    gapped = PoseMetrics()
    gapped.update(gt, gt, torch.tensor([0, 1, 3, 4]))
    with pytest.raises(ValueError, match="not consecutive"):
        gapped.compute()
    conflicting = PoseMetrics()
    conflicting.update(gt[:2], gt[:2], torch.tensor([0, 1]))
    conflicting.update(gt[2:], gt[2:], torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="different ground truth"):
        conflicting.compute()
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        PoseMetrics().update(gt[:, :3], gt[:, :3])
