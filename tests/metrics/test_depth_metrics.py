import math

import pytest
import torch

from endosfm3d.metrics import (
    DEPTH_COLUMNS,
    DepthMetrics,
    align_depth,
    depth_errors,
    pred_disp_to_gt_depth,
)

GT = torch.tensor([[1.0, 2.0], [4.0, 8.0]], dtype=torch.float64)
PRED = torch.tensor([[1.0, 1.5], [4.0, 16.0]], dtype=torch.float64)


def expected_errors_gt_pred():
    """Hand computation for GT = (1, 2, 4, 8), PRED = (1, 1.5, 4, 16)."""
    ln = math.log
    return {
        # |g - p| / g = (0, 0.25, 0, 1)
        "abs_rel": 1.25 / 4,
        # (g - p)^2 / g = (0, 0.125, 0, 8)
        "sq_rel": 8.125 / 4,
        # (g - p)^2 = (0, 0.25, 0, 64)
        "rmse": math.sqrt(64.25 / 4),
        "rmse_log": math.sqrt((ln(4 / 3) ** 2 + ln(2) ** 2) / 4),
        # thresh = (1, 4/3, 1, 2)
        "a1": 0.5,
        "a2": 0.75,
        "a3": 0.75,
    }


def image(x):
    return x.reshape(1, 1, *x.shape)


def assert_errors(actual, expected, tol=1e-12):
    for name, value in expected.items():
        assert float(actual[name]) == pytest.approx(value, abs=tol), name


def test_depth_columns_order():
    assert DEPTH_COLUMNS == ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def test_depth_errors_hand_computed():
    errors = depth_errors(GT, PRED)
    assert tuple(errors) == DEPTH_COLUMNS
    assert_errors(errors, expected_errors_gt_pred())


def test_depth_errors_perfect_prediction():
    errors = depth_errors(GT, GT.clone())
    assert_errors(errors, dict(abs_rel=0, sq_rel=0, rmse=0, rmse_log=0, a1=1, a2=1, a3=1))


def test_align_median_hand_computed():
    mask = torch.ones_like(GT, dtype=torch.bool)[None]
    aligned, scale = align_depth(PRED[None], GT[None], mask, "median")
    # median(gt) = (2 + 4) / 2 = 3, median(pred) = (1.5 + 4) / 2 = 2.75
    assert scale.item() == pytest.approx(12 / 11, abs=1e-14)
    assert torch.allclose(aligned[0], PRED * 12 / 11)


def test_align_mean_inverse_hand_computed():
    mask = torch.ones_like(GT, dtype=torch.bool)[None]
    aligned, scale = align_depth(PRED[None], GT[None], mask, "mean_inverse")
    # mean(1/pred) = (1 + 2/3 + 1/4 + 1/16) / 4 = (95/48) / 4; mean(1/gt) = (15/8) / 4
    assert scale.item() == pytest.approx(19 / 18, abs=1e-14)
    assert (1 / aligned).mean().item() == pytest.approx((1 / GT).mean().item(), abs=1e-14)


def test_align_lstsq_scale_shift_hand_computed():
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    gt = torch.tensor([1.0, 3.0, 2.0, 4.0], dtype=torch.float64)
    mask = torch.ones(1, 4, dtype=torch.bool)
    aligned, scale = align_depth(pred[None], gt[None], mask, "lstsq_scale_shift")
    # cov = 4, var = 5 -> s = 0.8, t = 2.5 - 0.8 * 2.5 = 0.5
    assert scale.item() == pytest.approx(0.8, abs=1e-14)
    assert torch.allclose(aligned[0], torch.tensor([1.3, 2.1, 2.9, 3.7], dtype=torch.float64))
    exact, _ = align_depth(pred[None], (2 * pred + 1)[None], mask, "lstsq_scale_shift")
    assert torch.allclose(exact[0], 2 * pred + 1)


def test_align_none_and_per_image_scales():
    preds = torch.stack([GT * 2, GT * 4])
    gts = torch.stack([GT, GT])
    mask = torch.ones_like(gts, dtype=torch.bool)
    same, ones = align_depth(preds, gts, mask, "none")
    assert torch.equal(same, preds) and torch.equal(ones, torch.ones(2, dtype=torch.float64))
    aligned, scale = align_depth(preds, gts, mask, "median")
    assert torch.allclose(scale, torch.tensor([0.5, 0.25], dtype=torch.float64))
    assert torch.allclose(aligned, gts)


def test_align_uses_only_masked_pixels():
    mask = torch.tensor([[True, True], [True, False]])[None]
    wild = PRED.clone()
    wild[1, 1] = 1e6
    _, scale = align_depth(wild[None], GT[None], mask, "median")
    # median over (1, 2, 4) = 2 and (1, 1.5, 4) = 1.5
    assert scale.item() == pytest.approx(2 / 1.5, abs=1e-14)


def test_align_rejects_empty_mask_and_unknown_mode():
    with pytest.raises(ValueError, match="no valid"):
        align_depth(PRED[None], GT[None], torch.zeros(1, 2, 2, dtype=torch.bool), "median")
    with pytest.raises(ValueError, match="unknown alignment"):
        align_depth(PRED[None], GT[None], torch.ones(1, 2, 2, dtype=torch.bool), "mean")


@pytest.mark.parametrize("alignment", ["median", "mean_inverse", "lstsq_scale_shift", "none"])
def test_metric_matches_hand_alignment(alignment):
    hand_scale = {"median": 12 / 11, "mean_inverse": 19 / 18, "none": 1.0}
    metric = DepthMetrics(alignment=alignment, clamp=False)
    metric.update(image(PRED), image(GT))
    out = metric.compute()
    if alignment == "lstsq_scale_shift":
        # closed form of the normal equations: s = cov(p, g) / var(p), t = mean(g) - s mean(p)
        p = [1.0, 1.5, 4.0, 16.0]
        g = [1.0, 2.0, 4.0, 8.0]
        mp, mg = sum(p) / 4, sum(g) / 4
        s = sum((a - mp) * (b - mg) for a, b in zip(p, g)) / sum((a - mp) ** 2 for a in p)
        aligned = torch.tensor([s * a + mg - s * mp for a in p], dtype=torch.float64)
        assert out["scale_median"].item() == pytest.approx(s, abs=1e-12)
    else:
        aligned = PRED.flatten() * hand_scale[alignment]
        assert out["scale_median"].item() == pytest.approx(hand_scale[alignment], abs=1e-12)
    assert_errors(out, {k: v.item() for k, v in depth_errors(GT.flatten(), aligned).items()})
    if alignment == "none":
        assert_errors(out, expected_errors_gt_pred())


def test_median_alignment_is_scale_invariant():
    gt = torch.rand(2, 1, 6, 5, generator=torch.Generator().manual_seed(0)) * 50 + 1
    metric = DepthMetrics()
    metric.update(3 * gt, gt)
    out = metric.compute()
    assert_errors(out, dict(abs_rel=0, sq_rel=0, rmse=0, rmse_log=0, a1=1, a2=1, a3=1), 1e-6)
    assert out["scale_median"].item() == pytest.approx(1 / 3, abs=1e-7)


def test_invalid_pixels_are_excluded():
    gt = torch.tensor([[1.0, 2.0, 0.0], [4.0, 8.0, 200.0]], dtype=torch.float64)
    pred = torch.tensor([[1.0, 1.5, 99.0], [4.0, 16.0, 0.01]], dtype=torch.float64)
    metric = DepthMetrics(alignment="none", clamp=False)
    metric.update(image(pred), image(gt))
    assert_errors(metric.compute(), expected_errors_gt_pred())


def test_nan_ground_truth_is_invalid():
    gt = torch.tensor([[1.0, 2.0, float("nan")], [4.0, 8.0, 0.0]], dtype=torch.float64)
    pred = torch.tensor([[1.0, 1.5, 3.0], [4.0, 16.0, 3.0]], dtype=torch.float64)
    metric = DepthMetrics(alignment="none", clamp=False)
    metric.update(image(pred), image(gt))
    assert_errors(metric.compute(), expected_errors_gt_pred())


def test_crop_in_pixels_and_fractions():
    gt = torch.full((4, 4), 10.0, dtype=torch.float64)
    pred = torch.full((4, 4), 1e3, dtype=torch.float64)
    pred[1:3, 2:4] = 20.0
    for crop in [(1, 2, 3, 4), (0.25, 0.5, 0.75, 1.0), (0.25, 0.5, 0.75, 1)]:
        metric = DepthMetrics(alignment="none", clamp=False, crop=crop)
        metric.update(image(pred), image(gt))
        assert metric.compute()["abs_rel"].item() == pytest.approx(1.0), crop
    with pytest.raises(ValueError, match="exceeds"):
        DepthMetrics(crop=(0, 0, 5, 4)).update(image(pred), image(gt))
    with pytest.raises(ValueError, match="fractional"):
        DepthMetrics(crop=(0.0, 0.0, 200.0, 300.0))
    with pytest.raises(ValueError, match="empty"):
        DepthMetrics(crop=(2, 0, 2, 4))


def test_clamp_after_scaling():
    gt = torch.tensor([[100.0, 100.0]], dtype=torch.float64)
    pred = torch.tensor([[200.0, 100.0]], dtype=torch.float64)
    clamped = DepthMetrics(alignment="none")
    clamped.update(image(pred), image(gt))
    # pred clamped to (150, 100): abs_rel = (0.5 + 0) / 2
    assert clamped.compute()["abs_rel"].item() == pytest.approx(0.25)
    raw = DepthMetrics(alignment="none", clamp=False)
    raw.update(image(pred), image(gt))
    assert raw.compute()["abs_rel"].item() == pytest.approx(0.5)


def test_skipped_images_are_counted():
    gt = torch.stack([GT, torch.zeros_like(GT), torch.full_like(GT, 500.0)])[:, None]
    pred = torch.stack([PRED, PRED, PRED])[:, None]
    metric = DepthMetrics(alignment="none", clamp=False)
    metric.update(pred, gt)
    out = metric.compute()
    assert out["skipped"].item() == 2 and out["num_images"].item() == 1
    assert_errors(out, expected_errors_gt_pred())


def test_all_skipped_raises_on_compute():
    metric = DepthMetrics()
    metric.update(torch.ones(1, 1, 2, 2), torch.zeros(1, 1, 2, 2))
    with pytest.raises(RuntimeError, match="no image"):
        metric.compute()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_prediction_raises(bad):
    pred = image(PRED.clone())
    pred[0, 0, 1, 1] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        DepthMetrics().update(pred, image(GT))


def test_shape_errors():
    metric = DepthMetrics()
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        metric.update(PRED, GT)
    with pytest.raises(ValueError, match="differ"):
        metric.update(torch.ones(1, 1, 2, 3), torch.ones(1, 1, 2, 2))


def test_scale_ratio_median_and_std():
    gts = torch.stack([GT, GT, GT])[:, None]
    metric = DepthMetrics()
    metric.update(gts * torch.tensor([2.0, 4.0, 8.0], dtype=torch.float64).view(3, 1, 1, 1), gts)
    out = metric.compute()
    scales = torch.tensor([0.5, 0.25, 0.125], dtype=torch.float64)
    assert out["scale_median"].item() == pytest.approx(0.25)
    assert out["scale_std"].item() == pytest.approx(scales.std(correction=0).item())


def test_accumulation_equals_single_update_and_merge():
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(4, 1, 5, 6, generator=g) * 100
    gt[1] = 0
    pred = gt * (1 + 0.3 * torch.randn(4, 1, 5, 6, generator=g)).abs() + 0.1
    once = DepthMetrics()
    once.update(pred, gt)
    twice = DepthMetrics()
    twice.update(pred[:1], gt[:1])
    twice.update(pred[1:], gt[1:])
    other = DepthMetrics()
    other.update(pred[2:], gt[2:])
    merged = DepthMetrics()
    merged.update(pred[:2], gt[:2])
    merged.merge_state(other)
    expected = once.compute()
    for metric in (twice, merged):
        result = metric.compute()
        for key, value in expected.items():
            assert torch.allclose(result[key].double(), value.double()), key
    assert expected["skipped"].item() == 1


def test_pred_disp_to_gt_depth_bilinear():
    disp = torch.tensor([[[[0.5, 0.25]]]])
    depth = pred_disp_to_gt_depth(disp, (1, 4))
    # align_corners=False upsampling by 2: (a, 0.75a + 0.25b, 0.25a + 0.75b, b)
    expected_disp = torch.tensor([0.5, 0.4375, 0.3125, 0.25])
    assert torch.allclose(depth.flatten(), 1 / expected_disp)
    constant = pred_disp_to_gt_depth(torch.full((2, 1, 3, 4), 0.1), (6, 8))
    assert constant.shape == (2, 1, 6, 8) and torch.allclose(constant, torch.tensor(10.0))
    with pytest.raises(ValueError, match="non-positive"):
        pred_disp_to_gt_depth(torch.zeros(1, 1, 2, 2), (4, 4))
