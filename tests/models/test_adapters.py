"""Adapters on the DA2 encoder: trainable counts by hand, gradients, freezing, merging, configs."""

import copy
import warnings
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torch import nn

from endosfm3d.models.adapters import (
    DARES_RANKS,
    DVLoraAdapter,
    LoraAdapter,
    VectorLoraAdapter,
    trainable_parameter_count,
)
from endosfm3d.models.depth.depth_anything import (
    ENCODER_SPECS,
    DepthAnythingDepthNet,
    RandomWeightsWarning,
)

CONF = Path(__file__).resolve().parents[2] / "conf" / "model" / "adapter"
TINY = ENCODER_SPECS["tiny"]
VITS = ENCODER_SPECS["vits"]
# DA2's coarsest fusion layer gets no skip input, so its first residual unit is never used.
UNUSED_PREFIX = "model.neck.fusion_stage.layers.0.residual_layer1."
ADAPTER_MARKERS = ("lora_", "conv_residual")
TINY_RANKS = (2, 3, 4, 5, 2, 3, 4, 5, 1, 1, 1, 1)


def _net(encoder: str = "tiny") -> DepthAnythingDepthNet:
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomWeightsWarning)
        return DepthAnythingDepthNet(encoder)


def _is_adapter(name: str) -> bool:
    return any(marker in name for marker in ADAPTER_MARKERS)


def _head_count(spec) -> int:
    half = spec.features // 2
    conv1 = spec.features * half * 9 + half
    conv2 = half * spec.head_hidden_size * 9 + spec.head_hidden_size
    conv3 = spec.head_hidden_size + 1
    return conv1 + conv2 + conv3


def _lora_count(spec, rank: int, dora: bool) -> int:
    per_linear = rank * spec.hidden_size + spec.hidden_size * rank
    if dora:
        per_linear += spec.hidden_size
    return spec.num_layers * 2 * per_linear


def _dvlora_count(spec, rank: int, residual_blocks: int) -> int:
    dim, hidden = spec.hidden_size, 4 * spec.hidden_size
    fc1 = rank * dim + hidden * rank + rank + hidden
    fc2 = rank * hidden + dim * rank + rank + dim
    bottleneck = dim // 8
    conv = dim * bottleneck + 9 * bottleneck**2 + bottleneck * dim
    norms = 2 * (2 * bottleneck) + 2 * dim
    return spec.num_layers * (fc1 + fc2) + residual_blocks * (conv + norms)


def _vector_lora_count(spec, ranks) -> int:
    return sum(2 * rank * (spec.hidden_size + spec.hidden_size) for rank in ranks)


def _neck_count(net: DepthAnythingDepthNet) -> int:
    return sum(p.numel() for p in net.neck.parameters())


TINY_CASES = {
    "lora": (
        lambda: LoraAdapter(rank=3, alpha=6, dropout=0.1),
        lambda net: _lora_count(TINY, 3, dora=False) + _head_count(TINY),
    ),
    "dora": (
        lambda: LoraAdapter(rank=3, alpha=6, dropout=0.1, use_dora=True),
        lambda net: _lora_count(TINY, 3, dora=True) + _head_count(TINY),
    ),
    "vector_lora": (
        lambda: VectorLoraAdapter(ranks=TINY_RANKS),
        lambda net: _vector_lora_count(TINY, TINY_RANKS) + _neck_count(net) + _head_count(TINY),
    ),
    "dvlora": (
        lambda: DVLoraAdapter(rank=4, alpha=4, residual_blocks=[1, 3]),
        lambda net: _dvlora_count(TINY, 4, residual_blocks=2) + _head_count(TINY),
    ),
    "dvlora_no_conv": (
        lambda: DVLoraAdapter(rank=2, alpha=4, residual_blocks=[], train_head=False),
        lambda net: _dvlora_count(TINY, 2, residual_blocks=0),
    ),
}


@pytest.mark.parametrize("case", list(TINY_CASES))
def test_trainable_count_matches_hand_computation(case):
    make_adapter, expected = TINY_CASES[case]
    net = _net()
    make_adapter().apply(net)
    assert trainable_parameter_count(net) == expected(net)
    frozen_backbone = [
        name for name, p in net.backbone.named_parameters() if p.requires_grad != _is_adapter(name)
    ]
    assert frozen_backbone == []


def test_no_adapter_trains_everything():
    net = _net()
    assert trainable_parameter_count(net) == sum(p.numel() for p in net.parameters())


@pytest.mark.parametrize("case", list(TINY_CASES))
def test_only_trainable_parameters_receive_gradients(case):
    make_adapter, _ = TINY_CASES[case]
    net = _net()
    make_adapter().apply(net)
    disparities = net(torch.rand(2, 3, 40, 52))
    sum(d.mean() for d in disparities).backward()
    frozen_with_grad = [
        n for n, p in net.named_parameters() if not p.requires_grad and p.grad is not None
    ]
    trainable_without_grad = [
        n for n, p in net.named_parameters() if p.requires_grad and p.grad is None
    ]
    adapter_grads = [p.grad for n, p in net.named_parameters() if _is_adapter(n)]
    assert frozen_with_grad == []
    assert all(name.startswith(UNUSED_PREFIX) for name in trainable_without_grad)
    assert adapter_grads and all(grad is not None for grad in adapter_grads)


@pytest.mark.parametrize("case", list(TINY_CASES))
def test_merged_adapter_reproduces_the_unmerged_output(case):
    make_adapter, _ = TINY_CASES[case]
    net = _net()
    base = copy.deepcopy(net).eval()
    adapter = make_adapter()
    adapter.apply(net)
    with torch.no_grad():
        for name, p in net.named_parameters():
            if _is_adapter(name):
                p.add_(0.1 * torch.randn_like(p))
    net.eval()
    pixel_values = torch.rand(2, 3, 42, 56)
    with torch.no_grad():
        base_tokens = base.encoder_tokens(pixel_values)
        tokens = net.encoder_tokens(pixel_values)
        disparities = net(pixel_values)
        adapter.merge(net)
        merged_tokens = net.encoder_tokens(pixel_values)
        merged_disparities = net(pixel_values)
    assert (tokens[-1] - base_tokens[-1]).abs().max() > 1e-2
    for merged, unmerged in zip(
        merged_tokens + tuple(merged_disparities), tokens + tuple(disparities)
    ):
        torch.testing.assert_close(merged, unmerged, atol=1e-5, rtol=0)
    leftover = {key for key in net.state_dict() if "lora" in key}
    assert leftover == set()
    assert {k for k in net.state_dict() if "conv_residual" not in k} == set(base.state_dict())


def test_paper_dora_config_on_vits_counts_by_hand():
    adapter = instantiate(OmegaConf.load(CONF / "dora.yaml"))
    assert isinstance(adapter, LoraAdapter)
    assert adapter.config.use_dora and adapter.config.r == 14 and adapter.config.lora_alpha == 16
    assert adapter.config.lora_dropout == 0.1
    net = _net("vits")
    adapter.apply(net)
    # 12 blocks x (q, v) x (A: r x 384, B: 384 x r, DoRA magnitude: 384) + the head.
    expected = 12 * 2 * (14 * 384 + 384 * 14) + 12 * 2 * 384 + _head_count(VITS)
    assert expected == _lora_count(VITS, 14, dora=True) + _head_count(VITS)
    assert trainable_parameter_count(net) == expected
    assert not any(p.requires_grad for p in net.neck.parameters())


def test_lora_config_is_dora_without_magnitude():
    lora = instantiate(OmegaConf.load(CONF / "lora.yaml"))
    assert isinstance(lora, LoraAdapter) and not lora.config.use_dora
    assert lora.config.target_modules == {"q_proj", "v_proj"}


def test_dares_vector_lora_config_on_vits_counts_by_hand():
    adapter = instantiate(OmegaConf.load(CONF / "vector_lora.yaml"))
    assert isinstance(adapter, VectorLoraAdapter) and adapter.ranks == DARES_RANKS
    net = _net("vits")
    adapter.apply(net)
    expected = _vector_lora_count(VITS, DARES_RANKS) + _neck_count(net) + _head_count(VITS)
    assert trainable_parameter_count(net) == expected


def test_endodac_dvlora_config_on_vits_counts_by_hand():
    adapter = instantiate(OmegaConf.load(CONF / "dvlora.yaml"))
    assert isinstance(adapter, DVLoraAdapter) and adapter.residual_blocks == (2, 5, 8, 11)
    net = _net("vits")
    adapter.apply(net)
    expected = _dvlora_count(VITS, 4, residual_blocks=4) + _head_count(VITS)
    assert trainable_parameter_count(net) == expected


def test_none_config_means_full_fine_tuning():
    assert OmegaConf.load(CONF / "none.yaml").adapter is None


def test_vector_lora_rank_list_must_match_the_blocks():
    with pytest.raises(ValueError, match="4 ranks.*12 blocks"):
        VectorLoraAdapter(ranks=[8, 8, 8, 8]).apply(_net())


def test_unknown_target_module_is_named():
    with pytest.raises(ValueError, match="fc3"):
        DVLoraAdapter(target_modules=("fc1", "fc3"), residual_blocks=[]).apply(_net())


def test_residual_block_out_of_range_is_refused():
    with pytest.raises(ValueError, match=r"\[12\]"):
        DVLoraAdapter(residual_blocks=[1, 12]).apply(_net())


def test_adapter_refuses_a_net_without_encoder():
    with pytest.raises(TypeError, match="backbone"):
        LoraAdapter().apply(nn.Conv2d(3, 1, 3))


@pytest.mark.parametrize("name", ["lora", "dora", "vector_lora", "dvlora"])
def test_every_adapter_config_applies_to_the_tiny_net(name):
    net = _net()
    instantiate(OmegaConf.load(CONF / f"{name}.yaml")).apply(net)
    disparities = net(torch.rand(1, 3, 28, 42))
    assert [tuple(d.shape[-2:]) for d in disparities] == [(28, 42), (14, 21), (7, 10), (3, 5)]
    assert disparities[0].requires_grad
