"""AF-SfMLearner's "position" network: dense optical flow from the target to a source."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from endosfm3d.models.flow.pair_net import PairEncoderDecoder


class PositionNet(PairEncoderDecoder):
    """Optical flow at several scales from a ResNet on ``cat(target, source)``.

    Called as ``position(target, source)``. Output s is a flow (B, 2, H / 2**s, W / 2**s) on
    the target grid, channels (du, dv), in pixels of the FULL input resolution at every scale
    (as AF-SfMLearner, whose coarse flows are bilinearly upsampled without rescaling):
    :func:`upsample_flow` brings any scale to (H, W) and ``warp_by_flow(source, flow)`` then
    registers the source onto the target. The output convs start at N(0, 1e-5) with zero
    bias, so the initial flow is ~0 (identity).

    Args:
        num_layers, weights, num_scales, init_std: see :class:`PairEncoderDecoder`.
    """

    out_channels = 2


def upsample_flow(flow: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinearly resize a flow (B, 2, h, w) already in full-resolution pixels to ``size``."""
    return F.interpolate(flow, size=size, mode="bilinear", align_corners=False)
