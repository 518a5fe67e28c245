"""AF-SfMLearner's "transform" network: the appearance flow (per-pixel brightness residual)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from endosfm3d.models.encoders import ResnetEncoder, SkipDecoder, check_input_size


class TransformNet(nn.Module):
    """Appearance residuals in (-1, 1) at several scales from ``cat(registration, target)``.

    ``registration`` is the source registered onto the target by the position net's flow;
    the residual models the brightness change between the two (moving light source, specular
    highlights). Output s has shape (B, 3, H / 2**s, W / 2**s) and is tanh-bounded as in
    AF-SfMLearner. The output convs start at N(0, init_std) with zero bias, so the initial
    residual is ~0 and the refined target equals the target.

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
            self.encoder.num_ch_enc,
            out_channels=3,
            num_scales=num_scales,
            activation=torch.tanh,
            output_init_std=init_std,
        )

    def forward(self, registration: Tensor, target: Tensor) -> list[Tensor]:
        """Images (B, 3, H, W) in [0, 1] (see check_input_size) -> residuals, finest first."""
        check_input_size(target, self.num_scales, type(self).__name__)
        return self.decoder(self.encoder(torch.cat([registration, target], 1)))


def refine_target(target: Tensor, transform: Tensor, visibility: Tensor) -> Tensor:
    """AF-SfMLearner's brightness-corrected target ``clamp(target + transform * V, 0, 1)``.

    Args:
        target: (B, 3, H, W) target image.
        transform: (B, 3, H, W) appearance residual at the target's resolution.
        visibility: (B, 1, H, W) occlusion mask V (1 = visible); treated as a constant.

    Returns:
        (B, 3, H, W) refined target.
    """
    return torch.clamp(target + transform * visibility.detach(), 0.0, 1.0)
