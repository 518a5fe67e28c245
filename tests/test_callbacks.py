"""Metric callbacks score what validation_step returns."""

from types import SimpleNamespace

import pytest
import torch

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.callbacks.metrics import (
    DepthMetricsCallback,
    IntrinsicsMetricsCallback,
    SnippetPoseCallback,
)
from endosfm3d.geometry import invert_pose, make_intrinsics, pose_from_axis_angle, relative_pose
from endosfm3d.metrics import rotation_error, snippet_ate_stats


def _batch(B=2, H=8, W=10):
    c2w = pose_from_axis_angle(torch.randn(B * 3, 3) * 0.1, torch.randn(B * 3, 3) * 3).view(
        B, 3, 4, 4
    )
    K = make_intrinsics(*[torch.tensor(v) for v in (10.0, 10.0, 5.0, 4.0)]).expand(B, 4, 3, 3)
    depth = torch.rand(B, 1, H, W) * 40 + 10
    return Batch(
        frames=torch.rand(B, 3, 3, H, W),
        frames_aug=torch.rand(B, 3, 3, H, W),
        K=K,
        inv_K=torch.linalg.inv(K),
        index=torch.arange(B),
        depth_gt=depth,
        pose_gt=c2w,
    )


class _Module(SimpleNamespace):
    def log_dict(self, values, **kwargs):
        self.logged.update({k: float(v) for k, v in values.items()})


def _run(callback, batch, output, **module_attrs):
    module = _Module(device=torch.device("cpu"), frame_ids=(0, -1, 1), logged={}, **module_attrs)
    callback.on_validation_epoch_start(None, module)
    callback.on_validation_batch_end(None, module, {"batch": batch, "output": output}, None, 0)
    callback.on_validation_epoch_end(None, module)
    return module.logged


def _gt_motion(batch, scale=1.0):
    poses = {}
    for i, offset in ((1, -1), (2, 1)):
        T = invert_pose(relative_pose(batch.pose_gt[:, 0], batch.pose_gt[:, i]))
        T[:, :3, 3] *= scale
        poses[offset] = T
    return poses


def test_snippet_ate_zero_for_gt_motion_up_to_scale_and_positive_otherwise():
    batch = _batch()
    out = SfMOutput(disparities=[], depths=[batch.depth_gt], poses=_gt_motion(batch, scale=0.01))
    logged = _run(SnippetPoseCallback(), batch, out)
    assert logged["val/snippet_ate"] < 1e-6 and logged["val/rotation_error"] < 1e-5
    wrong = SfMOutput(
        disparities=[],
        depths=[batch.depth_gt],
        poses={k: torch.eye(4).expand(2, 4, 4) for k in (-1, 1)},
    )
    assert _run(SnippetPoseCallback(), batch, wrong)["val/snippet_ate"] > 1e-3


def test_validation_snippet_metrics_are_the_eval_formulas_on_three_frame_snippets():
    torch.manual_seed(3)
    batch = _batch()
    poses = {k: pose_from_axis_angle(torch.randn(2, 3) * 0.1, torch.randn(2, 3)) for k in (-1, 1)}
    logged = _run(SnippetPoseCallback(), batch, SfMOutput(disparities=[], depths=[], poses=poses))
    # each sample is the trajectory (-1, 0, +1): relative poses T_k_from_k+1 as eval has them
    ates, angles = [], []
    for b in range(2):
        gt_rel = torch.stack(
            [
                relative_pose(batch.pose_gt[b, 1], batch.pose_gt[b, 0]),
                relative_pose(batch.pose_gt[b, 0], batch.pose_gt[b, 2]),
            ]
        )
        pred_rel = torch.stack([poses[-1][b], invert_pose(poses[1][b])])
        mean, std = snippet_ate_stats(gt_rel, pred_rel, snippet_length=3)
        ates.append(mean)
        angles.append(rotation_error(gt_rel, pred_rel).item())
        assert std == 0.0  # one snippet per sample
    assert logged["val/snippet_ate"] == pytest.approx(sum(ates) / 2, rel=1e-5)
    assert logged["val/snippet_ate_std"] == pytest.approx(abs(ates[0] - ates[1]) / 2, rel=1e-5)
    assert logged["val/rotation_error"] == pytest.approx(sum(angles) / 2, rel=1e-4)


def test_depth_callback_median_scaling_and_resize():
    batch = _batch()
    out = SfMOutput(disparities=[], depths=[batch.depth_gt * 0.02])
    logged = _run(DepthMetricsCallback(), batch, out)
    assert logged["val/abs_rel"] < 1e-6 and logged["val/a1"] == 1.0
    off = SfMOutput(
        disparities=[], depths=[batch.depth_gt * (1 + 0.1 * torch.rand_like(batch.depth_gt))]
    )
    assert _run(DepthMetricsCallback(), batch, off)["val/abs_rel"] > 1e-3


def test_depth_callback_counts_and_warns_about_depth_at_the_network_s_limits(caplog):
    batch = _batch()
    limits = dict(min_depth=0.1, max_depth=150.0)
    inside = SfMOutput(disparities=[], depths=[batch.depth_gt * 0.02])
    assert _run(DepthMetricsCallback(), batch, inside, **limits)["val/depth_at_limit"] == 0.0
    # rows 0-3 of 8 at the near limit or 1.05x above it; 0.12 (1.2x) and 5.0 are not
    depth = torch.full_like(batch.depth_gt, 5.0)
    depth[..., :2, :] = 0.1
    depth[..., 2:4, :] = 0.105
    depth[..., 4:6, :] = 0.12
    saturated = SfMOutput(disparities=[], depths=[depth])
    with caplog.at_level("WARNING", logger="endosfm3d.callbacks.metrics"):
        logged = _run(DepthMetricsCallback(), batch, saturated, **limits)
    assert logged["val/depth_at_limit"] == pytest.approx(0.5)
    assert "50 % of the predicted depth" in caplog.text and "model.min_depth=0.1" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="endosfm3d.callbacks.metrics"):
        _run(DepthMetricsCallback(), batch, inside, **limits)
    assert "depth limits" not in caplog.text


def test_depth_at_limit_reads_the_network_s_own_depth_when_the_mean_is_divided_out(caplog):
    """With model.normalize_depth the depth maps have mean 1 whatever the sigmoid does, so
    the count comes from the disparities (the sigmoid outputs) instead, and the warning does
    not advise widening a range the loss cannot see."""
    batch = _batch()
    limits = dict(min_depth=0.1, max_depth=150.0, normalize_depth=True)
    sigmoid = torch.full_like(batch.depth_gt, 0.5)
    sigmoid[..., :2, :] = 1.0  # depth 0.1, the near limit
    sigmoid[..., 2:3, :] = 0.0  # depth 150, the far limit
    normalized = torch.ones_like(batch.depth_gt)
    out = SfMOutput(disparities=[sigmoid], depths=[normalized])
    with caplog.at_level("WARNING", logger="endosfm3d.callbacks.metrics"):
        logged = _run(DepthMetricsCallback(), batch, out, **limits)
    assert logged["val/depth_at_limit"] == pytest.approx(3 / 8)
    assert "38 % of the predicted depth" in caplog.text
    assert "does not push the scale" in caplog.text and "Widen" not in caplog.text


def test_intrinsics_callback_percentage_error_only_when_predicted():
    batch = _batch()
    K_pred = batch.K[:, 0].clone()
    K_pred[:, 0, 0] *= 1.1
    out = SfMOutput(disparities=[], depths=[batch.depth_gt], K_pred=K_pred)
    logged = _run(IntrinsicsMetricsCallback(), batch, out, intrinsics="predicted")
    assert abs(logged["val/fx_err"] - 10.0) < 1e-4 and logged["val/cy_err"] == 0.0
    assert _run(IntrinsicsMetricsCallback(), batch, out, intrinsics="fixed") == {}
