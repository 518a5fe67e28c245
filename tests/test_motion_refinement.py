"""model.motion_refinement with loss.terms.motion_distillation: in training the refined motion
warps and teaches the pose net; everywhere else the pose net's motion is used."""

import pytest
import torch
import torch.nn.functional as F
from calibration_oracles import GroundTruthDepth, render_clean
from torch import nn

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.geometry import MotionRefinement, pose_from_axis_angle, relative_pose, warp_image
from endosfm3d.lit_module import SfMLitModule, fit_translation_length
from endosfm3d.losses import (
    MotionDistillation,
    Objective,
    PhotometricReprojection,
    photometric_error,
)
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


@pytest.mark.parametrize("normalize_depth", [None, "disparity"])
def test_ground_truth_motion_warps_with_the_true_motion_in_the_depth_s_unit(normalize_depth):
    """model.ground_truth_motion (a diagnostic): in training the warp uses the batch's true
    motion, its translation brought to the predicted depth's unit, so at the true depth the
    warped source matches the target (normalised or not) far better than the pose net's no
    motion; the pose net's own motion is kept for the distillation."""
    model, batch = _setup()
    video = model.depth.sequence
    batch.pose_gt = video.poses[[2, 3]][None]
    batch.depth_gt = video.depths[2][None]
    model.normalize_depth = normalize_depth
    model.ground_truth_motion = True
    model.train()
    output = model(batch)
    torch.testing.assert_close(output.extras[("net_motion", 1)], torch.eye(4)[None])
    true = relative_pose(video.poses[3], video.poses[2])[None]
    # the translation in the depth's unit: unnormalised the network's depth is the truth (in
    # mm), normalised by its mean disparity it is the truth over the truth's harmonic mean
    unit = video.depths[2].reciprocal().mean().reciprocal() if normalize_depth else 1.0
    torch.testing.assert_close(output.poses[1][:, :3, :3], true[:, :3, :3])
    torch.testing.assert_close(output.poses[1][:, :3, 3], true[:, :3, 3] / unit)
    valid = output.extras[("valid", 1, 0)] > 0
    oracle = photometric_error(output.warped[(1, 0)], batch.frames[:, 0])[valid].mean()
    still = photometric_error(batch.frames[:, 1], batch.frames[:, 0])[valid].mean()
    assert float(oracle) < 0.3 * float(still)
    # without true poses the option says what it needs
    batch.pose_gt = None
    with pytest.raises(ValueError, match="ground_truth_motion.*pose_gt=False"):
        model(batch)


@pytest.mark.parametrize("wrong", [0.87, 1.15])
def test_fit_translation_length_brings_a_wrong_length_back_to_the_true_one(wrong):
    """At the true depth and the true motion with its translation 15 % too long or 13 % too
    short, the fit returns the true length within 3 % and the same direction and rotation,
    and the pair's photometric error is lower than before the fit."""
    video = render_clean("colon", "default", seed=1, frames=4, size=(128, 160))
    target, source = video.images[1:2], video.images[2:3]
    depth = video.depths[1:2].clamp_min(1.0)  # no surface: far, as the warp needs a depth
    depth = torch.where(video.depths[1:2] > 0, depth, video.depths[1].max())
    K_target, K_source = video.intrinsics[1:2], video.intrinsics[2:3]
    true = relative_pose(video.poses[2], video.poses[1])[None]
    off = true.clone()
    off[:, :3, 3] *= wrong
    fitted = fit_translation_length(target, source, depth, off, K_target, K_source)
    torch.testing.assert_close(fitted[:, :3, :3], true[:, :3, :3])
    ratio = float(fitted[:, :3, 3].norm() / true[:, :3, 3].norm())
    assert ratio == pytest.approx(1.0, abs=0.03)
    assert float(F.cosine_similarity(fitted[:, :3, 3], true[:, :3, 3])) > 1 - 1e-6

    def error(T):
        warped, valid = warp_image(source, depth, T, K_target, K_source)
        return float(photometric_error(warped, target)[valid > 0].mean())

    assert error(fitted) < error(off)


def test_fit_translation_length_needs_the_refinement():
    with pytest.raises(ValueError, match="fit_translation_length.*motion_refinement"):
        SfMLitModule(None, None, fit_translation_length=True)


def test_training_warps_with_the_length_fitted_refined_motion():
    """With model.fit_translation_length the warp's motion is the refined one with its
    translation length fitted (the same rotation and direction), not the refined one."""
    model, batch = _setup()
    model.train()
    refined = model(batch).poses[1]
    model.fit_translation_length = True
    fitted = model(batch).poses[1]
    depth = model.predict_depth(batch.frames[:, 0])[1][0].detach()
    K = batch.K[:, 0]
    expected = fit_translation_length(batch.frames[:, 0], batch.frames[:, 1], depth, refined, K, K)
    torch.testing.assert_close(fitted, expected)
    torch.testing.assert_close(fitted[:, :3, :3], refined[:, :3, :3])
    assert not torch.allclose(fitted[:, :3, 3], refined[:, :3, 3])
    # before model.fit_translation_length_after (step 0 here, no trainer) the refined one
    model.fit_translation_length_after = 1
    torch.testing.assert_close(model(batch).poses[1], refined)
