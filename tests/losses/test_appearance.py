"""AF-SfMLearner appearance-flow losses: zeros at the optimum, hand values, gradient routing."""

from __future__ import annotations

import math

import torch

from endosfm3d.losses.appearance import flow_smoothness, residual_smoothness, transform_constraint


def _same_channels(values: list[list[float]], channels: int = 3) -> torch.Tensor:
    return torch.tensor(values).expand(1, channels, -1, -1).clone()


def test_transform_constraint_zero_when_refined_equals_registration():
    registration = torch.rand(2, 3, 4, 5)
    mask = torch.ones(2, 1, 4, 5)
    assert transform_constraint(registration.clone(), registration, mask) == 0


def test_transform_constraint_hand_value_and_gradients():
    refined = torch.zeros(1, 3, 1, 2, requires_grad=True)
    registration = torch.tensor([[[[0.3, 0.9]], [[0.6, 0.9]], [[0.0, 0.9]]]], requires_grad=True)
    mask = torch.tensor([[[[1.0, 0.0]]]])
    loss = transform_constraint(refined, registration, mask)
    torch.testing.assert_close(loss, torch.tensor(0.3))  # only pixel 0: mean(0.3, 0.6, 0.0)
    mask = torch.ones(1, 1, 1, 2)
    loss = transform_constraint(refined, registration, mask)
    torch.testing.assert_close(loss, torch.tensor((0.3 + 0.9) / 2))
    loss.backward()
    assert registration.grad is None
    assert refined.grad.abs().sum() > 0


def test_transform_constraint_empty_mask_is_zero():
    loss = transform_constraint(
        torch.rand(1, 3, 2, 2), torch.rand(1, 3, 2, 2), torch.zeros(1, 1, 2, 2)
    )
    assert loss == 0


def test_residual_smoothness_zero_for_constant_transform():
    target = torch.rand(2, 3, 5, 6)
    registration = torch.rand(2, 3, 5, 6)
    mask = torch.ones(2, 1, 5, 6)
    assert residual_smoothness(torch.zeros(2, 3, 5, 6), target, target.clone(), mask) == 0
    assert residual_smoothness(torch.full((2, 3, 5, 6), 0.2), target, registration, mask) == 0


def test_residual_smoothness_hand_value():
    transform = _same_channels([[0.0, 1.0], [2.0, 4.0]])
    target = torch.zeros(1, 3, 2, 2)
    mask = torch.ones(1, 1, 2, 2)
    # No residual: x differences 1, 2 and y differences 2, 3, each averaged.
    torch.testing.assert_close(
        residual_smoothness(transform, target, target, mask), torch.tensor(1.5 + 2.5)
    )
    registration = -_same_channels([[0.0, 0.0], [0.0, 1.0]])  # residual r = target - reg
    mask = torch.tensor([[[[1.0, 1.0], [0.0, 1.0]]]])
    e = math.exp(-1.0)
    # x: only row 0 is masked in (difference 1, weight 1); y: both columns, weights 1 and e^-1.
    expected = 1.0 + (2.0 * 1 + 3.0 * e) / 2
    torch.testing.assert_close(
        residual_smoothness(transform, target, registration, mask), torch.tensor(expected)
    )


def test_residual_smoothness_gradients_only_to_transform():
    transform = torch.rand(1, 3, 4, 4, requires_grad=True)
    target = torch.rand(1, 3, 4, 4, requires_grad=True)
    registration = torch.rand(1, 3, 4, 4, requires_grad=True)
    residual_smoothness(transform, target, registration, torch.ones(1, 1, 4, 4)).backward()
    assert transform.grad.abs().sum() > 0
    assert target.grad is None and registration.grad is None


def test_flow_smoothness_zero_for_constant_flow():
    flow = torch.zeros(2, 2, 4, 5)
    flow[:, 0] = 3.0
    flow[:, 1] = -1.0
    assert flow_smoothness(flow, torch.rand(2, 3, 4, 5)) == 0


def test_flow_smoothness_hand_value_and_gradients():
    flow = torch.zeros(1, 2, 2, 3)
    flow[0, 0] = torch.tensor([[0.0, 1.0, 3.0], [0.0, 1.0, 3.0]])
    flow.requires_grad_()
    flat = torch.zeros(1, 3, 2, 3)
    # x differences of channel 0 are 1, 2 per row; channel 1 and all y differences are 0.
    torch.testing.assert_close(flow_smoothness(flow, flat), torch.tensor(6.0 / 8))
    image = _same_channels([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]).requires_grad_()
    e = math.exp(-1.0)
    loss = flow_smoothness(flow, image)
    torch.testing.assert_close(loss, torch.tensor(2 * (1.0 + 2.0 * e) / 8))
    loss.backward()
    assert flow.grad.abs().sum() > 0
    assert image.grad is None
