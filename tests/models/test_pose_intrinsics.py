"""Pose-Intrinsics Net, its attention blocks and the per-sequence intrinsics estimate."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from hydra.utils import instantiate
from omegaconf import OmegaConf

from endosfm3d.models.pose import (
    PoseIntrinsicsNet,
    PoseIntrinsicsOutput,
    SpatialMultiHeadAttention,
    aggregate_intrinsics,
)

CONF = Path(__file__).resolve().parents[2] / "conf" / "model" / "pose"
H, W = 64, 80


def _randomise_output(block: SpatialMultiHeadAttention) -> None:
    torch.nn.init.normal_(block.out.weight, 0.0, 0.2)
    torch.nn.init.normal_(block.out.bias, 0.0, 0.2)


def test_attention_is_identity_with_zero_output_projection():
    torch.manual_seed(0)
    block = SpatialMultiHeadAttention(64, num_heads=8)
    x = torch.randn(2, 64, 6, 7)
    torch.testing.assert_close(block(x), x, rtol=0, atol=0)
    _randomise_output(block)
    assert (block(x) - x).abs().max() > 1e-2
    torch.nn.init.zeros_(block.out.weight)
    torch.nn.init.zeros_(block.out.bias)
    torch.testing.assert_close(block(x), x, rtol=0, atol=0)


def test_attention_matches_hand_computation():
    torch.manual_seed(0)
    channels, heads = 8, 2
    block = SpatialMultiHeadAttention(channels, num_heads=heads)
    _randomise_output(block)
    x = torch.randn(1, channels, 3, 4)
    tokens = x.flatten(2).transpose(1, 2)
    normed = F.layer_norm(tokens, (channels,), block.norm.weight, block.norm.bias)

    def project(conv):
        return normed @ conv.weight[:, :, 0, 0].T + conv.bias

    q, k, v = project(block.query), project(block.key), project(block.value)
    d = channels // heads
    heads_out = []
    for h in range(heads):
        part = slice(h * d, (h + 1) * d)
        weights = torch.softmax(q[..., part] @ k[..., part].transpose(1, 2) / math.sqrt(d), -1)
        heads_out.append(weights @ v[..., part])
    attended = torch.cat(heads_out, -1)
    expected = tokens + attended @ block.out.weight[:, :, 0, 0].T + block.out.bias
    expected = expected.transpose(1, 2).reshape(1, channels, 3, 4)
    torch.testing.assert_close(block(x), expected, rtol=1e-4, atol=1e-5)


def test_attention_key_value_downsampling_keeps_shape():
    block = SpatialMultiHeadAttention(16, num_heads=4, kv_stride=2)
    _randomise_output(block)
    assert block(torch.randn(2, 16, 5, 7)).shape == (2, 16, 5, 7)
    with pytest.raises(ValueError, match="divisible"):
        SpatialMultiHeadAttention(10, num_heads=4)


def test_attention_placement_changes_modules():
    paper = PoseIntrinsicsNet(attention_after=(1, 2, 3, 4))
    reference = PoseIntrinsicsNet(attention_after=[1, 3])
    plain = PoseIntrinsicsNet(attention_after=())
    assert list(paper.attention) == ["layer1", "layer2", "layer3", "layer4"]
    assert [b.norm.normalized_shape[0] for b in paper.attention.values()] == [64, 128, 256, 512]
    assert list(reference.attention) == ["layer1", "layer3"]
    assert len(plain.attention) == 0
    n_paper, n_ref, n_plain = (
        sum(p.numel() for p in m.parameters()) for m in (paper, reference, plain)
    )
    assert n_paper > n_ref > n_plain
    for bad in [(0,), (5,), (1, 1)]:
        with pytest.raises(ValueError, match="attention_after"):
            PoseIntrinsicsNet(attention_after=bad)


@pytest.fixture(scope="module")
def net_with_active_attention() -> PoseIntrinsicsNet:
    torch.manual_seed(0)
    net = PoseIntrinsicsNet(attention_after=(1, 3))
    for block in net.attention.values():
        _randomise_output(block)
    return net


@pytest.mark.parametrize("kind", ["random", "zeros", "ones", "unrelated"])
def test_outputs_and_valid_intrinsics(kind, net_with_active_attention):
    net = net_with_active_attention
    torch.manual_seed(0)
    a = {"random": torch.rand, "zeros": torch.zeros, "ones": torch.ones}.get(kind, torch.rand)(
        2, 3, H, W
    )
    b = 1 - a if kind == "unrelated" else a.clone()
    out = net(a, b)
    assert isinstance(out, PoseIntrinsicsOutput)
    assert out.axis_angle.shape == (2, 3) and out.translation.shape == (2, 3)
    K = out.K
    assert K.shape == (2, 3, 3) and torch.isfinite(K).all()
    assert (K[:, 0, 0] > 0).all() and (K[:, 1, 1] > 0).all()
    assert (K[:, 0, 1] == 0).all() and (K[:, 1, 0] == 0).all()
    torch.testing.assert_close(K[:, 2], torch.tensor([0.0, 0.0, 1.0]).expand(2, 3))
    # A fresh head predicts a plausible camera: fx ~ 0.8 W, fy ~ 0.8 H, centred.
    torch.testing.assert_close(K[:, 0, 0], torch.full((2,), 0.8 * W), rtol=0.05, atol=0)
    torch.testing.assert_close(K[:, 1, 1], torch.full((2,), 0.8 * H), rtol=0.05, atol=0)
    torch.testing.assert_close(K[:, 0, 2], torch.full((2,), W / 2), rtol=0.05, atol=0)
    torch.testing.assert_close(K[:, 1, 2], torch.full((2,), H / 2), rtol=0.05, atol=0)


def test_intrinsics_formula_including_extreme_raw_values():
    raw = torch.tensor([[0.0, 1.0, 0.0, -0.25], [-30.0, 30.0, 3.0, -3.0]])
    K = PoseIntrinsicsNet.intrinsics_from_raw(raw, height=64, width=80)
    sp = F.softplus(raw)
    torch.testing.assert_close(K[:, 0, 0], sp[:, 0] * 80)
    torch.testing.assert_close(K[:, 1, 1], sp[:, 1] * 64)
    torch.testing.assert_close(K[:, 0, 2], (raw[:, 2] + 0.5) * 80)
    torch.testing.assert_close(K[:, 1, 2], (raw[:, 3] + 0.5) * 64)
    torch.testing.assert_close(K[0, 0, 0], torch.tensor(math.log(2.0) * 80))
    assert (K[:, 0, 0] > 0).all() and (K[:, 1, 1] > 0).all()
    assert (K[:, 0, 1] == 0).all() and (K[:, 1, 0] == 0).all()


def test_motion_scale_multiplies_the_motion():
    a, b = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    outs = []
    for scale in (0.01, 0.02):
        torch.manual_seed(0)
        outs.append(PoseIntrinsicsNet(attention_after=(), motion_scale=scale)(a, b))
    torch.testing.assert_close(outs[1].translation, 2 * outs[0].translation)
    torch.testing.assert_close(outs[1].axis_angle, 2 * outs[0].axis_angle)
    torch.testing.assert_close(outs[1].K, outs[0].K)


def test_heads_receive_only_their_own_gradients():
    torch.manual_seed(0)
    net = PoseIntrinsicsNet(attention_after=(2,))
    out = net(torch.rand(2, 3, H, W), torch.rand(2, 3, H, W))
    (out.axis_angle.sum() + out.translation.sum()).backward()
    assert all(p.grad is None for p in net.intrinsics_head.parameters())
    assert all(p.grad is not None for p in net.motion_head.parameters())
    assert net.encoder.conv1.weight.grad.abs().sum() > 0

    net.zero_grad(set_to_none=True)
    out = net(torch.rand(2, 3, H, W), torch.rand(2, 3, H, W))
    out.K[:, 0, 0].sum().backward()
    assert all(p.grad is None for p in net.motion_head.parameters())
    assert net.intrinsics_head[-1].weight.grad.abs().sum() > 0


def test_aggregate_intrinsics_robust_to_outliers():
    torch.manual_seed(0)
    n_in, n_out = 80, 20
    truth = torch.tensor([200.0, 190.0, 160.0, 128.0])
    inliers = truth + torch.randn(n_in, 4) * 2.0
    outliers = truth * torch.empty(n_out, 4).uniform_(2.0, 5.0)
    values = torch.cat([inliers, outliers])[torch.randperm(n_in + n_out)]
    K = torch.zeros(n_in + n_out, 3, 3)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = values.unbind(-1)
    K[:, 2, 2] = 1
    K_est, spread = aggregate_intrinsics(K)
    est = torch.stack([K_est[0, 0], K_est[1, 1], K_est[0, 2], K_est[1, 2]])
    assert (est - truth).abs().max() < 2.0
    assert (values.mean(0) - truth).abs().min() > 50  # the mean is ruined
    assert K_est[0, 1] == 0 and K_est[1, 0] == 0 and K_est[2, 2] == 1
    assert spread["num_pairs"] == 100
    for name in ("fx", "fy", "cx", "cy"):
        assert 1.0 < spread[f"{name}_mad_std"] < 5.0
        assert 1.0 < spread[f"{name}_iqr"] < 10.0


def test_aggregate_intrinsics_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        aggregate_intrinsics(torch.zeros(4, 4))
    bad = torch.eye(3).repeat(3, 1, 1)
    bad[1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        aggregate_intrinsics(bad)


@pytest.mark.parametrize(("name", "layers"), [("resnet", []), ("mha_resnet", [1, 2, 3, 4])])
def test_pose_configs_instantiate(name, layers):
    net = instantiate(OmegaConf.load(CONF / f"{name}.yaml"))
    assert isinstance(net, PoseIntrinsicsNet)
    assert list(net.attention) == [f"layer{i}" for i in layers]


def _flow(axis_angle: torch.Tensor, translation: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixel displacement (B, 2, H, W) of a plane at 40 mm under a motion."""
    from endosfm3d.geometry import pixel_grid, pose_from_axis_angle, reproject

    depth = torch.full((len(K), 1, H, W), 40.0, dtype=K.dtype)
    pixels, _ = reproject(depth, pose_from_axis_angle(axis_angle, translation), K, K)
    return pixels - pixel_grid(H, W, dtype=K.dtype)[:2]


def _K(focal_px: float) -> torch.Tensor:
    from endosfm3d.geometry import make_intrinsics

    f = torch.tensor([focal_px], dtype=torch.float64)
    return make_intrinsics(f, f, torch.tensor([W / 2.0]).double(), torch.tensor([H / 2.0]).double())


def test_image_unit_motion_is_the_plain_motion_at_the_reference_focal():
    net = PoseIntrinsicsNet(attention_after=[], motion_in_image_units=True, reference_focal=0.8)
    torch.manual_seed(0)
    axis_angle, translation = torch.randn(3, 3).double(), torch.randn(3, 3).double()
    K = _K(0.8 * W).expand(3, 3, 3)
    metric = net.metric_motion(axis_angle, translation, K, W)
    torch.testing.assert_close(metric[0], axis_angle, rtol=0, atol=0)
    torch.testing.assert_close(metric[1], translation, rtol=0, atol=0)
    # at another focal: pitch and yaw, t_x and t_y divided by f / f_ref; roll and t_z kept
    metric = net.metric_motion(axis_angle, translation, _K(1.6 * W).expand(3, 3, 3), W)
    torch.testing.assert_close(metric[0], axis_angle * torch.tensor([0.5, 0.5, 1.0]).double())
    torch.testing.assert_close(metric[1], translation * torch.tensor([0.5, 0.5, 1.0]).double())


def test_image_unit_motion_keeps_the_first_order_flow_when_f_changes():
    """At fixed net outputs a 20 % focal change scales the whole flow by 20 % in the plain
    parameterisation; in image units the flow at the principal point (where only the
    first-order terms act) does not move, and elsewhere only the quadratic rotation terms
    ``omega (u - c)^2 / f`` change."""
    torch.manual_seed(0)
    raw = torch.randn(1, 6).double() * 1e-2
    changes = {}
    for image_units in (True, False):
        net = PoseIntrinsicsNet(attention_after=[], motion_in_image_units=image_units)
        flows = []
        for focal in (0.8 * W, 0.96 * W):
            K = _K(focal)
            axis_angle, translation = net.metric_motion(raw[:, :3], raw[:, 3:] * 40.0, K, W)
            flows.append(_flow(axis_angle, translation, K))
        difference = flows[1] - flows[0]
        centre = (
            slice(None),
            slice(None),
            slice(H // 2 - 1, H // 2 + 1),
            slice(W // 2 - 1, W // 2 + 1),
        )
        changes[image_units] = (
            float(difference[centre].norm() / flows[0][centre].norm()),
            float(difference.norm() / flows[0].norm()),
        )
    (centre_units, whole_units), (centre_plain, whole_plain) = changes[True], changes[False]
    assert centre_plain == pytest.approx(0.2, rel=0.05) and whole_plain > 0.1
    assert centre_units < 1e-3, changes
    assert whole_units < 0.25 * whole_plain, changes


def test_zoom_head_is_antisymmetric_and_starts_at_no_zoom():
    torch.manual_seed(0)
    net = PoseIntrinsicsNet(attention_after=[], predict_zoom=True).eval()
    a, b = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
    assert torch.equal(net(a, b).log_zoom, torch.zeros(2))
    torch.nn.init.normal_(net.zoom_head[-1].weight, 0.0, 0.1)
    forward, backward = net(a, b).log_zoom, net(b, a).log_zoom
    assert forward.abs().min() > 1e-4
    torch.testing.assert_close(forward, -backward, rtol=1e-5, atol=1e-6)
    # the motion is that of the forward order alone, as without the zoom head
    plain = PoseIntrinsicsNet(attention_after=[]).eval()
    plain.load_state_dict(
        {k: v for k, v in net.state_dict().items() if not k.startswith("zoom_head")}
    )
    torch.testing.assert_close(net(a, b).axis_angle, plain(a, b).axis_angle, rtol=1e-4, atol=1e-6)
