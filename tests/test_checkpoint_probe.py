"""The depth agreement figures of experiments/checkpoint_probe.py on depths of known shape."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from calibration_oracles import (  # noqa: E402
    MAX_DEPTH,
    MIN_DEPTH,
    GroundTruthDepth,
    NoMotion,
    ObservedMotion,
    as_disparity,
    render_clean,
)
from checkpoint_probe import (  # noqa: E402
    FAR_PROFILE_FACTORS,
    GEOMETRY_COLUMNS,
    depth_panel,
    far_profile,
    geometry_errors,
    hole_distances,
    log_depth_agreement,
)
from lumen_probe import far_region, frame_errors  # noqa: E402

from endosfm3d.geometry import disp_to_depth  # noqa: E402
from endosfm3d.lit_module import SfMLitModule  # noqa: E402


def test_log_depth_agreement_of_scaled_squared_and_inverted_depth():
    gt = torch.linspace(1.0, 10.0, 1001, dtype=torch.float64)
    # any scale: median scaling makes it exact; the log slope and correlation are 1
    exact = log_depth_agreement(3.0 * gt, gt)
    assert exact["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert exact["slope"] == pytest.approx(1.0) and exact["correlation"] == pytest.approx(1.0)
    assert exact["range_pred"] == pytest.approx(exact["range_gt"])
    # 1-99 % of linspace(1, 10): 1.09 and 9.91
    assert exact["range_gt"] == pytest.approx(9.91 / 1.09, rel=1e-9)
    # squared depth: twice the log contrast, the range squared
    squared = log_depth_agreement(gt**2, gt)
    assert squared["slope"] == pytest.approx(2.0) and squared["correlation"] == pytest.approx(1.0)
    assert squared["range_pred"] == pytest.approx(squared["range_gt"] ** 2)
    assert squared["abs_rel"] > 0.2
    # inverted depth (near and far swapped)
    inverted = log_depth_agreement(1.0 / gt, gt)
    assert inverted["slope"] == pytest.approx(-1.0)
    assert inverted["correlation"] == pytest.approx(-1.0)


def test_geometry_errors_tell_a_failed_pose_net_from_a_working_one():
    video = render_clean("colon", "default", seed=3, frames=5, size=(64, 80))
    depth = GroundTruthDepth(video)
    args = (video.images, video.depths, video.poses, video.intrinsics, 1, 2)
    exact = geometry_errors(SfMLitModule(depth, ObservedMotion(video, 0.8)), *args)
    stuck = geometry_errors(SfMLitModule(depth, NoMotion()), *args)
    assert len(exact) == len(stuck) == 2
    for working, failed in zip(exact, stuck):
        # exact networks: every mix is the truth (the data's floor), far below no motion
        for column in GEOMETRY_COLUMNS[1:]:
            assert working[column] == pytest.approx(working["truth"], rel=1e-4), column
        assert working["truth"] < 0.6 * working["no motion"]
        # a pose net stuck at no motion: its columns are the no-motion error, the depth's
        # column with the true motion is the truth
        assert failed["model"] == pytest.approx(failed["no motion"], rel=1e-4)
        assert failed["true depth, model motion"] == pytest.approx(failed["no motion"], rel=1e-4)
        assert failed["model depth, true motion"] == pytest.approx(failed["truth"], rel=1e-4)


def test_depth_panel_shows_where_and_which_way_a_depth_is_wrong():
    """A depth right up to scale gives the truth's colours and a white ratio column; a region
    twice too far turns red, one twice too near blue, and pixels without ground truth are
    black in every depth column."""
    height, width = 8, 10
    gt = torch.linspace(5, 50, height * width).reshape(height, width)
    gt[0, 0] = 0.0  # no ground truth
    image = torch.rand(3, height, width)
    panel = depth_panel(image, 3.0 * gt, gt)
    assert panel.shape == (height, 4 * width, 3)
    true_column, pred_column, ratio_column = (
        panel[:, width * i : width * (i + 1)] for i in (1, 2, 3)
    )
    # the same colours up to rounding at a colour-map step
    assert (abs(true_column.astype(int) - pred_column.astype(int)) <= 1).all()
    assert (ratio_column[1:] == 255).all() and (ratio_column[0, 1:] == 255).all()
    for column in (true_column, pred_column, ratio_column):
        assert (column[0, 0] == 0).all()

    wrong = gt.clone()
    wrong[4:, :5] *= 2.0
    wrong[4:, 5:] /= 2.0
    ratio_column = depth_panel(image, wrong, gt)[:, 3 * width :].astype(int)
    blue, green, red = (ratio_column[..., c] for c in range(3))
    too_far, too_near = (slice(4, None), slice(None, 5)), (slice(4, None), slice(5, None))
    assert (red[too_far] == 255).all() and (blue[too_far] < 255).all()
    assert (blue[too_near] == 255).all() and (red[too_near] < 255).all()


class BandTwiceTooFar(GroundTruthDepth):
    """The true depth with the band between its 55th and 70th percentile twice too far (its
    median, and so the median scaling, stays the truth's)."""

    def forward(self, images):
        disparity = super().forward(images)[0]
        depth = disp_to_depth(disparity, MIN_DEPTH, MAX_DEPTH)[1]
        for frame in depth:
            low, high = torch.quantile(frame[frame < MAX_DEPTH], torch.tensor([0.55, 0.70]))
            band = (frame > low) & (frame <= high)
            frame[band] *= 2.0
        return [as_disparity(depth)]


def test_far_profile_finds_the_depth_that_puts_a_too_far_band_back():
    """With the true motion, the too-far band's photometric error is lowest at the factor that
    undoes it (0.5), where it equals the truth's, with the model's motion (here the truth's
    too) as with the true one."""
    video = render_clean("colon", "default", seed=3, frames=5, size=(64, 80))
    model = SfMLitModule(BandTwiceTooFar(video), ObservedMotion(video, 0.8))
    profile = far_profile(model, video, every=2)
    assert profile is not None
    share, frames = profile.pop("share")
    rotation, _, direction = profile.pop("motion error")
    profile.pop("hole distance")
    # unnormalised, the scale's gradient is nothing: both say a farther band costs
    attached, attached_positive, detached, detached_positive = profile.pop("region gradient")
    # the true motion and a depth off only in R: the warp explains the rest, and R's far
    # depth still moves its pixels (the unwarped source is not closer)
    assert profile.pop("automask")[0] < 0.5
    assert attached > 0 and attached_positive == 1.0
    assert detached == pytest.approx(attached) and detached_positive == 1.0
    # the whole image's error (rescaled or not: unnormalised, the same) also wants it halved
    assert profile["model motion, image"] == profile["model motion, image, rescaled"]
    assert rotation == pytest.approx(0.0, abs=0.05) and direction == pytest.approx(0.0, abs=0.5)
    assert frames == 2 and share == pytest.approx(0.15, abs=0.03)
    half = FAR_PROFILE_FACTORS.index(0.5)
    for motion, row in profile.items():
        errors, at_truth = row[:-1], row[-1]
        assert min(range(len(errors)), key=errors.__getitem__) == half, motion
        assert errors[half] == pytest.approx(at_truth, rel=1e-4), motion
        # R is 15 % of the image: the whole image's error rises less
        rise = 1.2 if "image" in motion else 1.5
        assert errors[FAR_PROFILE_FACTORS.index(1.0)] > rise * at_truth, motion


def test_lumen_probe_error_is_lowest_at_the_true_far_depth():
    """At the true depth, motion and K the far tenth's photometric error is lowest at factor 1,
    and the albedo (no shading) gives the same minimum."""
    video = render_clean("colon", "default", seed=3, frames=3, size=(128, 160))
    factors = (0.5, 1.0, 2.0)
    assert far_region(video.depths[1:2]).float().mean() == pytest.approx(0.1, abs=0.02)
    for images in (video.images, video.albedos):
        result = frame_errors(images, video.depths, video.poses, video.intrinsics, 1, factors)
        low, truth, high = result["errors"]
        assert truth < 0.8 * min(low, high)


def test_hole_distances_are_the_pixel_distances_to_the_nearest_pixel_without_depth():
    """A hole in column 0: a region in column 5 lies 5 px from it, and the median over the
    columns 1-9 with depth is 5 (5 px; cv2's 5 x 5 mask is exact along a row)."""
    has_depth = torch.ones(1, 1, 8, 10, dtype=torch.bool)
    has_depth[..., 0] = False
    region = torch.zeros_like(has_depth)
    region[..., 5] = True
    assert hole_distances(has_depth, region) == pytest.approx((5.0, 5.0), abs=1e-3)
    assert hole_distances(torch.ones_like(has_depth), region) is None
