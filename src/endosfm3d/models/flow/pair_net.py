"""The encoder-decoder both AF-SfMLearner flow nets are built from."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from endosfm3d.models.encoders import ResnetEncoder, SkipDecoder, check_input_size


class PairEncoderDecoder(nn.Module):
    """Multi-scale maps from a ResNet U-Net on an image pair ``cat(first, second)``.

    A subclass names its output: ``out_channels`` and the ``activation`` applied to every
    output (None for linear). Output s has shape (B, out_channels, H / 2**s, W / 2**s). The
    output convs start at N(0, init_std) with zero bias, so the initial output is
    ~``activation(0)``.

    Args:
        num_layers: ResNet depth.
        weights: optional local torchvision ImageNet state dict (first conv adapted to 6
            channels).
        num_scales: number of output scales.
        init_std: standard deviation of the output convs' initial weights.
    """

    out_channels: int
    activation: Callable[[Tensor], Tensor] | None = None

    def __init__(
        self,
        num_layers: int = 18,
        weights: str | None = None,
        num_scales: int = 4,
        init_std: float = 1e-5,
    ):
        super().__init__()
        self.num_scales = num_scales
        self.encoder = ResnetEncoder(num_layers, in_channels=6, weights=weights)
        self.decoder = SkipDecoder(
            self.encoder.num_ch_enc,
            out_channels=self.out_channels,
            num_scales=num_scales,
            activation=self.activation,
            output_init_std=init_std,
        )

    def forward(self, first: Tensor, second: Tensor) -> list[Tensor]:
        """Images (B, 3, H, W) in [0, 1] (see check_input_size) -> outputs, finest first."""
        check_input_size(first, self.num_scales, type(self).__name__)
        return self.decoder(self.encoder(torch.cat([first, second], 1)))
