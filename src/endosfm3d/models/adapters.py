"""Parameter-efficient fine-tuning of the Depth Anything V2 encoder.

Each adapter is built from Hydra (``conf/model/adapter/*.yaml``) and used as
``adapter.apply(depth_net)``: it freezes the whole depth network, injects trainable adapter
weights into the DINOv2 encoder (``depth_net.backbone``), then makes the neck and head trainable
or not (``train_neck``, ``train_head``). The encoder's original weights stay frozen under every
adapter; full fine-tuning is ``adapter: null`` (``apply`` is not called).
``adapter.merge(depth_net)`` folds the low-rank updates into the base weights for inference.

- :class:`LoraAdapter`: LoRA or DoRA through peft (the paper: DoRA, r=14, alpha=16, dropout 0.1,
  on the query/value projections, neck frozen, head trained).
- :class:`VectorLoraAdapter`: DARES' Vector-LoRA, ``W x + B (A x)`` with a rank per block.
- :class:`DVLoraAdapter`: EndoDAC's DV-LoRA on the MLP, ``dW = (alpha/r) (B o v)(A o u)``, plus its
  trainable residual convolution blocks after selected encoder blocks.
"""

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from peft import LoraConfig, inject_adapter_in_model
from peft.tuners.tuners_utils import BaseTunerLayer
from torch import Tensor, nn

DARES_RANKS = (14, 14, 12, 12, 10, 10, 8, 8, 8, 8, 8, 8)
ENDODAC_RESIDUAL_BLOCKS = (2, 5, 8, 11)


def trainable_parameter_count(module: nn.Module) -> int:
    """Number of scalars in ``module``'s parameters with ``requires_grad``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def _replace_modules(
    root: nn.Module, kind: type | tuple[type, ...], replace: Callable[[nn.Module], nn.Module]
) -> None:
    """Swap every submodule of type ``kind`` (outermost only) for ``replace(module)``."""
    replaced: list[str] = []
    for name, module in list(root.named_modules()):
        if not isinstance(module, kind) or any(name.startswith(f"{r}.") for r in replaced):
            continue
        parent, _, child = name.rpartition(".")
        setattr(root.get_submodule(parent), child, replace(module))
        replaced.append(name)


def _block_linears(block: nn.Module, targets: Sequence[str], index: int) -> list[str]:
    """Qualified names of the ``nn.Linear`` modules of ``block`` whose last name is a target."""
    linears = {
        name: name.rpartition(".")[2]
        for name, module in block.named_modules()
        if isinstance(module, nn.Linear)
    }
    absent = set(targets) - set(linears.values())
    if absent:
        raise ValueError(
            f"encoder block {index} has no linear layer named {sorted(absent)}; "
            f"its linear layers are {sorted(set(linears.values()))}"
        )
    return [name for name, last in linears.items() if last in targets]


class LoRALinear(nn.Module):
    """A frozen ``nn.Linear`` plus a low-rank update: ``y = W x + b + scaling * B (A x)``.

    ``A`` (rank, in) starts Kaiming-uniform and ``B`` (out, rank) at zero, so the wrapped layer
    starts equal to the base layer.

    Args:
        base: the linear layer to adapt (its parameters are left as they are).
        rank: r.
        scaling: factor on the update (DARES' Vector-LoRA: 1, i.e. no alpha).
        dropout: dropout on the adapter's input.
    """

    def __init__(self, base: nn.Linear, rank: int, scaling: float = 1.0, dropout: float = 0.0):
        super().__init__()
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.base = base
        self.scaling = scaling
        self.dropout = nn.Dropout(dropout)
        self.lora_A = nn.Parameter(base.weight.new_empty(rank, base.in_features))
        self.lora_B = nn.Parameter(base.weight.new_zeros(base.out_features, rank))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))

    def factors(self) -> tuple[Tensor, Tensor]:
        """The effective (A, B) with ``dW = scaling * B @ A``."""
        return self.lora_A, self.lora_B

    def forward(self, x: Tensor) -> Tensor:
        """(..., in) -> (..., out)."""
        down, up = self.factors()
        return self.base(x) + self.scaling * F.linear(F.linear(self.dropout(x), down), up)

    def merged(self) -> nn.Linear:
        """A plain ``nn.Linear`` computing the same function (weights merged, frozen as base)."""
        down, up = self.factors()
        linear = nn.Linear(
            self.base.in_features,
            self.base.out_features,
            bias=self.base.bias is not None,
            device=self.base.weight.device,
            dtype=self.base.weight.dtype,
        )
        with torch.no_grad():
            linear.weight.copy_(self.base.weight + self.scaling * up @ down)
            if self.base.bias is not None:
                linear.bias.copy_(self.base.bias)
        linear.requires_grad_(self.base.weight.requires_grad)
        return linear


class DVLoRALinear(LoRALinear):
    """EndoDAC's DV-LoRA: ``dW = (alpha / r) * (B o v)(A o u)``.

    ``u`` (rank,) scales the rows of A and ``v`` (out,) the rows of B. Both start at one, so the
    layer starts as plain LoRA (and equal to the base layer, since B starts at zero).
    """

    def __init__(self, base: nn.Linear, rank: int, alpha: float, dropout: float = 0.0):
        super().__init__(base, rank, scaling=alpha / rank, dropout=dropout)
        self.lora_u = nn.Parameter(base.weight.new_ones(rank))
        self.lora_v = nn.Parameter(base.weight.new_ones(base.out_features))

    def factors(self) -> tuple[Tensor, Tensor]:
        """The effective (A o u, B o v)."""
        return self.lora_A * self.lora_u[:, None], self.lora_B * self.lora_v[:, None]


class ChannelLayerNorm(nn.LayerNorm):
    """LayerNorm over the channels of a (B, C, H, W) map, at every pixel."""

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class TokenConvResidual(nn.Module):
    """EndoDAC's residual bottleneck over the patch-token grid of one encoder block.

    1x1 conv D -> D/8, 3x3 conv, 1x1 conv D/8 -> D, each followed by a channel LayerNorm (GELU
    after the first two); the last norm starts at zero, so the block starts as the identity.
    ``patch_grid`` (patch rows, patch columns) is set before every encoder forward by the hook
    that :class:`DVLoraAdapter` registers.

    Args:
        dim: token width D.
    """

    def __init__(self, dim: int):
        super().__init__()
        bottleneck = max(1, dim // 8)
        self.layers = nn.Sequential(
            nn.Conv2d(dim, bottleneck, 1, bias=False),
            ChannelLayerNorm(bottleneck, eps=1e-6),
            nn.GELU(),
            nn.Conv2d(bottleneck, bottleneck, 3, padding=1, bias=False),
            ChannelLayerNorm(bottleneck, eps=1e-6),
            nn.GELU(),
            nn.Conv2d(bottleneck, dim, 1, bias=False),
            ChannelLayerNorm(dim, eps=1e-6),
        )
        for layer in self.layers:
            if isinstance(layer, nn.Conv2d):
                nn.init.kaiming_normal_(layer.weight, mode="fan_out", nonlinearity="relu")
        nn.init.zeros_(self.layers[-1].weight)
        self.patch_grid: tuple[int, int] | None = None

    def forward(self, tokens: Tensor) -> Tensor:
        """(B, 1 + N, D) tokens (class token first) -> same, patch tokens plus the conv residual."""
        if self.patch_grid is None:
            raise RuntimeError("TokenConvResidual.patch_grid is unset: run it inside the encoder")
        batch, _, dim = tokens.shape
        patches = tokens[:, 1:].transpose(1, 2).reshape(batch, dim, *self.patch_grid)
        residual = self.layers(patches).flatten(2).transpose(1, 2)
        return torch.cat((tokens[:, :1], tokens[:, 1:] + residual), dim=1)


def _add_token_conv_residual(block: nn.Module, args: tuple, output: Tensor) -> Tensor:
    return block.conv_residual(output)


def _record_patch_grid(backbone: nn.Module, args: tuple, kwargs: dict) -> None:
    pixel_values = args[0] if args else kwargs["pixel_values"]
    patch_size = backbone.config.patch_size
    grid = (pixel_values.shape[-2] // patch_size, pixel_values.shape[-1] // patch_size)
    for module in backbone.modules():
        if isinstance(module, TokenConvResidual):
            module.patch_grid = grid


class Adapter:
    """Base class: freezing policy shared by all adapters.

    Args:
        train_neck: whether the DPT neck (reassemble + fusion) trains.
        train_head: whether the depth head trains.
    """

    def __init__(self, train_neck: bool = False, train_head: bool = True):
        self.train_neck = train_neck
        self.train_head = train_head

    def apply(self, depth_net: nn.Module) -> None:
        """Inject the adapter into ``depth_net.backbone`` and set ``requires_grad`` everywhere.

        Args:
            depth_net: a network with ``backbone``, ``neck`` and ``head`` (DepthAnythingDepthNet).
        """
        for part in ("backbone", "neck", "head"):
            if not hasattr(depth_net, part):
                raise TypeError(
                    f"{type(self).__name__} adapts a DepthAnythingDepthNet; "
                    f"{type(depth_net).__name__} has no {part!r}"
                )
        depth_net.requires_grad_(False)
        for parameter in self.inject(depth_net.backbone):
            parameter.requires_grad_(True)
        depth_net.neck.requires_grad_(self.train_neck)
        depth_net.head.requires_grad_(self.train_head)

    def inject(self, backbone: nn.Module) -> list[nn.Parameter]:
        """Add the adapter modules to the (frozen) encoder; return the new parameters."""
        raise NotImplementedError

    def merge(self, depth_net: nn.Module) -> None:
        """Fold the adapter into the base weights, in place; the output stays the same."""
        raise NotImplementedError


class LoraAdapter(Adapter):
    """LoRA or DoRA from peft, injected into the DINOv2 encoder only.

    Args:
        rank: r.
        alpha: lora_alpha (the update is scaled by alpha / r).
        dropout: dropout on the adapter input.
        target_modules: names of the adapted linears inside each block, as the installed
            transformers names them in memory (5.x: q_proj, k_proj, v_proj, o_proj, fc1, fc2).
        use_dora: DoRA (adds a trainable magnitude vector of size out per adapted linear).
        train_neck: see :class:`Adapter`.
        train_head: see :class:`Adapter`.
    """

    def __init__(
        self,
        rank: int = 14,
        alpha: float = 16,
        dropout: float = 0.1,
        target_modules: Sequence[str] = ("q_proj", "v_proj"),
        use_dora: bool = False,
        train_neck: bool = False,
        train_head: bool = True,
    ):
        super().__init__(train_neck, train_head)
        self.config = LoraConfig(
            r=rank,
            lora_alpha=alpha,
            lora_dropout=dropout,
            target_modules=list(target_modules),
            use_dora=use_dora,
        )

    def inject(self, backbone: nn.Module) -> list[nn.Parameter]:
        """Wrap the target linears with peft LoRA/DoRA layers; return their parameters."""
        inject_adapter_in_model(self.config, backbone)
        return [p for name, p in backbone.named_parameters() if "lora_" in name]

    def merge(self, depth_net: nn.Module) -> None:
        """Merge peft's layers into their base linears and put the plain linears back."""

        def merged_base(layer: BaseTunerLayer) -> nn.Module:
            layer.merge()
            return layer.get_base_layer()

        _replace_modules(depth_net.backbone, BaseTunerLayer, merged_base)
        # peft leaves its config on the module; the merged encoder has no adapter left.
        if hasattr(depth_net.backbone, "peft_config"):
            del depth_net.backbone.peft_config


class VectorLoraAdapter(Adapter):
    """DARES' Vector-LoRA: ``W x + B (A x)`` (no alpha) with one rank per encoder block.

    Args:
        ranks: rank of each block, as many as the encoder has blocks (DARES, 12 blocks:
            14, 14, 12, 12, 10, 10, 8, 8, 8, 8, 8, 8).
        target_modules: linears adapted in every block (DARES: query and value).
        train_neck: see :class:`Adapter` (DARES: trained).
        train_head: see :class:`Adapter` (DARES: trained).
    """

    def __init__(
        self,
        ranks: Sequence[int] = DARES_RANKS,
        target_modules: Sequence[str] = ("q_proj", "v_proj"),
        train_neck: bool = True,
        train_head: bool = True,
    ):
        super().__init__(train_neck, train_head)
        self.ranks = tuple(ranks)
        self.target_modules = tuple(target_modules)

    def inject(self, backbone: nn.Module) -> list[nn.Parameter]:
        """Wrap the target linears of block i with :class:`LoRALinear` of rank ``ranks[i]``."""
        blocks = backbone.encoder.layer
        if len(self.ranks) != len(blocks):
            raise ValueError(
                f"Vector-LoRA has {len(self.ranks)} ranks {list(self.ranks)} for an encoder "
                f"with {len(blocks)} blocks"
            )
        parameters = []
        for index, (block, rank) in enumerate(zip(blocks, self.ranks, strict=True)):
            for name in _block_linears(block, self.target_modules, index):
                wrapper = LoRALinear(block.get_submodule(name), rank)
                block.set_submodule(name, wrapper)
                parameters += [wrapper.lora_A, wrapper.lora_B]
        return parameters

    def merge(self, depth_net: nn.Module) -> None:
        """Replace every :class:`LoRALinear` by its merged ``nn.Linear``."""
        _replace_modules(depth_net.backbone, LoRALinear, LoRALinear.merged)


class DVLoraAdapter(Adapter):
    """EndoDAC's DV-LoRA on the MLP linears plus its residual conv blocks.

    EndoDAC trains A, B first and u, v later (a warm-up schedule); here all four train together.

    Args:
        rank: r (EndoDAC: 4).
        alpha: the update is scaled by alpha / r (EndoDAC: alpha = r = 4).
        dropout: dropout on the adapter input (EndoDAC: 0).
        target_modules: linears adapted in every block (EndoDAC: mlp fc1 and fc2).
        residual_blocks: 0-based blocks followed by a trainable :class:`TokenConvResidual`
            (EndoDAC: 2, 5, 8, 11); empty for none.
        train_neck: see :class:`Adapter` (EndoDAC: frozen).
        train_head: see :class:`Adapter` (EndoDAC: trained).
    """

    def __init__(
        self,
        rank: int = 4,
        alpha: float = 4,
        dropout: float = 0.0,
        target_modules: Sequence[str] = ("fc1", "fc2"),
        residual_blocks: Sequence[int] = ENDODAC_RESIDUAL_BLOCKS,
        train_neck: bool = False,
        train_head: bool = True,
    ):
        super().__init__(train_neck, train_head)
        self.rank = rank
        self.alpha = alpha
        self.dropout = dropout
        self.target_modules = tuple(target_modules)
        self.residual_blocks = tuple(residual_blocks)

    def inject(self, backbone: nn.Module) -> list[nn.Parameter]:
        """Wrap the MLP linears with :class:`DVLoRALinear`; add the residual conv blocks."""
        blocks = backbone.encoder.layer
        out_of_range = [i for i in self.residual_blocks if not 0 <= i < len(blocks)]
        if out_of_range:
            raise ValueError(
                f"residual_blocks {out_of_range} out of range for an encoder with "
                f"{len(blocks)} blocks"
            )
        parameters = []
        for index, block in enumerate(blocks):
            for name in _block_linears(block, self.target_modules, index):
                wrapper = DVLoRALinear(
                    block.get_submodule(name), self.rank, self.alpha, self.dropout
                )
                block.set_submodule(name, wrapper)
                parameters += [wrapper.lora_A, wrapper.lora_B, wrapper.lora_u, wrapper.lora_v]
        for index in self.residual_blocks:
            block = blocks[index]
            block.conv_residual = TokenConvResidual(backbone.config.hidden_size)
            # prepend: transformers' hidden-state capture hook must see the block's final output.
            block.register_forward_hook(_add_token_conv_residual, prepend=True)
            parameters += list(block.conv_residual.parameters())
        if self.residual_blocks:
            backbone.register_forward_pre_hook(_record_patch_grid, with_kwargs=True)
        return parameters

    def merge(self, depth_net: nn.Module) -> None:
        """Replace every :class:`DVLoRALinear` by its merged ``nn.Linear``.

        The residual conv blocks are not linear in the tokens and stay as they are.
        """
        _replace_modules(depth_net.backbone, DVLoRALinear, LoRALinear.merged)
