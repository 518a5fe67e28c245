import math

import numpy as np
import pytest
import torch

from endosfm3d.geometry import make_intrinsics
from endosfm3d.metrics import (
    INTRINSICS_COLUMNS,
    IntrinsicsMetrics,
    focal_tracking,
    intrinsics_dict,
    intrinsics_error,
    intrinsics_parameters,
)


def K(fx, fy, cx, cy):
    values = torch.tensor([fx, fy, cx, cy], dtype=torch.float64)
    return make_intrinsics(*values)


def test_intrinsics_error_hand_computed():
    errors = intrinsics_error(K(110, 190, 55, 40), K(100, 200, 50, 50))
    assert tuple(errors) == INTRINSICS_COLUMNS
    expected = {"fx": 10.0, "fy": 5.0, "cx": 10.0, "cy": 20.0}
    for name, value in expected.items():
        assert errors[name].item() == pytest.approx(value, abs=1e-12), name


def test_intrinsics_error_rescale_focal_hand_computed():
    errors = intrinsics_error(K(110, 190, 55, 40), K(100, 200, 50, 50), rescale_focal=True)
    s = (100 / 110 + 200 / 190) / 2
    expected = {
        "fx": 100 * abs(s * 110 - 100) / 100,
        "fy": 100 * abs(s * 190 - 200) / 200,
        "cx": 100 * abs(s * 55 - 50) / 50,
        "cy": 100 * abs(s * 40 - 50) / 50,
    }
    for name, value in expected.items():
        assert errors[name].item() == pytest.approx(value, abs=1e-12), name


def test_intrinsics_error_batched_and_exact():
    K_gt = torch.stack([K(100, 200, 50, 50), K(300, 300, 160, 128)])
    errors = intrinsics_error(K_gt.clone(), K_gt)
    assert all(v.shape == (2,) and torch.all(v == 0) for v in errors.values())
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        intrinsics_error(torch.eye(4), torch.eye(4))


def sequences():
    """Sequence 0: fx predictions 100, 110, 130 (gt 100); sequence 1: fx 120 (gt 100)."""
    gt = K(100, 100, 50, 50)
    preds = [K(100, 100, 50, 50), K(110, 100, 50, 50), K(130, 100, 50, 50), K(120, 100, 50, 40)]
    return torch.stack(preds), gt.expand(4, 3, 3), torch.tensor([0, 0, 0, 7])


def test_intrinsics_metrics_per_sequence_and_weighted():
    K_pred, K_gt, ids = sequences()
    metric = IntrinsicsMetrics()
    metric.update(K_pred, K_gt, ids)
    per_sequence = metric.compute_per_sequence()
    assert set(per_sequence) == {0, 7}
    first = per_sequence[0]
    assert first["fx_estimate"].item() == pytest.approx(110.0)
    assert first["fx"].item() == pytest.approx(10.0)
    assert first["fx_per_frame"].item() == pytest.approx(40 / 3)
    assert first["fx_std"].item() == pytest.approx(
        torch.tensor([100.0, 110, 130]).std(correction=0)
    )
    assert first["num_frames"].item() == 3
    assert per_sequence[7]["cy"].item() == pytest.approx(20.0)

    out = metric.compute()
    assert out["fx"].item() == pytest.approx((3 * 10 + 1 * 20) / 4)
    assert out["fx_per_frame"].item() == pytest.approx((0 + 10 + 30 + 20) / 4)
    assert out["cy"].item() == pytest.approx(20 / 4)
    assert out["fy"].item() == pytest.approx(0.0) and out["cx"].item() == pytest.approx(0.0)
    assert out["num_sequences"].item() == 2 and out["num_frames"].item() == 4


def test_intrinsics_metrics_rescale_focal():
    K_pred, K_gt, ids = sequences()
    metric = IntrinsicsMetrics(rescale_focal=True)
    metric.update(K_pred[3:], K_gt[3:], ids[3:])
    # fx 120, fy 100 against 100, 100: s = (100/120 + 1) / 2 = 11/12
    s = 11 / 12
    out = metric.compute()
    assert out["fx"].item() == pytest.approx(abs(s * 120 - 100))
    assert out["fy"].item() == pytest.approx(abs(s * 100 - 100))
    assert out["cy"].item() == pytest.approx(100 * abs(s * 40 - 50) / 50)


def test_intrinsics_metrics_accumulate_like_one_update():
    K_pred, K_gt, ids = sequences()
    once = IntrinsicsMetrics()
    once.update(K_pred, K_gt, ids)
    split = IntrinsicsMetrics()
    for i in (2, 0, 3, 1):
        split.update(K_pred[i : i + 1], K_gt[i : i + 1], ids[i : i + 1])
    expected = once.compute()
    for key, value in split.compute().items():
        assert torch.allclose(value.double(), expected[key].double()), key


@pytest.mark.filterwarnings("ignore:The ``compute`` method")
def test_intrinsics_metrics_input_errors():
    K_pred, K_gt, ids = sequences()
    metric = IntrinsicsMetrics()
    with pytest.raises(ValueError, match="sequence_ids"):
        metric.update(K_pred, K_gt, ids.double())
    with pytest.raises(ValueError, match=r"\(B, 3, 3\)"):
        metric.update(K_pred[0], K_gt[0], ids[:1])
    varying = K_gt.clone()
    varying[1, 0, 0] = 90
    metric.update(K_pred, varying, ids)
    with pytest.raises(ValueError, match="sequence 0"):
        metric.compute()
    with pytest.raises(RuntimeError, match="before any update"):
        IntrinsicsMetrics().compute()


def _focal_cameras(fx, fy):
    fx, fy = torch.tensor(fx, dtype=torch.float64), torch.tensor(fy, dtype=torch.float64)
    return make_intrinsics(fx, fy, torch.full_like(fx, 40.0), torch.full_like(fx, 32.0))


def test_focal_tracking_matches_hand_computation():
    K_true = _focal_cameras([60.0, 70.0, 80.0], [50.0, 60.0, 70.0])
    K_pred = _focal_cameras([66.0, 70.0, 76.0], [50.0, 60.0, 70.0])
    # pred - mean = (-4.67, -0.67, 5.33), true - mean = (-10, 0, 10)
    dp, dt = (-14 / 3, -2 / 3, 16 / 3), (-10.0, 0.0, 10.0)
    r = sum(a * b for a, b in zip(dp, dt)) / math.sqrt(
        sum(a * a for a in dp) * sum(b * b for b in dt)
    )
    result = focal_tracking(K_pred, K_true)
    assert result["fx_corr"] == pytest.approx(r)
    assert result["fx_err"] == pytest.approx((10.0 + 0.0 + 5.0) / 3)
    assert result["fy_corr"] == pytest.approx(1.0)
    assert result["fy_err"] == pytest.approx(0.0)


def test_focal_tracking_is_scale_blind_in_correlation_not_in_error():
    K_true = _focal_cameras([60.0, 70.0, 80.0], [50.0, 60.0, 70.0])
    K_pred = _focal_cameras([66.0, 77.0, 88.0], [50.0, 60.0, 70.0])
    result = focal_tracking(K_pred, K_true)
    assert result["fx_corr"] == pytest.approx(1.0)
    assert result["fx_err"] == pytest.approx(10.0)


def test_focal_tracking_constant_prediction_has_no_correlation():
    K_true = _focal_cameras([60.0, 70.0], [50.0, 60.0])
    result = focal_tracking(_focal_cameras([65.0, 65.0], [55.0, 55.0]), K_true)
    assert math.isnan(result["fx_corr"]) and math.isnan(result["fy_corr"])
    with pytest.raises(ValueError, match="N >= 2"):
        focal_tracking(K_true[:1], K_true[:1])


def test_intrinsics_parameters_of_tensors_and_arrays_and_their_dict():
    K = make_intrinsics(*torch.tensor([[100.0, 90.0, 40.0, 30.0], [50.0, 45.0, 20.0, 15.0]]).T)
    assert intrinsics_parameters(K).tolist() == [[100, 90, 40, 30], [50, 45, 20, 15]]
    array = intrinsics_parameters(K[0].numpy())
    assert isinstance(array, np.ndarray) and array.tolist() == [100, 90, 40, 30]
    assert intrinsics_dict(K[1]) == {"fx": 50.0, "fy": 45.0, "cx": 20.0, "cy": 15.0}
    with pytest.raises(ValueError, match=r"K must be \(\.\.\., 3, 3\), got \(3, 4\)"):
        intrinsics_parameters(np.zeros((3, 4)))
