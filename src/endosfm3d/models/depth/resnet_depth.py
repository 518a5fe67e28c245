"""Monodepth2-style ResNet encoder-decoder depth network (the AF-SfMLearner depth net)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from endosfm3d.models.encoders import ResnetEncoder, SkipDecoder, check_input_size


class ResnetDepthNet(nn.Module):
    """Sigmoid disparity at several scales from one image.

    Same contract as the Depth Anything V2 depth net: ``forward(images)`` returns a list
    of ``num_scales`` disparities in (0, 1), element s of shape (B, 1, H / 2**s, W / 2**s);
    convert with :func:`endosfm3d.geometry.disp_to_depth`.

    Args:
        num_layers: ResNet depth (18 in Monodepth2 / AF-SfMLearner).
        weights: optional local torchvision ImageNet state dict for the encoder.
        num_scales: number of output scales.
    """

    def __init__(self, num_layers: int = 18, weights: str | None = None, num_scales: int = 4):
        super().__init__()
        self.num_scales = num_scales
        self.encoder = ResnetEncoder(num_layers, in_channels=3, weights=weights)
        self.decoder = SkipDecoder(
            self.encoder.num_ch_enc, out_channels=1, num_scales=num_scales, activation=torch.sigmoid
        )

    def forward(self, images: Tensor) -> list[Tensor]:
        """Images (B, 3, H, W) in [0, 1] (see check_input_size) -> list of disparities."""
        check_input_size(images, self.num_scales, type(self).__name__)
        return self.decoder(self.encoder(images))
