"""AF-SfMLearner flow branch: occlusion mask by splatting, position/transform nets, container."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from config_helpers import CONF_DIR
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import OmegaConf

from endosfm3d.geometry import warp_by_flow
from endosfm3d.models.flow import (
    AppearanceFlow,
    PairEncoderDecoder,
    PositionNet,
    TransformNet,
    occlusion_mask,
    refine_target,
    splat_weights,
    upsample_flow,
)

CONF = Path(__file__).resolve().parents[2] / "conf" / "model" / "flow"
H, W = 64, 80


def _constant_flow(du: float, dv: float, h: int = 6, w: int = 8) -> torch.Tensor:
    flow = torch.zeros(1, 2, h, w)
    flow[:, 0], flow[:, 1] = du, dv
    return flow


def test_zero_flow_everything_visible():
    flow = torch.zeros(2, 2, 5, 7)
    torch.testing.assert_close(splat_weights(flow), torch.ones(2, 1, 5, 7))
    torch.testing.assert_close(occlusion_mask(flow), torch.ones(2, 1, 5, 7))


def test_integer_shift_marks_the_uncovered_strip_occluded():
    mask = occlusion_mask(_constant_flow(2.0, 0.0))
    expected = torch.ones(1, 1, 6, 8)
    expected[..., :2] = 0
    torch.testing.assert_close(mask, expected)
    mask = occlusion_mask(_constant_flow(0.0, -1.0))
    expected = torch.ones(1, 1, 6, 8)
    expected[..., -1, :] = 0
    torch.testing.assert_close(mask, expected)


def test_half_pixel_shift_splits_the_weight():
    weights = splat_weights(_constant_flow(0.5, 0.0))
    expected = torch.ones(1, 1, 6, 8)
    expected[..., 0] = 0.5
    torch.testing.assert_close(weights, expected)
    assert (occlusion_mask(_constant_flow(0.5, 0.0))[..., 0] == 0).all()


def test_two_pixels_landing_on_one():
    flow = torch.zeros(1, 2, 1, 4)
    flow[0, 0, 0, 1] = 1.0  # pixel 1 lands on pixel 2, pixel 1 is left empty
    torch.testing.assert_close(splat_weights(flow).flatten(), torch.tensor([1.0, 0.0, 2.0, 1.0]))
    torch.testing.assert_close(occlusion_mask(flow).flatten(), torch.tensor([1.0, 0.0, 1.0, 1.0]))


def test_direction_convention_matches_warp_by_flow():
    """A's pixel p shows up in B at p + d: warp_by_flow(B, d) = A, and B's strip is unseen."""
    a = torch.rand(1, 3, 6, 8)
    b = torch.zeros_like(a)
    b[..., 3:] = a[..., :-3]
    d = _constant_flow(3.0, 0.0)
    torch.testing.assert_close(warp_by_flow(b, d)[..., :-3], a[..., :-3])
    mask = occlusion_mask(d)
    assert (mask[..., :3] == 0).all() and (mask[..., 3:] == 1).all()


def test_splat_weights_differentiable_in_flow():
    flow = _constant_flow(0.3, 0.2).requires_grad_()
    splat_weights(flow)[..., 0].sum().backward()
    assert flow.grad.abs().sum() > 0
    assert occlusion_mask(flow).grad_fn is None


@pytest.fixture(scope="module")
def flow_nets() -> tuple[PositionNet, TransformNet]:
    torch.manual_seed(0)
    return PositionNet(), TransformNet()


def test_position_and_transform_shapes_and_identity_init(flow_nets):
    position, transform = flow_nets
    target, source = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    flows = position(target, source)
    assert [tuple(f.shape) for f in flows] == [(2, 2, H // 2**s, W // 2**s) for s in range(4)]
    for f in flows:
        registration = warp_by_flow(source, upsample_flow(f, (H, W)))
        torch.testing.assert_close(registration, source, rtol=0, atol=1e-3)
    residuals = transform(source, target)
    assert [tuple(t.shape) for t in residuals] == [(2, 3, H // 2**s, W // 2**s) for s in range(4)]
    assert all(t.abs().max() < 1e-3 for t in residuals)


def test_transform_output_is_tanh_bounded():
    torch.manual_seed(0)
    net = TransformNet(init_std=1.0)
    residual = net(torch.rand(1, 3, H, W), torch.rand(1, 3, H, W))[0]
    assert residual.abs().max() <= 1 and residual.abs().max() > 0.5


def test_upsample_flow_keeps_full_resolution_units():
    flow = _constant_flow(1.5, -2.0, 4, 5)
    torch.testing.assert_close(upsample_flow(flow, (16, 20)), _constant_flow(1.5, -2.0, 16, 20))


def test_refine_target_masks_and_clamps():
    target = torch.full((1, 3, 1, 2), 0.5)
    transform = torch.full((1, 3, 1, 2), 0.7, requires_grad=True)
    visibility = torch.tensor([[[[1.0, 0.0]]]], requires_grad=True)
    refined = refine_target(target, transform, visibility)
    torch.testing.assert_close(refined[0, :, 0, 0], torch.ones(3))
    torch.testing.assert_close(refined[0, :, 0, 1], torch.full((3,), 0.5))
    refined.sum().backward()
    assert visibility.grad is None


def test_appearance_flow_container(flow_nets):
    position, transform = flow_nets
    model = AppearanceFlow(position, transform)
    target, source = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    out = model(target, source, target_aug=target * 0.9, source_aug=source * 0.9)
    assert [tuple(f.shape) for f in out.flows] == [(2, 2, H // 2**s, W // 2**s) for s in range(4)]
    for images in (out.registrations, out.transforms, out.refined):
        assert len(images) == 4 and all(tuple(x.shape) == (2, 3, H, W) for x in images)
    torch.testing.assert_close(out.visibility, torch.ones(2, 1, H, W))
    assert out.visibility.grad_fn is None
    torch.testing.assert_close(out.refined[0], target, rtol=0, atol=1e-3)


def test_appearance_flow_gradients_reach_the_right_net(flow_nets):
    position, transform = flow_nets
    model = AppearanceFlow(position, transform)
    target, source = torch.rand(1, 3, H, W), torch.rand(1, 3, H, W)

    model.zero_grad(set_to_none=True)
    sum(t.sum() for t in model(target, source).transforms).backward()
    assert all(p.grad is None for p in position.parameters())
    assert transform.encoder.conv1.weight.grad.abs().sum() > 0

    model.zero_grad(set_to_none=True)
    sum(r.sum() for r in model(target, source).registrations).backward()
    assert all(p.grad is None for p in transform.parameters())
    assert position.encoder.conv1.weight.grad.abs().sum() > 0
    model.zero_grad(set_to_none=True)


def test_scale_mismatch_rejected():
    with pytest.raises(ValueError, match="same number of scales"):
        AppearanceFlow(PositionNet(num_scales=4), TransformNet(num_scales=3))


def test_flow_configs():
    assert OmegaConf.to_container(OmegaConf.load(CONF / "none.yaml")) == {"flow": None}
    model = instantiate(OmegaConf.load(CONF / "af.yaml"))
    assert isinstance(model, AppearanceFlow)
    assert isinstance(model.position, PositionNet) and isinstance(model.transform, TransformNet)
    assert model.occlusion_threshold == 0.95 and model.num_scales == 4


@pytest.mark.parametrize(("option", "flow_class"), [("none", None), ("af", AppearanceFlow)])
def test_flow_option_sets_the_models_flow(option, flow_class):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"model/flow={option}"])
    if flow_class is None:
        assert cfg.model.flow is None
    else:
        assert isinstance(instantiate(cfg.model.flow), flow_class)


def test_both_flow_nets_are_the_pair_encoder_decoder_with_their_own_output():
    torch.manual_seed(0)
    position = PositionNet(init_std=1.0)
    torch.manual_seed(0)
    transform = TransformNet(init_std=1.0)
    assert isinstance(position, PairEncoderDecoder) and isinstance(transform, PairEncoderDecoder)
    # the keys of checkpoints written before the two nets shared their class
    for net, channels in ((position, 2), (transform, 3)):
        state = net.state_dict()
        assert len(state) == 148 and {key.split(".")[0] for key in state} == {"encoder", "decoder"}
        assert state["decoder.outconvs.3.weight"].shape[0] == channels
    encoder = {k: v for k, v in position.state_dict().items() if k.startswith("encoder.")}
    assert all(torch.equal(v, transform.state_dict()[k]) for k, v in encoder.items())
    images = torch.rand(1, 3, H, W), torch.rand(1, 3, H, W)
    with torch.no_grad():
        flow, residual = position(*images)[0], transform(*images)[0]
    assert flow.abs().max() > 1.0  # the flow is linear, the residual tanh-bounded
    assert residual.abs().max() <= 1.0
