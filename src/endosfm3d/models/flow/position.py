"""AF-SfMLearner's "position" network: dense optical flow from the target to a source."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from endosfm3d.models.encoders import ResnetEncoder, SkipDecoder, check_input_size


class PositionNet(nn.Module):
    """Optical flow at several scales from a ResNet on ``cat(target, source)``.

    Output s is a flow (B, 2, H / 2**s, W / 2**s) on the target grid, channels (du, dv), in
    pixels of the FULL input resolution at every scale (as AF-SfMLearner, whose coarse flows
    are bilinearly upsampled without rescaling): :func:`upsample_flow` brings any scale to
    (H, W) and ``warp_by_flow(source, flow)`` then registers the source onto the target. The
    output convs start at N(0, 1e-5) with zero bias, so the initial flow is ~0 (identity).

    Args:
        num_layers: ResNet depth.
        weights: optional local torchvision ImageNet state dict (first conv adapted to 6
            channels).
        num_scales: number of output scales.
        init_std: standard deviation of the output convs' initial weights.
    """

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
            self.encoder.num_ch_enc, out_channels=2, num_scales=num_scales, output_init_std=init_std
        )

    def forward(self, target: Tensor, source: Tensor) -> list[Tensor]:
        """Images (B, 3, H, W) in [0, 1] (see check_input_size) -> flows, finest first."""
        check_input_size(target, self.num_scales, type(self).__name__)
        return self.decoder(self.encoder(torch.cat([target, source], 1)))


def upsample_flow(flow: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinearly resize a flow (B, 2, h, w) already in full-resolution pixels to ``size``."""
    return F.interpolate(flow, size=size, mode="bilinear", align_corners=False)
