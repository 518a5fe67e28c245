"""The composite depths of experiments/calibration_depth_swap.py on hand-made maps."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from calibration_depth_swap import DEPTHS, SwappedDepth, composite_depth  # noqa: E402
from calibration_oracles import MAX_DEPTH, GroundTruthDepth, render_clean  # noqa: E402

from endosfm3d.lit_module import SfMLitModule  # noqa: E402


def test_composite_depth_takes_the_model_in_its_region_and_the_truth_elsewhere():
    gt = torch.full((1, 1, 6, 8), 10.0)
    gt[..., 0, 0] = 0.0  # the lumen's hole: no true depth
    model = torch.full_like(gt, 12.0)
    model[..., 3, 4] = 20.0  # 2x the truth: the too-far region R
    border = 2
    inside = torch.zeros_like(gt, dtype=torch.bool)
    inside[..., border:-border, border:-border] = True

    truth = composite_depth(model, gt, "truth", border)
    assert truth[..., 0, 0] == MAX_DEPTH and (truth.flatten()[1:] == 10.0).all()
    assert torch.equal(composite_depth(model, gt, "model", border), model)
    in_r = composite_depth(model, gt, "model in R", border)
    expected = truth.clone()
    expected[..., 3, 4] = 20.0  # the model's 12 elsewhere is under 1.5x the truth
    assert torch.equal(in_r, expected)
    in_band = composite_depth(model, gt, "model in the border", border)
    inner = composite_depth(model, gt, "model inside the border", border)
    # the two bands partition the image: each takes the model where the other takes the truth
    assert torch.equal(in_band[~inside], model[~inside]) and (in_band[inside] == 10.0).all()
    assert torch.equal(inner[inside], model[inside])
    assert inner[..., 0, 0] == MAX_DEPTH and (inner[~inside].flatten()[1:] == 10.0).all()
    with pytest.raises(ValueError, match="unknown depth 'model in the lumen'"):
        composite_depth(model, gt, "model in the lumen", border)
    # a band of 0 px would slice to the whole image; one of half the height leaves no inside
    for width in (0, 3):
        with pytest.raises(ValueError, match=f"border {width} px"):
            composite_depth(model, gt, "model in the border", width)


def test_swapped_depth_of_an_exact_model_is_the_truth_in_every_region():
    """A trained model whose depth is the truth: median scaling changes nothing, so every
    composite gives the ground truth's disparity."""
    video = render_clean("colon", "default", seed=3, frames=3, size=(32, 40))
    exact = GroundTruthDepth(video)
    trained = SfMLitModule(exact, None).eval()
    expected = exact(video.images)[0]
    for depth in DEPTHS:
        swapped = SwappedDepth(video, trained, depth, border=4)(video.images)[0]
        torch.testing.assert_close(swapped, expected, rtol=1e-4, atol=1e-6, msg=depth)
