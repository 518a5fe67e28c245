"""The depth agreement figures of experiments/checkpoint_probe.py on depths of known shape."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from checkpoint_probe import log_depth_agreement  # noqa: E402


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
