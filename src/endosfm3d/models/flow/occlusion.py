"""Occlusion mask by forward splatting (AF-SfMLearner's backward occlusion mask).

Direction convention, with :func:`endosfm3d.geometry.warp_by_flow`: a flow (B, 2, H, W)
defined on the grid of image A "points into" image B when A's pixel p corresponds to B's
position p + flow(p), i.e. ``warp_by_flow(B, flow)`` registers B onto A.

Splatting a map of ones from A along such a flow counts, for every pixel of B, how much of
A lands there. Pixels of B that receive (almost) nothing are not seen in A: occluded or
out of A's view. For the AF-SfMLearner losses on the target grid:

* ``flow_ts = PositionNet(target, source)`` lives on the target grid and points into the
  source: ``registration = warp_by_flow(source, flow_ts)``;
* the mask on the target grid needs the reverse flow ``flow_st = PositionNet(source,
  target)`` (source grid, pointing into the target): ``V = occlusion_mask(flow_st)``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def splat_weights(flow: Tensor) -> Tensor:
    """Total bilinear forward-splat weight each pixel of B receives from A's pixels.

    Each pixel of A sends weight 1 to its landing position p + flow(p), shared bilinearly
    among the four surrounding pixel centres of B; shares that fall outside B are dropped.
    Differentiable with respect to ``flow`` through the bilinear shares.

    Args:
        flow: (B, 2, H, W) flow (du, dv) in pixels on A's grid, pointing into B (same size).

    Returns:
        (B, 1, H, W) received weight on B's grid (1 everywhere for zero flow).
    """
    b, _, h, w = flow.shape
    rows = torch.arange(h, device=flow.device, dtype=flow.dtype).view(1, h, 1)
    cols = torch.arange(w, device=flow.device, dtype=flow.dtype).view(1, 1, w)
    # Landing position in pixel-index units: the centre j + 0.5 plus the flow, minus 0.5.
    x = (cols + flow[:, 0]).reshape(b, -1)
    y = (rows + flow[:, 1]).reshape(b, -1)
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    fx = x - x0
    fy = y - y0
    indices, shares = [], []
    for dx, dy, share in (
        (0, 0, (1 - fx) * (1 - fy)),
        (1, 0, fx * (1 - fy)),
        (0, 1, (1 - fx) * fy),
        (1, 1, fx * fy),
    ):
        xi = x0 + dx
        yi = y0 + dy
        inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
        indices.append((yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).long())
        shares.append(share * inside)
    received = flow.new_zeros(b, h * w).scatter_add(1, torch.cat(indices, 1), torch.cat(shares, 1))
    return received.view(b, 1, h, w)


def occlusion_mask(flow: Tensor, threshold: float = 0.95) -> Tensor:
    """Visibility of B's pixels from A: 1 where the splat weight exceeds ``threshold``.

    Args:
        flow: (B, 2, H, W) flow on A's grid pointing into B (see the module docstring; for
            the AF-SfMLearner target mask pass the source-to-target flow).
        threshold: minimum received weight of a visible pixel (0.95 in AF-SfMLearner).

    Returns:
        (B, 1, H, W) float mask on B's grid, 1 = visible, 0 = occluded; no gradient.
    """
    with torch.no_grad():
        return (splat_weights(flow) > threshold).to(flow.dtype)
