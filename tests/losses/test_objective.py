"""The objective: weighted sums per optimiser step, terms from the config, masks."""

import pytest
import torch
from config_helpers import compose_train
from hydra.utils import instantiate

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.losses import (
    DisparitySmoothness,
    Objective,
    PhotometricReprojection,
    photometric_error,
)


def _batch(frames: torch.Tensor) -> Batch:
    b = frames.shape[0]
    K = torch.eye(3).expand(b, 1, 3, 3)
    return Batch(frames, frames, K, K, torch.arange(b))


def _output(warped: dict, disparities, valid: dict | None = None) -> SfMOutput:
    out = SfMOutput(disparities=disparities, depths=[torch.ones_like(d) for d in disparities])
    out.poses = {offset: torch.eye(4) for offset, _ in warped}
    out.warped = warped
    out.extras = {("valid", o, s): v for (o, s), v in (valid or {}).items()}
    return out


def test_photometric_term_is_zero_when_every_warp_reproduces_the_target():
    torch.manual_seed(0)
    frames = torch.rand(2, 3, 3, 16, 20)
    target = frames[:, 0]
    disparities = [torch.rand(2, 1, 16, 20)]
    out = _output({(-1, 0): target.clone(), (1, 0): target.clone()}, disparities)
    terms = Objective({"photometric": PhotometricReprojection()})(_batch(frames), out)
    assert float(terms["photometric"]) == pytest.approx(0.0, abs=1e-7)
    assert float(terms["loss"]) == pytest.approx(0.0, abs=1e-7)


def test_loss_is_the_weighted_sum_and_inapplicable_terms_are_left_out(tmp_path):
    torch.manual_seed(0)
    frames = torch.rand(2, 3, 3, 16, 20)
    warped = {(o, s): torch.rand(2, 3, 16, 20) for o in (-1, 1) for s in range(2)}
    disparities = [torch.rand(2, 1, 16, 20), torch.rand(2, 1, 8, 10)]
    cfg = compose_train(
        ["loss=af_sfmlearner", "loss.terms.disparity_smoothness.weight=0.5"], tmp_path
    )
    objective = instantiate(cfg.loss)
    terms = objective(_batch(frames), _output(warped, disparities))
    # no flow model: the transform and flow-step terms do not apply
    assert set(terms) == {"photometric", "disparity_smoothness", "loss"}
    assert float(terms["loss"]) == pytest.approx(
        float(terms["photometric"] + 0.5 * terms["disparity_smoothness"])
    )
    # the photometric term by hand: mean over sources of the mean error, mean over scales
    by_hand = (
        sum(
            sum(photometric_error(warped[(o, s)], frames[:, 0]).mean() for o in (-1, 1)) / 2
            for s in range(2)
        )
        / 2
    )
    assert float(terms["photometric"]) == pytest.approx(float(by_hand), rel=1e-6)


def test_a_new_term_is_one_config_key_and_a_null_entry_drops_a_term(tmp_path):
    cfg = compose_train(
        [
            "loss=monodepth2",
            "+loss.terms.extra_smoothness="
            "{_target_: endosfm3d.losses.DisparitySmoothness, weight: 2.0}",
            "loss.terms.transform_constraint=null",
        ],
        tmp_path,
    )
    objective = instantiate(cfg.loss)
    assert isinstance(objective.terms["extra_smoothness"], DisparitySmoothness)
    assert "transform_constraint" not in objective.terms
    torch.manual_seed(0)
    frames = torch.rand(1, 3, 3, 16, 20)
    out = _output({(o, 0): torch.rand(1, 3, 16, 20) for o in (-1, 1)}, [torch.rand(1, 1, 16, 20)])
    terms = objective(_batch(frames), out)
    expected = (
        terms["photometric"]
        + 1e-3 * terms["disparity_smoothness"]
        + 2.0 * terms["extra_smoothness"]
    )
    assert float(terms["loss"]) == pytest.approx(float(expected))


def test_out_of_view_pixels_are_left_out_when_asked():
    torch.manual_seed(0)
    frames = torch.rand(1, 2, 3, 16, 20)
    target = frames[:, 0]
    warped = target.clone()
    warped[..., :, :5] = 1.0 - warped[..., :, :5]  # garbage where the warp left the image
    valid = torch.ones(1, 1, 16, 20)
    valid[..., :, :5] = 0.0
    out = _output({(1, 0): warped}, [torch.rand(1, 1, 16, 20)], {(1, 0): valid})
    for min_reprojection in (False, True):
        plain = Objective(
            {"photometric": PhotometricReprojection(min_reprojection=min_reprojection)}
        )
        masked = Objective(
            {
                "photometric": PhotometricReprojection(
                    min_reprojection=min_reprojection, mask_out_of_view=True
                )
            }
        )
        assert float(plain(_batch(frames), out)["photometric"]) > 0.05
        # SSIM's 3x3 windows straddle the mask's edge by one pixel
        error = photometric_error(warped, target)
        by_hand = error[..., 5:].mean()
        assert float(masked(_batch(frames), out)["photometric"]) == pytest.approx(
            float(by_hand), rel=1e-5
        )


def test_an_objective_without_a_main_term_is_refused():
    frames = torch.rand(1, 2, 3, 8, 8)
    out = _output({(1, 0): frames[:, 1]}, [torch.rand(1, 1, 8, 8)])
    from endosfm3d.losses import Registration

    with pytest.raises(ValueError, match="no main-step loss term"):
        Objective({"registration": Registration()})(_batch(frames), out)
    with pytest.raises(TypeError, match="not a LossTerm"):
        Objective({"photometric": object()})
