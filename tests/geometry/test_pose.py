import math

import torch

from endosfm3d.geometry import (
    compose,
    invert_pose,
    pose_from_axis_angle,
    relative_pose,
    transform_points,
)


def test_axis_angle_known_rotation():
    T = pose_from_axis_angle(
        torch.tensor([[0.0, 0.0, math.pi / 2]]), torch.tensor([[1.0, 2.0, 3.0]])
    )
    expected_R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert torch.allclose(T[0, :3, :3], expected_R, atol=1e-6)
    assert T[0, :3, 3].tolist() == [1.0, 2.0, 3.0]
    assert T[0, 3].tolist() == [0.0, 0.0, 0.0, 1.0]


def test_invert_flag_gives_inverse():
    aa = torch.randn(4, 3) * 0.3
    t = torch.randn(4, 3)
    T = pose_from_axis_angle(aa, t)
    T_inv = pose_from_axis_angle(aa, t, invert=True)
    assert torch.allclose(T @ T_inv, torch.eye(4).expand(4, 4, 4), atol=1e-5)
    assert torch.allclose(invert_pose(T), T_inv, atol=1e-6)


def test_relative_pose_maps_source_points_into_target():
    c2w_a = pose_from_axis_angle(torch.randn(1, 3) * 0.2, torch.randn(1, 3))
    c2w_b = pose_from_axis_angle(torch.randn(1, 3) * 0.2, torch.randn(1, 3))
    points_b = torch.randn(1, 3, 2, 2)
    world = transform_points(c2w_b, points_b)
    in_a = transform_points(relative_pose(c2w_a, c2w_b), points_b)
    assert torch.allclose(transform_points(c2w_a, in_a), world, atol=1e-5)


def test_compose_batched_shapes():
    T = compose(torch.eye(3).expand(2, 5, 3, 3), torch.zeros(2, 5, 3))
    assert T.shape == (2, 5, 4, 4)
    assert torch.equal(T, torch.eye(4).expand(2, 5, 4, 4))
