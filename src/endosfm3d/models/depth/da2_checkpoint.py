"""Key conversion between the official Depth Anything V2 checkpoints and transformers' layout.

The official ``depth_anything_v2_{vits,vitb,vitl}.pth`` files are plain state dicts with keys
``pretrained.*`` (the DINOv2 encoder, fused ``attn.qkv``) and ``depth_head.*`` (the DPT head).
transformers' ``DepthAnythingForDepthEstimation`` holds the same tensors under other names and
with separate query/key/value projections. The conversion is a bijection between module paths
(plus three parameter renames and the qkv split), so both directions are exact.
"""

from collections.abc import Mapping

import torch
from torch import Tensor, nn

OFFICIAL_PREFIXES = ("pretrained.", "depth_head.")

# Parameter names that differ inside otherwise matching modules (official -> transformers).
_PARAM_RENAMES = {"gamma": "lambda1", "pos_embed": "position_embeddings"}

_NUM_STAGES = 4
_RESIZED_STAGES = (0, 1, 3)


def _block_modules(num_layers: int) -> dict[str, str]:
    modules = {}
    for i in range(num_layers):
        official, ours = f"pretrained.blocks.{i}", f"backbone.encoder.layer.{i}"
        for official_name, our_name in (
            ("norm1", "norm1"),
            ("attn.proj", "attention.o_proj"),
            ("ls1", "layer_scale1"),
            ("norm2", "norm2"),
            ("mlp.fc1", "mlp.fc1"),
            ("mlp.fc2", "mlp.fc2"),
            ("ls2", "layer_scale2"),
        ):
            modules[f"{official}.{official_name}"] = f"{ours}.{our_name}"
    return modules


def _head_modules() -> dict[str, str]:
    modules = {}
    for k in range(_NUM_STAGES):
        modules[f"depth_head.projects.{k}"] = f"neck.reassemble_stage.layers.{k}.projection"
        if k in _RESIZED_STAGES:
            modules[f"depth_head.resize_layers.{k}"] = f"neck.reassemble_stage.layers.{k}.resize"
        modules[f"depth_head.scratch.layer{k + 1}_rn"] = f"neck.convs.{k}"
        # The official refinenet4 fuses the coarsest features first; transformers counts from it.
        official = f"depth_head.scratch.refinenet{k + 1}"
        ours = f"neck.fusion_stage.layers.{_NUM_STAGES - 1 - k}"
        modules[f"{official}.out_conv"] = f"{ours}.projection"
        for unit in (1, 2):
            for conv in (1, 2):
                modules[f"{official}.resConfUnit{unit}.conv{conv}"] = (
                    f"{ours}.residual_layer{unit}.convolution{conv}"
                )
    modules["depth_head.scratch.output_conv1"] = "head.conv1"
    modules["depth_head.scratch.output_conv2.0"] = "head.conv2"
    modules["depth_head.scratch.output_conv2.2"] = "head.conv3"
    return modules


def module_map(num_layers: int) -> dict[str, str]:
    """Official module path -> transformers module path, for every module holding tensors.

    The fused ``pretrained.blocks.i.attn.qkv`` is handled separately (it maps to three modules).

    Args:
        num_layers: number of encoder blocks (12 for vits/vitb, 24 for vitl).
    """
    return {
        "pretrained": "backbone.embeddings",
        "pretrained.patch_embed.proj": "backbone.embeddings.patch_embeddings.projection",
        **_block_modules(num_layers),
        "pretrained.norm": "backbone.layernorm",
        **_head_modules(),
    }


def _qkv_module(block: int) -> tuple[str, tuple[str, str, str]]:
    ours = f"backbone.encoder.layer.{block}.attention"
    return (
        f"pretrained.blocks.{block}.attn.qkv",
        (f"{ours}.q_proj", f"{ours}.k_proj", f"{ours}.v_proj"),
    )


def is_official_state_dict(state: Mapping[str, Tensor]) -> bool:
    """Whether every key of ``state`` is in the official layout (``pretrained.*``,
    ``depth_head.*``)."""
    return len(state) > 0 and all(key.startswith(OFFICIAL_PREFIXES) for key in state)


def official_to_transformers(state: Mapping[str, Tensor], num_layers: int) -> dict[str, Tensor]:
    """Rename an official DA2 state dict to transformers' in-memory names.

    ``attn.qkv`` is split along dim 0 into equal query, key and value parts.

    Args:
        state: official state dict.
        num_layers: number of encoder blocks of the target model.

    Raises:
        KeyError: listing the keys that have no transformers counterpart.
    """
    modules = module_map(num_layers)
    qkv = dict(_qkv_module(i) for i in range(num_layers))
    converted, unknown = {}, []
    for key, tensor in state.items():
        module, _, param = key.rpartition(".")
        if module in qkv:
            for target, part in zip(qkv[module], tensor.chunk(3, dim=0), strict=True):
                converted[f"{target}.{param}"] = part
        elif module in modules:
            converted[f"{modules[module]}.{_PARAM_RENAMES.get(param, param)}"] = tensor
        else:
            unknown.append(key)
    if unknown:
        raise KeyError(f"keys with no transformers counterpart: {unknown}")
    return converted


def transformers_to_official(state: Mapping[str, Tensor], num_layers: int) -> dict[str, Tensor]:
    """Inverse of :func:`official_to_transformers` (query, key, value fused back into qkv).

    Raises:
        KeyError: listing the keys that have no official counterpart (e.g. adapter weights) and
            query/key/value triples that are incomplete.
    """
    modules = {ours: official for official, ours in module_map(num_layers).items()}
    param_renames = {ours: official for official, ours in _PARAM_RENAMES.items()}
    qkv_parts = {}
    for i in range(num_layers):
        official, targets = _qkv_module(i)
        for index, target in enumerate(targets):
            qkv_parts[target] = (official, index)
    converted, unknown, pending_qkv = {}, [], {}
    for key, tensor in state.items():
        module, _, param = key.rpartition(".")
        if module in qkv_parts:
            official, index = qkv_parts[module]
            pending_qkv.setdefault(f"{official}.{param}", {})[index] = tensor
        elif module in modules:
            converted[f"{modules[module]}.{param_renames.get(param, param)}"] = tensor
        else:
            unknown.append(key)
    for key, parts in pending_qkv.items():
        if len(parts) == 3:
            converted[key] = torch.cat([parts[i] for i in range(3)], dim=0)
        else:
            unknown.append(f"{key} (has only parts {sorted(parts)} of query/key/value)")
    if unknown:
        raise KeyError(f"keys with no official Depth Anything V2 counterpart: {unknown}")
    return converted


def load_official_state_dict(model: nn.Module, state: Mapping[str, Tensor], source: str) -> None:
    """Load an official DA2 state dict into a transformers ``DepthAnythingForDepthEstimation``.

    Strict: every official key must be consumed and every model tensor filled; tensors are cast to
    the model's dtype by ``load_state_dict`` (the official files are float32, the test fixture
    float16).

    Args:
        model: the transformers model (``backbone``, ``neck``, ``head``), without adapters.
        state: official state dict.
        source: where ``state`` came from, for error messages.

    Raises:
        KeyError: listing, in official names, the keys the model expects but ``state`` lacks and
            the keys of ``state`` that the model has no place for.
        ValueError: when a tensor's shape differs from the model's (e.g. a vitb file for vits).
    """
    num_layers = model.config.backbone_config.num_hidden_layers
    expected = transformers_to_official(model.state_dict(), num_layers)
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise KeyError(
            f"{source}: not a matching official Depth Anything V2 checkpoint for a "
            f"{num_layers}-block encoder; missing keys: {missing}; unexpected keys: {unexpected}"
        )
    try:
        model.load_state_dict(official_to_transformers(state, num_layers), strict=True)
    except RuntimeError as err:
        raise ValueError(f"{source}: tensor shapes do not match the model: {err}") from err
