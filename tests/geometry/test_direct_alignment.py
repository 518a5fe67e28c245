"""MotionRefinement: direct alignment of a frame pair's motion at a known depth."""

import pytest
import torch
from calibration_oracles import render_clean
from kornia.geometry.conversions import rotation_matrix_to_axis_angle

from endosfm3d.geometry import MotionRefinement, relative_pose, warp_image


def _pairs(scene, motion, seed, indices):
    video = render_clean(scene, motion, seed, frames=max(indices) + 2, size=(128, 160))
    i = torch.tensor(indices)
    depth = video.depths[i]
    depth = torch.where(depth > 0, depth, depth.max())
    T_true = relative_pose(video.poses[i + 1], video.poses[i])
    return (
        video.images[i],
        video.images[i + 1],
        depth,
        T_true,
        video.intrinsics[i],
        video.intrinsics[i + 1],
    )


def _errors(T, T_true):
    angle = rotation_matrix_to_axis_angle(T[:, :3, :3] @ T_true[:, :3, :3].mT).norm(dim=1)
    translation = (T[:, :3, 3] - T_true[:, :3, 3]).norm(dim=1) / T_true[:, :3, 3].norm(dim=1)
    return angle, translation


@pytest.mark.parametrize(
    "scene, motion, indices, levels",
    [
        ("abdomen", "default", [0, 2, 3], (3, 2, 1, 0)),
        ("colon", "rotating", [0, 2, 3], (3, 2, 1, 0)),
        ("colon", "default", [0, 2], (3, 2, 1, 0)),
        # the benchmark's training levels
        ("abdomen", "default", [0, 2, 3], (3, 2, 1)),
    ],
)
def test_refinement_from_no_motion_reaches_the_true_motion(scene, motion, indices, levels):
    target, source, depth, T_true, K_t, K_s = _pairs(scene, motion, 0, indices)
    start = torch.eye(4).repeat(len(indices), 1, 1)
    true_angle = rotation_matrix_to_axis_angle(T_true[:, :3, :3]).norm(dim=1)
    T = MotionRefinement(levels=levels, iterations=5)(target, source, depth, start, K_t, K_s)
    angle, translation = _errors(T, T_true)
    # from 1.7-7.3 degrees of rotation (measured after: 0.02-0.45 degrees, 1-14 %)
    assert (true_angle > torch.deg2rad(torch.tensor(1.5))).all()
    assert (angle < 0.2 * true_angle).all(), (angle, true_angle)
    assert (translation < 0.2).all(), translation
    # and the warp at the refined motion explains the pair better than the start did
    before = (warp_image(source, depth, start, K_t, K_s)[0] - target).abs().mean()
    after = (warp_image(source, depth, T, K_t, K_s)[0] - target).abs().mean()
    assert after < 0.5 * before


def test_refinement_started_at_the_true_motion_stays_near_it():
    # lateral motion over a near-plane: rotation and lateral translation trade off along a
    # shallow valley, and the coarse levels' minima sit a little along it (measured from the
    # truth: 0.39 / 0.23 degrees, 13 / 8 %; the finest level alone: 0.08 / 0.03 degrees)
    target, source, depth, T_true, K_t, K_s = _pairs("abdomen", "default", 1, [1, 4])
    T = MotionRefinement(levels=(3, 2, 1, 0))(target, source, depth, T_true, K_t, K_s)
    angle, translation = _errors(T, T_true)
    assert (angle < torch.deg2rad(torch.tensor(0.6))).all() and (translation < 0.2).all()
    T = MotionRefinement(levels=(0,))(target, source, depth, T_true, K_t, K_s)
    angle, translation = _errors(T, T_true)
    assert (angle < torch.deg2rad(torch.tensor(0.15))).all() and (translation < 0.05).all()


def test_refinement_passes_no_gradient_and_checks_its_arguments():
    target, source, depth, T_true, K_t, K_s = _pairs("colon", "default", 2, [0])
    start = torch.eye(4)[None].requires_grad_(True)
    T = MotionRefinement(levels=(2,), iterations=1)(target, source, depth, start, K_t, K_s)
    assert not T.requires_grad
    with pytest.raises(ValueError, match="levels"):
        MotionRefinement(levels=())
    with pytest.raises(ValueError, match="iterations"):
        MotionRefinement(iterations=0)
