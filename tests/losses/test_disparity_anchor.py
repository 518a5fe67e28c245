"""DisparityAnchor: the gauge term that keeps the sigmoid disparity's mean at its centre."""

import pytest
import torch

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.losses import DisparityAnchor
from endosfm3d.losses.objective import ObjectiveInputs


def _inputs(disparities):
    batch = Batch(
        frames=torch.zeros(2, 2, 3, 4, 4),
        frames_aug=torch.zeros(2, 2, 3, 4, 4),
        K=torch.eye(3).repeat(2, 1, 1, 1),
        inv_K=torch.eye(3).repeat(2, 1, 1, 1),
        index=torch.arange(2),
    )
    return ObjectiveInputs(
        batch, SfMOutput(disparities=disparities, depths=disparities), None, None
    )


def test_the_anchor_is_zero_at_the_centre_whatever_the_disparity_s_shape():
    # two images whose disparities vary but average 0.5
    disp = torch.tensor([[0.2, 0.8], [0.4, 0.6]]).repeat(2, 1, 2, 2)
    small = torch.tensor([[0.2, 0.8], [0.4, 0.6]]).repeat(2, 1, 1, 1)
    value = DisparityAnchor()(_inputs([disp, small]))
    assert float(value) == pytest.approx(0.0, abs=1e-12)


def test_the_anchor_is_the_mean_squared_offset_and_its_gradient_moves_only_the_mean():
    # image means 0.9 and 0.3 at scale 0, 0.7 and 0.5 at scale 1
    scale0 = torch.tensor([0.9, 0.3]).view(2, 1, 1, 1).repeat(1, 1, 4, 4)
    scale1 = torch.tensor([0.7, 0.5]).view(2, 1, 1, 1).repeat(1, 1, 2, 2)
    scale0 = scale0 + torch.tensor([[0.05, -0.05], [-0.05, 0.05]]).repeat(2, 2)[None, None]
    scale0.requires_grad_(True)
    value = DisparityAnchor(centre=0.5)(_inputs([scale0, scale1]))
    # ((0.4^2 + 0.2^2) / 2 + (0.2^2 + 0^2) / 2) / 2
    assert float(value) == pytest.approx((0.1 + 0.02) / 2, rel=1e-6)
    value.backward()
    grad = scale0.grad
    # every pixel of an image gets the same gradient: the shape is left alone
    assert torch.allclose(grad, grad[:, :, :1, :1].expand_as(grad))
    # pushing the mean towards the centre: down for the 0.9 image, up for the 0.3 one
    assert grad[0].mean() > 0 > grad[1].mean()
