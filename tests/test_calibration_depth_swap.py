"""The stand-ins of experiments/calibration_depth_swap.py: its composite depths on hand-made
maps, its pose net in the truth's units, and its zoom scores."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from calibration_depth_swap import (  # noqa: E402
    DEPTHS,
    ModelMotion,
    SwappedDepth,
    composite_depth,
    zoom_scores,
)
from calibration_oracles import (  # noqa: E402
    MAX_DEPTH,
    GroundTruthDepth,
    ObservedMotion,
    as_disparity,
    frame_index,
    render_clean,
)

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


class _TwiceTheDepth(GroundTruthDepth):
    """A depth net whose depth is twice the truth (a model's own scale)."""

    def forward(self, images):
        depth = self.sequence.depths[frame_index(self.sequence, images)]
        return [as_disparity(torch.where(depth > 0, 2 * depth, torch.full_like(depth, 100.0)))]


class _TwiceTheMotion(ObservedMotion):
    """The true motion at that scale (its translation twice the truth's), but for a forward
    translation three times the truth's: a pose net whose t_z is wrong."""

    def forward(self, a, b):
        out = super().forward(a, b)
        out.translation = out.translation * torch.tensor([2.0, 2.0, 3.0])
        return out


def test_model_motion_puts_the_pose_net_s_translation_in_the_truth_s_units():
    """A model whose depth and lateral translation are twice the truth's and whose forward
    translation is three times it: in the truth's units its rotation and lateral motion are
    the true ones and its t_z 1.5 times the truth's, which the true-t_z variant replaces."""
    video = render_clean("colon", "rotating", seed=3, frames=3, size=(32, 40))
    trained = SfMLitModule(_TwiceTheDepth(video), _TwiceTheMotion(video, 0.8)).eval()
    a, b = video.images[:2], video.images[1:]
    truth = ObservedMotion(video, 0.8)(a, b)
    out = ModelMotion(video, trained)(a, b)
    torch.testing.assert_close(out.axis_angle, truth.axis_angle)
    expected = truth.translation * torch.tensor([1.0, 1.0, 1.5])
    torch.testing.assert_close(out.translation, expected, rtol=1e-4, atol=1e-7)
    mixed = ModelMotion(video, trained, true_forward=ObservedMotion(video, 0.8))(a, b)
    torch.testing.assert_close(mixed.translation, truth.translation, rtol=1e-4, atol=1e-7)


def test_zoom_scores_of_a_profile_right_up_to_scale_and_of_a_reversed_one():
    true = torch.tensor([100.0, 110.0, 120.0, 130.0])
    r, error, profile = zoom_scores(1.1 * true, true)
    assert r == pytest.approx(1.0) and error == pytest.approx(10.0) and profile < 1e-9
    r, error, profile = zoom_scores(true.flip(0), true)
    expected = 100 * float((true.flip(0) / true - 1).abs().mean())
    assert r == pytest.approx(-1.0) and error == pytest.approx(expected, rel=1e-6)
    assert profile == pytest.approx(expected, rel=1e-6)  # both means are 115
