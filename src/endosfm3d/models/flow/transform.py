"""AF-SfMLearner's "transform" network: the appearance flow (per-pixel brightness residual)."""

from __future__ import annotations

import torch
from torch import Tensor

from endosfm3d.models.flow.pair_net import PairEncoderDecoder


class TransformNet(PairEncoderDecoder):
    """Appearance residuals in (-1, 1) at several scales from ``cat(registration, target)``.

    Called as ``transform(registration, target)``: ``registration`` is the source registered
    onto the target by the position net's flow; the residual models the brightness change
    between the two (moving light source, specular highlights). Output s has shape
    (B, 3, H / 2**s, W / 2**s) and is tanh-bounded as in AF-SfMLearner. The output convs
    start at N(0, init_std) with zero bias, so the initial residual is ~0 and the refined
    target equals the target.

    Args:
        num_layers, weights, num_scales, init_std: see :class:`PairEncoderDecoder`.
    """

    out_channels = 3
    activation = staticmethod(torch.tanh)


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
