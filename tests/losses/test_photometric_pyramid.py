"""model.photometric_pyramid: each scale warped and compared at its own resolution.

The property that matters: on a pair that moves by several pixels over fine texture, gradient
descent on the motion from "no motion", at the true depth, stays where it started with
Monodepth2's full-resolution comparison and reaches the true motion with the pyramid.
"""

import torch
import torch.nn.functional as F
from calibration_oracles import MAX_DEPTH, MIN_DEPTH, as_disparity, render_clean
from config_helpers import compose_train
from hydra.utils import instantiate
from kornia.geometry.conversions import rotation_matrix_to_axis_angle
from torch import nn

from endosfm3d.batch import Batch
from endosfm3d.geometry import pyramid_level, relative_pose, scale_intrinsics
from endosfm3d.lit_module import SfMLitModule
from endosfm3d.losses import Objective, PhotometricReprojection
from endosfm3d.models.pose import PoseIntrinsicsOutput

NUM_SCALES = 4


class TrueDepth(nn.Module):
    """The disparity of a fixed GT depth at every scale (area-downsampled)."""

    def __init__(self, depth):
        super().__init__()
        depth = torch.where(depth > 0, depth.clamp(MIN_DEPTH, MAX_DEPTH), MAX_DEPTH)
        self.depth = depth

    def forward(self, images):
        disp = as_disparity(self.depth)
        return [F.interpolate(disp, scale_factor=0.5**s, mode="area") for s in range(NUM_SCALES)]


class FreeMotion(nn.Module):
    """A pose 'net' that is one free motion per pair, starting at no motion."""

    def __init__(self, num_pairs, K):
        super().__init__()
        self.axis_angle = nn.Parameter(torch.zeros(num_pairs, 3))
        self.translation = nn.Parameter(torch.zeros(num_pairs, 3))
        self.K = K

    def forward(self, a, b):
        return PoseIntrinsicsOutput(self.axis_angle, self.translation, self.K)


def _pair(scene, motion, seed, index):
    video = render_clean(scene, motion, seed, frames=index + 2, size=(128, 160))
    frames = video.images[[index, index + 1]][None]  # (1, 2, 3, H, W): target, source
    K = video.intrinsics[index][None]
    T_true = relative_pose(video.poses[index + 1], video.poses[index])[None]
    return video.depths[index][None], frames, K, T_true


def _batch(frames, K):
    Ks = K[:, None].repeat(1, NUM_SCALES, 1, 1)
    return Batch(
        frames=frames, frames_aug=frames, K=Ks, inv_K=torch.linalg.inv(Ks), index=torch.arange(1)
    )


def _model(depth, K, pyramid, normalize_depth=False):
    """The true depth and a free motion, photometric term alone."""
    return SfMLitModule(
        TrueDepth(depth),
        FreeMotion(1, K),
        frame_ids=(0, 1),
        normalize_depth=normalize_depth,
        photometric_pyramid=pyramid,
        channels_last=False,
        objective=Objective({"photometric": PhotometricReprojection()}),
    )


def _descend(pyramid, depth, frames, K, steps=400):
    torch.manual_seed(0)
    model = _model(depth, K, pyramid, normalize_depth=True)
    batch = _batch(frames, K)
    optimizer = torch.optim.Adam(model.pose.parameters(), lr=2e-3)
    for _ in range(steps):
        loss = model.objective(batch, model(batch))["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        return model(batch).poses[1], model.depth.depth


def test_the_pyramid_reaches_a_motion_the_full_resolution_loss_cannot_see():
    # abdomen seed 0, frames 2 -> 3: 4.0 degrees of rotation, lateral motion (measured: the
    # full-resolution descent ended 3.9 degrees off, the pyramid's 0.14 degrees)
    depth, frames, K, T_true = _pair("abdomen", "default", seed=0, index=2)
    true_angle = float(rotation_matrix_to_axis_angle(T_true[:, :3, :3]).norm())
    assert true_angle > 0.06  # the pair must move by several pixels for the test to mean much
    errors = {}
    for pyramid in (False, True):
        T, clamped = _descend(pyramid, depth, frames, K)
        # the motion in units of the mean depth, as the normalised depth defines it
        t_true = T_true[0, :3, 3] / clamped.mean()
        rotation_error = rotation_matrix_to_axis_angle(T[:, :3, :3] @ T_true[:, :3, :3].mT)
        errors[pyramid] = (
            float(rotation_error.norm()) / true_angle,
            float((T[0, :3, 3] - t_true).norm() / t_true.norm()),
        )
    # full resolution: still about where it started (no motion: relative errors of ~1)
    assert errors[False][0] > 0.5 and errors[False][1] > 0.5, errors
    # the pyramid: within a tenth of the true rotation and translation
    assert errors[True][0] < 0.1 and errors[True][1] < 0.1, errors


def test_pyramid_levels_warp_at_their_own_size_and_agree_with_the_full_resolution_warp():
    """At the true motion each level's warp explains its level far better than no motion,
    and equals the full-resolution warp area-downsampled (up to resampling): K and the depth
    are scaled consistently."""
    depth, frames, K, T_true = _pair("abdomen", "default", seed=0, index=2)
    outputs = {}
    for pyramid in (False, True):
        model = _model(depth, K, pyramid)
        with torch.no_grad():
            model.pose.axis_angle.copy_(rotation_matrix_to_axis_angle(T_true[:, :3, :3]))
            model.pose.translation.copy_(T_true[:, :3, 3])
            outputs[pyramid] = model(_batch(frames, K))
    for s in range(NUM_SCALES):
        size = (128 // 2**s, 160 // 2**s)
        warped = outputs[True].warped[(1, s)]
        assert warped.shape[-2:] == size
        assert outputs[True].extras[("valid", 1, s)].shape[-2:] == size
        assert outputs[False].warped[(1, s)].shape[-2:] == (128, 160)
        target = F.interpolate(frames[:, 0], size=size, mode="area")
        source = F.interpolate(frames[:, 1], size=size, mode="area")
        full = F.interpolate(outputs[False].warped[(1, s)], size=size, mode="area")
        valid = outputs[True].extras[("valid", 1, s)].bool().expand_as(target)

        def error(a, b, valid=valid):
            return float((a - b).abs()[valid].mean())

        unwarped = error(source, target)
        # measured 0.19-0.28 and 0.00-0.26 of the unwarped error over the four levels
        assert error(warped, target) < 0.35 * unwarped, s
        assert error(warped, full) < 0.35 * unwarped, s


def test_pyramid_level_scales_K_by_the_resize_of_continuous_pixel_coordinates():
    image = torch.rand(2, 3, 24, 30)
    K = torch.tensor([[20.0, 0, 15], [0, 21, 12], [0, 0, 1]]).repeat(2, 1, 1)
    small, (K_small,) = pyramid_level(image, [K], (6, 10))
    assert small.shape == (2, 3, 6, 10)
    torch.testing.assert_close(K_small, scale_intrinsics(K, 10 / 30, 6 / 24))
    # area resizing by an integer factor is the block mean
    torch.testing.assert_close(small[..., :2, :3].mean(), image[..., :8, :9].mean())


def test_the_pyramid_option_runs_with_automask_out_of_view_masking_and_appearance_flow(tmp_path):
    """Every reference (target, identity, flow refinement, masks) is brought to each level's
    size; the full-resolution level is unchanged by the option."""
    losses, level0 = {}, {}
    for pyramid in (False, True):
        cfg = compose_train(
            [
                "+experiment=af_sfmlearner",
                "data=synthetic",
                "data.height=64",
                "data.width=80",
                "loss.terms.photometric.automask=true",
                "loss.terms.photometric.min_reprojection=true",
                "loss.terms.photometric.mask_out_of_view=true",
                f"model.photometric_pyramid={pyramid}",
            ],
            tmp_path,
        )
        torch.manual_seed(0)
        model = instantiate(cfg.model, _convert_="partial").eval()
        datamodule = instantiate(cfg.data, _convert_="partial")
        datamodule.prepare_data()
        datamodule.setup("fit")
        batch = Batch.from_dict(next(iter(datamodule.train_dataloader())))
        with torch.no_grad():
            values, output, flow = model.losses(batch)
        assert flow is not None
        assert torch.isfinite(values["loss"])
        losses[pyramid] = float(values["photometric"])
        level0[pyramid] = output.warped[(1, 0)], output.extras[("valid", 1, 0)]
        if pyramid:
            assert output.warped[(1, 3)].shape[-2:] == (8, 10)
        else:
            assert output.warped[(1, 3)].shape[-2:] == (64, 80)
    for full, pyramid in zip(level0[False], level0[True]):
        assert torch.equal(full, pyramid)
    # the levels differ, so the photometric term does
    assert abs(losses[True] - losses[False]) > 1e-5
