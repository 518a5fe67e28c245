"""Skip-one consistency check of relative poses."""

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from endosfm3d.geometry import compose, invert_pose
from endosfm3d.metrics.pose import accumulate_trajectory
from endosfm3d.recon.trajectory import consistent_relative_poses


def _smooth_path(n: int) -> torch.Tensor:
    """Camera-to-world poses (n, 4, 4) moving forward while turning."""
    k = torch.arange(n, dtype=torch.float64)
    axis_angle = torch.stack([0.02 * k, 0.03 * torch.sin(k / 3), 0.01 * k], -1)
    translation = torch.stack([torch.sin(k / 4), 0.2 * k, 2.0 * k], -1)
    return compose(axis_angle_to_rotation_matrix(axis_angle), translation)


def _pairs(c2w: torch.Tensor):
    rel = invert_pose(c2w[:-1]) @ c2w[1:]
    skip = invert_pose(c2w[:-2]) @ c2w[2:]
    return rel, skip


def test_consistent_poses_are_unchanged():
    c2w = _smooth_path(8)
    rel, skip = _pairs(c2w)
    refined, report = consistent_relative_poses(rel, skip)
    assert torch.allclose(refined, rel, atol=1e-12)
    assert report.status == ["consistent"] * 7
    assert max(report.loop_rotation_deg) < 1e-5 and max(report.loop_translation) < 1e-9
    assert report.num_estimates == [2, 3, 3, 3, 3, 3, 2]
    assert torch.allclose(accumulate_trajectory(refined), invert_pose(c2w[:1]) @ c2w, atol=1e-9)


def test_an_outlier_pair_is_flagged_and_replaced():
    c2w = _smooth_path(8)
    rel, skip = _pairs(c2w)
    corrupted = rel.clone()
    corrupted[3] = rel[3] @ compose(
        axis_angle_to_rotation_matrix(
            torch.tensor([[0.0, math.radians(10), 0.0]], dtype=torch.float64)
        )[0],
        torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
    )
    refined, report = consistent_relative_poses(corrupted, skip)
    assert report.status[3] == "inconsistent"
    assert report.to_dict()["flagged_pairs"] == [3]
    assert torch.allclose(refined, rel, atol=1e-9)
    assert report.loop_rotation_deg[2] == pytest.approx(10.0, abs=1e-6)
    assert report.loop_rotation_deg[3] == pytest.approx(10.0, abs=1e-6)


def test_disagreeing_end_pair_is_unresolved_and_kept():
    c2w = _smooth_path(4)
    rel, skip = _pairs(c2w)
    corrupted = rel.clone()
    corrupted[0, :3, 3] += torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64)
    refined, report = consistent_relative_poses(corrupted, skip)
    # pair 0 has only two estimates (direct and via skip[0]) and they disagree
    assert report.status[0] == "unresolved"
    assert torch.equal(refined[0], corrupted[0])


def test_shape_errors():
    rel, skip = _pairs(_smooth_path(5))
    with pytest.raises(ValueError, match=r"skip must be \(3, 4, 4\)"):
        consistent_relative_poses(rel, skip[:2])
