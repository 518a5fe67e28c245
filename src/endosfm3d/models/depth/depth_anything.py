"""Depth Anything V2 (DINOv2 ViT encoder + DPT decoder) as the SfM depth network.

Built on transformers' ``DepthAnythingForDepthEstimation`` with locally constructed configs (no
download). Two output modes share one set of weights:

- SfM mode (:meth:`DepthAnythingDepthNet.forward`): the head is shared over the four fusion
  outputs and ends in a sigmoid, giving 4 disparity scales for ``disp_to_depth`` (as DARES and the
  paper's reference code do).
- plain DA2 mode (:meth:`DepthAnythingDepthNet.forward_relative`): the official relative
  disparity (finest fusion output, ReLU head), for compatibility checks against the official code.
"""

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

from endosfm3d.models.depth.da2_checkpoint import is_official_state_dict, load_official_state_dict

PATCH_SIZE = 14
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# The official code adds this to the patch grid before computing the interpolation scale.
OFFICIAL_POS_EMBED_OFFSET = 0.1
_STATE_DICT_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt")


class RandomWeightsWarning(UserWarning):
    """A depth network was built without pretrained weights."""


@dataclass(frozen=True)
class EncoderSpec:
    """Sizes of one Depth Anything V2 variant.

    Attributes:
        hidden_size: ViT width D.
        num_layers: number of transformer blocks.
        num_heads: attention heads.
        features: DPT fusion width.
        out_channels: reassemble widths of the four stages.
        intermediate_layers: 0-based blocks whose outputs feed the DPT (official indexing;
            transformers' ``out_indices`` are these + 1 because its index 0 is the embedding).
        head_hidden_size: width of the head's second convolution.
    """

    hidden_size: int
    num_layers: int
    num_heads: int
    features: int
    out_channels: tuple[int, int, int, int]
    intermediate_layers: tuple[int, int, int, int]
    head_hidden_size: int = 32


ENCODER_SPECS = {
    "vits": EncoderSpec(384, 12, 6, 64, (48, 96, 192, 384), (2, 5, 8, 11)),
    "vitb": EncoderSpec(768, 12, 12, 128, (96, 192, 384, 768), (2, 5, 8, 11)),
    "vitl": EncoderSpec(1024, 24, 16, 256, (256, 512, 1024, 1024), (4, 11, 17, 23)),
    # vits' depth and layer indices (so every adapter config applies), tiny widths: for tests.
    "tiny": EncoderSpec(32, 12, 2, 16, (8, 16, 32, 32), (2, 5, 8, 11), head_hidden_size=8),
}


def depth_anything_config(encoder: str) -> DepthAnythingConfig:
    """The transformers config of a Depth Anything V2 variant (relative-depth head).

    Args:
        encoder: one of ``ENCODER_SPECS`` ("vits", "vitb", "vitl", "tiny").
    """
    if encoder not in ENCODER_SPECS:
        raise ValueError(f"unknown DA2 encoder {encoder!r}; expected one of {list(ENCODER_SPECS)}")
    spec = ENCODER_SPECS[encoder]
    backbone = Dinov2Config(
        hidden_size=spec.hidden_size,
        num_hidden_layers=spec.num_layers,
        num_attention_heads=spec.num_heads,
        image_size=518,
        patch_size=PATCH_SIZE,
        layer_norm_eps=1e-6,
        out_indices=[i + 1 for i in spec.intermediate_layers],
        reshape_hidden_states=False,
    )
    return DepthAnythingConfig(
        backbone_config=backbone,
        patch_size=PATCH_SIZE,
        reassemble_hidden_size=spec.hidden_size,
        neck_hidden_sizes=list(spec.out_channels),
        fusion_hidden_size=spec.features,
        head_hidden_size=spec.head_hidden_size,
        depth_estimation_type="relative",
    )


class OfficialPosEmbedDinov2Embeddings(Dinov2Embeddings):
    """DINOv2 embeddings with the official Depth Anything V2 position-embedding interpolation.

    The official code resizes the 37x37 grid of position embeddings bicubically with
    ``scale_factor = ((H/14 + 0.1) / 37, (W/14 + 0.1) / 37)``; transformers instead resizes to
    ``size = (H/14, W/14)``. Both give the same grid shape but sample it at slightly different
    points (up to 4e-2 apart in the embedding, about 2e-3 in the DA2-S output at 266x350). At the
    pretraining size (518x518) neither interpolates.
    """

    def interpolate_pos_encoding(self, embeddings: Tensor, height: int, width: int) -> Tensor:
        """Position embeddings for an image of ``height`` x ``width`` pixels.

        Args:
            embeddings: (B, 1 + N, D) patch tokens with the class token first.

        Returns:
            (1, 1 + N, D) position embeddings in ``embeddings``' dtype.
        """
        num_patches = embeddings.shape[1] - 1
        num_positions = self.position_embeddings.shape[1] - 1
        if num_patches == num_positions and height == width:
            return self.position_embeddings
        positions = self.position_embeddings.float()
        grid = int(math.sqrt(num_positions))
        dim = positions.shape[-1]
        patch_height, patch_width = self.patch_embeddings.patch_size
        patch_positions = positions[:, 1:].reshape(1, grid, grid, dim).permute(0, 3, 1, 2)
        patch_positions = F.interpolate(
            patch_positions,
            scale_factor=(
                (height // patch_height + OFFICIAL_POS_EMBED_OFFSET) / grid,
                (width // patch_width + OFFICIAL_POS_EMBED_OFFSET) / grid,
            ),
            mode="bicubic",
            align_corners=False,
        )
        patch_positions = patch_positions.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat((positions[:, :1], patch_positions), dim=1).to(embeddings.dtype)


def network_input_size(height: int, width: int) -> tuple[int, int]:
    """The input size the ViT sees: each side rounded to the nearest multiple of 14 (halves up).

    256x320 -> 252x322; sides that are already multiples of 14 are kept.
    """
    return tuple(
        max(1, math.floor(side / PATCH_SIZE + 0.5)) * PATCH_SIZE for side in (height, width)
    )


def _is_transformers_source(weights: str) -> bool:
    path = Path(weights)
    if path.is_dir():
        return True
    if path.exists():
        return False
    if path.suffix in _STATE_DICT_SUFFIXES:
        raise FileNotFoundError(f"DA2 weights file not found: {path}")
    # Neither a local folder nor a file: a hub id, passed through to from_pretrained.
    return True


def _floating_dtype(dtype: str | torch.dtype) -> torch.dtype:
    """The torch dtype named by ``dtype``; a ValueError unless it is a floating-point one."""
    resolved = getattr(torch, dtype, None) if isinstance(dtype, str) else dtype
    if not isinstance(resolved, torch.dtype) or not resolved.is_floating_point:
        raise ValueError(
            f"dtype must name a floating-point torch dtype (float32, bfloat16, float16), "
            f"got {dtype!r}"
        )
    return resolved


def _from_pretrained(weights: str, config: DepthAnythingConfig) -> DepthAnythingForDepthEstimation:
    try:
        model, info = DepthAnythingForDepthEstimation.from_pretrained(
            weights, config=config, output_loading_info=True
        )
    except RuntimeError as err:
        raise ValueError(f"{weights}: tensor shapes do not match the config: {err}") from err
    problems = {
        kind: sorted(map(str, keys))
        for kind in ("missing_keys", "unexpected_keys", "mismatched_keys")
        if (keys := info.get(kind))
    }
    if problems:
        raise KeyError(f"{weights}: transformers checkpoint does not match the config: {problems}")
    return model


class DepthAnythingDepthNet(nn.Module):
    """Depth Anything V2 depth network with the shared SfM depth-net contract.

    Input images are resized internally to :func:`network_input_size` (nearest multiples of 14,
    e.g. 256x320 -> 252x322, bilinear); the head's upsampling then produces each output scale
    directly at the caller's size, so no output is resized twice.

    Args:
        encoder: "vits", "vitb", "vitl" (sizes of the official checkpoints) or "tiny" (tests).
        weights: None (random init: transformers' for the encoder, PyTorch's default for the
            decoder convolutions, with a :class:`RandomWeightsWarning`); a local transformers
            ``save_pretrained`` folder (a string that is neither a folder nor an existing file is
            passed to ``from_pretrained`` as a hub id, which fails offline); an official
            ``depth_anything_v2_{vits,vitb,vitl}.pth``; or a ``state_dict()`` of this module.
            Every load is strict: missing or unexpected keys raise an error naming them.
        imagenet_norm: normalise [0, 1] images with the ImageNet mean/std (as DA2 was trained)
            before the encoder. Off by default: the peers feed [0, 1] images.
        official_pos_embed: interpolate position embeddings as the official code does (see
            :class:`OfficialPosEmbedDinov2Embeddings`); needed to reproduce official outputs at
            sizes other than 518x518. False keeps transformers' interpolation.
        dtype: floating-point dtype of the weights ("float32", "bfloat16", "float16" or a
            ``torch.dtype``), whatever dtype the weights are stored in: transformers would
            otherwise load a folder saved in float16 as a float16 model, which computes in
            float16 (outputs off by its rounding) and trains float16 weights.

    Attributes:
        num_scales: number of disparity scales returned by :meth:`forward` (4).
    """

    num_scales = 4

    def __init__(
        self,
        encoder: str = "vits",
        weights: str | Path | None = None,
        imagenet_norm: bool = False,
        official_pos_embed: bool = True,
        dtype: str | torch.dtype = "float32",
    ) -> None:
        super().__init__()
        weights_dtype = _floating_dtype(dtype)
        config = depth_anything_config(encoder)
        self.encoder = encoder
        self.imagenet_norm = imagenet_norm
        from_transformers = weights is not None and _is_transformers_source(str(weights))
        if from_transformers:
            self.model = _from_pretrained(str(weights), config)
        else:
            self.model = DepthAnythingForDepthEstimation(config)
        if official_pos_embed:
            self.model.backbone.embeddings.__class__ = OfficialPosEmbedDinov2Embeddings
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if weights is None:
            self._reset_decoder()
            warnings.warn(
                f"DepthAnythingDepthNet({encoder!r}) has NO pretrained weights: it is randomly "
                "initialised and its depth is meaningless until trained. Pass weights= an "
                "official .pth, a transformers folder or a saved state dict.",
                RandomWeightsWarning,
                stacklevel=2,
            )
        elif not from_transformers:
            self._load_state_file(Path(weights))
        self.model.to(weights_dtype)

    def _reset_decoder(self) -> None:
        # transformers draws decoder convs from N(0, 0.02) with zero bias, which makes the random
        # net's disparity constant to 1e-6; PyTorch's default init (the official DPT head's)
        # does not.
        for module in (*self.model.neck.modules(), *self.model.head.modules()):
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                module.reset_parameters()

    def _load_state_file(self, path: Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if is_official_state_dict(state):
            load_official_state_dict(self.model, state, source=str(path))
            return
        try:
            missing, unexpected = self.load_state_dict(state, strict=False)
        except RuntimeError as err:
            raise ValueError(f"{path}: tensor shapes do not match the model: {err}") from err
        if missing or unexpected:
            raise KeyError(
                f"{path}: not a state dict of DepthAnythingDepthNet({self.encoder!r}); "
                f"missing keys: {sorted(missing)}; unexpected keys: {sorted(unexpected)}"
            )

    @property
    def backbone(self) -> nn.Module:
        """The DINOv2 encoder (where adapters go)."""
        return self.model.backbone

    @property
    def neck(self) -> nn.Module:
        """The DPT reassemble + fusion stages."""
        return self.model.neck

    @property
    def head(self) -> nn.Module:
        """The depth head (conv1, conv2, conv3)."""
        return self.model.head

    def save_pretrained(self, folder: str | Path) -> None:
        """Save in transformers format (config + weights), loadable with ``weights=folder``."""
        self.model.save_pretrained(folder)

    def preprocess(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) images in [0, 1] -> (B, 3, H', W') encoder input, H', W' multiples of 14."""
        if self.imagenet_norm:
            images = (images - self.mean) / self.std
        size = network_input_size(*images.shape[-2:])
        if tuple(images.shape[-2:]) != size:
            images = F.interpolate(images, size=size, mode="bilinear", align_corners=False)
        return images

    def encoder_tokens(self, pixel_values: Tensor) -> tuple[Tensor, ...]:
        """Layer-normalised tokens of the four intermediate blocks.

        Args:
            pixel_values: (B, 3, H', W') encoder input, sides multiples of 14.

        Returns:
            4 tensors (B, 1 + N, D), class token first, N = H'/14 * W'/14.
        """
        return self.model.backbone(pixel_values).feature_maps

    def _fused_features(self, images: Tensor) -> list[Tensor]:
        pixel_values = self.preprocess(images)
        patch_height, patch_width = (side // PATCH_SIZE for side in pixel_values.shape[-2:])
        tokens = self.encoder_tokens(pixel_values)
        # Coarsest first: fusion outputs at 1, 2, 4 and 8 times the patch grid.
        return self.model.neck(list(tokens), patch_height, patch_width)

    def _head_logits(self, features: Tensor, size: tuple[int, int]) -> Tensor:
        head = self.model.head
        hidden = head.conv1(features)
        hidden = F.interpolate(hidden, size=size, mode="bilinear", align_corners=True)
        hidden = head.activation1(head.conv2(hidden))
        return head.conv3(hidden)

    def forward(self, images: Tensor) -> list[Tensor]:
        """Sigmoid disparities at 4 scales (SfM mode).

        Args:
            images: (B, 3, H, W) in [0, 1].

        Returns:
            4 tensors, element s of shape (B, 1, H // 2**s, W // 2**s), values in (0, 1); scale s
            comes from the fusion output at 8 / 2**s times the patch grid.
        """
        height, width = images.shape[-2:]
        fused = self._fused_features(images)
        return [
            torch.sigmoid(self._head_logits(fused[-1 - s], (height // 2**s, width // 2**s)))
            for s in range(self.num_scales)
        ]

    def forward_relative(self, images: Tensor) -> Tensor:
        """The official DA2 relative disparity (finest fusion output, ReLU head).

        With sides that are multiples of 14, no ImageNet normalisation and official weights,
        this reproduces the official ``DepthAnythingV2.forward``.

        Args:
            images: (B, 3, H, W), fed as they are (apart from ``imagenet_norm``).

        Returns:
            (B, H, W) non-negative relative disparity.
        """
        fused = self._fused_features(images)
        return F.relu(self._head_logits(fused[-1], tuple(images.shape[-2:]))).squeeze(1)
