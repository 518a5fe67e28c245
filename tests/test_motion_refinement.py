"""model.motion_refinement with loss.terms.motion_distillation: in training the refined motion
warps and teaches the pose net; everywhere else the pose net's motion is used."""

import pytest
import torch
from calibration_oracles import GroundTruthDepth, render_clean
from torch import nn

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.geometry import MotionRefinement, pose_from_axis_angle
from endosfm3d.lit_module import SfMLitModule
from endosfm3d.losses import MotionDistillation, Objective, PhotometricReprojection
from endosfm3d.losses.objective import ObjectiveInputs
from endosfm3d.models.pose import PoseIntrinsicsOutput


class _LinearMotion(nn.Module):
    """A pose 'net' with parameters: a motion per pair, starting at no motion."""

    def __init__(self, K):
        super().__init__()
        self.axis_angle = nn.Parameter(torch.zeros(1, 3))
        self.translation = nn.Parameter(torch.zeros(1, 3))
        self.K = K

    def forward(self, a, b):
        n = a.shape[0]
        return PoseIntrinsicsOutput(
            self.axis_angle.expand(n, 3), self.translation.expand(n, 3), self.K.expand(n, 3, 3)
        )


def _setup():
    video = render_clean("abdomen", "default", seed=0, frames=4, size=(64, 80))
    frames = video.images[[2, 3]][None]
    K = video.intrinsics[2][None]
    batch = Batch(
        frames=frames,
        frames_aug=frames,
        K=K[:, None].repeat(1, 4, 1, 1),
        inv_K=torch.linalg.inv(K)[:, None].repeat(1, 4, 1, 1),
        index=torch.arange(1),
    )
    model = SfMLitModule(
        GroundTruthDepth(video),
        _LinearMotion(K),
        frame_ids=(0, 1),
        motion_refinement=MotionRefinement(levels=(2, 1, 0)),
        channels_last=False,
        objective=Objective(
            {"photometric": PhotometricReprojection(), "motion_distillation": MotionDistillation()}
        ),
    )
    return model, batch


def test_training_warps_with_the_refined_motion_and_the_pose_net_learns_only_from_distillation():
    model, batch = _setup()
    model.train()
    output = model(batch)
    net = output.extras[("net_motion", 1)]
    refined = output.poses[1]
    torch.testing.assert_close(net, torch.eye(4)[None])  # the pose net starts at no motion
    assert net.requires_grad and not refined.requires_grad
    # the distillation's unit of translation: the unnormalised depth's mean
    depth = output.depths[0]
    torch.testing.assert_close(output.extras[("depth_unit",)], depth.detach().mean((1, 2, 3)))
    # the refinement moved the motion well away from the net's no motion
    assert float((refined[:, :3, 3] - net[:, :3, 3]).detach().norm()) > 0.5
    values = model.objective(batch, output)
    # the depth is fixed here, and the warp used the refined motion, a constant: nothing in
    # the photometric term depends on the pose net's parameters
    assert not values["photometric"].requires_grad
    values["motion_distillation"].backward()
    assert model.pose.translation.grad.abs().sum() > 0
    # a gradient step on the distillation moves the net's motion towards the refined one
    with torch.no_grad():
        before = (net[:, :3, 3] - refined[:, :3, 3]).abs().sum()
        model.pose.translation -= 1e-2 * model.pose.translation.grad.sign()
        model.pose.axis_angle -= 1e-3 * model.pose.axis_angle.grad.sign()
        moved = pose_from_axis_angle(model.pose.axis_angle, model.pose.translation)
        assert (moved[:, :3, 3] - refined[:, :3, 3]).abs().sum() < before


def test_the_distillation_unit_is_the_scale_the_normalisation_holds_at_1():
    """Under model.normalize_depth=disparity the depth's harmonic mean is 1, and that is the
    unit the module hands the distillation (the arithmetic mean is larger)."""
    model, batch = _setup()
    model.normalize_depth = "disparity"
    model.train()
    output = model(batch)
    depth = output.depths[0].detach()
    torch.testing.assert_close(output.extras[("depth_unit",)], torch.ones(1))
    assert float(depth.mean()) > 1.0 + 1e-3


def test_evaluation_uses_the_pose_net_alone():
    model, batch = _setup()
    model.eval()
    with torch.no_grad():
        output = model(batch)
    assert ("net_motion", 1) not in output.extras
    torch.testing.assert_close(output.poses[1], torch.eye(4)[None])
    values = model.objective(batch, output)
    assert "motion_distillation" not in values


def test_motion_distillation_is_zero_at_the_refined_motion_and_counts_translation_in_depth_units():
    T = pose_from_axis_angle(torch.tensor([[0.01, 0.02, 0.0]]), torch.tensor([[0.1, 0.0, 0.2]]))
    # half the pixels at 1.5, half at 3: harmonic mean 2 (arithmetic mean 2.25)
    depth = torch.full((1, 1, 4, 4), 1.5)
    depth[..., 2:, :] = 3.0
    batch = Batch(
        frames=torch.zeros(1, 2, 3, 4, 4),
        frames_aug=torch.zeros(1, 2, 3, 4, 4),
        K=torch.eye(3)[None, None],
        inv_K=torch.eye(3)[None, None],
        index=torch.arange(1),
    )

    def value(net, depth_unit=None):
        output = SfMOutput(disparities=[depth], depths=[depth], poses={1: T})
        output.extras[("net_motion", 1)] = net
        if depth_unit is not None:
            output.extras[("depth_unit",)] = torch.tensor([depth_unit])
        return MotionDistillation()(ObjectiveInputs(batch, output, None, None))

    assert float(value(T.clone())) == pytest.approx(0.0, abs=1e-7)
    shifted = T.clone()
    shifted[:, 0, 3] += 0.3
    # 0.3 of translation in the module's unit of 2 (the harmonic mean): 0.15; without the
    # module's figure, at the mean depth of 2.25: 0.1333
    assert float(value(shifted, depth_unit=2.0)) == pytest.approx(0.15, rel=1e-6)
    assert float(value(shifted)) == pytest.approx(0.3 / 2.25, rel=1e-6)
    output = SfMOutput(disparities=[depth], depths=[depth], poses={1: T})
    assert MotionDistillation()(ObjectiveInputs(batch, output, None, None)) is None


def test_a_refinement_without_a_distillation_term_is_refused():
    """The warp uses the refined motion, so without distillation the pose net would learn
    nothing, silently."""
    video = render_clean("colon", "default", seed=0, frames=2, size=(32, 40))
    with pytest.raises(ValueError, match="MotionDistillation"):
        SfMLitModule(
            GroundTruthDepth(video),
            _LinearMotion(video.intrinsics[:1]),
            motion_refinement=MotionRefinement(),
            objective=Objective({"photometric": PhotometricReprojection()}),
        )
