"""The depth agreement figures of experiments/checkpoint_probe.py on depths of known shape."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from calibration_oracles import GroundTruthDepth, NoMotion, ObservedMotion, render_clean  # noqa: E402
from checkpoint_probe import (  # noqa: E402
    GEOMETRY_COLUMNS,
    depth_panel,
    geometry_errors,
    log_depth_agreement,
)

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
