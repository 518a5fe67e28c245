"""experiments/zoom_probe.py: the agreement figures on known values, and the per-pair zoom
taken in batches equal to the pose net's own one pair at a time."""

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from zoom_probe import consecutive_log_zoom, zoom_agreement  # noqa: E402

from endosfm3d.models.pose import PoseIntrinsicsNet  # noqa: E402


def test_zoom_agreement_of_a_scaled_a_reversed_and_a_constant_prediction():
    true = torch.tensor([0.01, -0.02, 0.005, 0.0, 0.03])
    doubled = zoom_agreement(2 * true, true)
    assert doubled["r"] == pytest.approx(1.0) and doubled["slope"] == pytest.approx(2.0)
    assert doubled["true_abs"] == pytest.approx(0.013)
    assert doubled["predicted_abs"] == pytest.approx(0.026)
    reversed_ = zoom_agreement(-true, true)
    assert reversed_["r"] == pytest.approx(-1.0) and reversed_["slope"] == pytest.approx(-1.0)
    none = zoom_agreement(torch.zeros(5), true)
    assert math.isnan(none["r"]) and none["slope"] == 0.0
    assert math.isnan(zoom_agreement(true, torch.zeros(5))["slope"])


def test_consecutive_log_zoom_in_batches_equals_the_pose_net_pair_by_pair():
    torch.manual_seed(0)
    pose = PoseIntrinsicsNet(attention_after=[], predict_zoom=True).eval()
    torch.nn.init.normal_(pose.zoom_head[-1].weight, 0.0, 0.1)
    model = SimpleNamespace(pose=pose, net_input=lambda x: x)
    frames = torch.rand(11, 3, 32, 40)
    zooms = consecutive_log_zoom(model, frames, batch_size=4)
    with torch.no_grad():
        one_by_one = torch.cat(
            [pose(frames[k : k + 1], frames[k + 1 : k + 2]).log_zoom for k in range(10)]
        )
    assert zooms.shape == (10,) and float(zooms.abs().min()) > 0
    torch.testing.assert_close(zooms, one_by_one, atol=1e-6, rtol=1e-5)
