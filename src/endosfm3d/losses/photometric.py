"""Photometric reprojection loss: alpha * (1 - SSIM) / 2 + (1 - alpha) * L1."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

_C1 = 0.01**2
_C2 = 0.03**2


def _window_means(maps: Tensor) -> Tensor:
    """Mean over every 3x3 window (no padding) of each channel of (B, C, H, W) maps.

    Always in float32 or wider: autocast would run the convolution in bf16, and the
    variances ``E[x^2] - E[x]^2`` taken from the means would then lose most of their digits.
    """
    maps = maps if maps.dtype == torch.float64 else maps.float()
    channels = maps.shape[1]
    box = maps.new_full((channels, 1, 3, 3), 1 / 9)
    with torch.autocast(maps.device.type, enabled=False):
        return F.conv2d(maps, box, groups=channels)


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    """Per-pixel (1 - SSIM) / 2 over 3x3 windows with reflection padding, in [0, 1].

    The five window means (of x, y, x^2, y^2, xy) come from one depthwise box convolution
    over the stacked maps: the same means as ``avg_pool2d(3, 1)``, 3x faster forward +
    backward on CPU.

    Args:
        x: (B, C, H, W) image in [0, 1].
        y: (B, C, H, W) image in [0, 1].

    Returns:
        (B, C, H, W) dissimilarity.
    """
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    means = _window_means(torch.cat([x, y, x * x, y * y, x * y], 1))
    mu_x, mu_y, mean_xx, mean_yy, mean_xy = means.chunk(5, 1)
    sigma_x = mean_xx - mu_x * mu_x
    sigma_y = mean_yy - mu_y * mu_y
    sigma_xy = mean_xy - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + _C1) * (sigma_x + sigma_y + _C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def photometric_error(pred: Tensor, target: Tensor, alpha: float = 0.85) -> Tensor:
    """Per-pixel photometric error, averaged over colour channels.

    Args:
        pred: (B, C, H, W) synthesised image.
        target: (B, C, H, W) target image.
        alpha: weight of the SSIM term (0.85 in Monodepth2 and AF-SfMLearner).

    Returns:
        (B, 1, H, W) error map.
    """
    l1 = (pred - target).abs().mean(1, keepdim=True)
    if alpha == 0:
        return l1
    ssim = ssim_dissimilarity(pred, target).mean(1, keepdim=True)
    return alpha * ssim + (1 - alpha) * l1


def min_reprojection(
    errors: list[Tensor], identity_errors: list[Tensor] | None = None
) -> tuple[Tensor, Tensor]:
    """Monodepth2's per-pixel minimum over source frames, with optional automasking.

    Automasking adds the errors of the *unwarped* sources as candidates (with a tiny noise to
    break ties, as Monodepth2 does), so pixels that look static are ignored.

    Args:
        errors: per source frame, (B, 1, H, W) reprojection error.
        identity_errors: per source frame, the error of the unwarped source, or None.

    Returns:
        the selected per-pixel error (B, 1, H, W) and the automask (B, 1, H, W): 1 where a
        warped source won.
    """
    stacked = torch.cat(errors, 1)
    if identity_errors is None:
        return stacked.min(1, keepdim=True)[0], torch.ones_like(errors[0])
    identity = torch.cat(identity_errors, 1)
    identity = identity + torch.randn_like(identity) * 1e-5
    combined = torch.cat([identity, stacked], 1)
    value, idx = combined.min(1, keepdim=True)
    return value, (idx >= identity.shape[1]).to(value.dtype)


def masked_mean(
    x: Tensor,
    mask: Tensor | None = None,
    eps: float = 1e-7,
    dim: tuple[int, ...] | None = None,
) -> Tensor:
    """Mean of ``x`` over the pixels where ``mask`` is 1 (all pixels if None).

    With ``dim``, one mean per sample over those dimensions (e.g. ``(1, 2, 3)`` of a
    (B, C, H, W) map: one per pair); a sample with no pixel in its mask gives 0.
    """
    if mask is None:
        return x.mean() if dim is None else x.mean(dim)
    mask = mask.expand_as(x)
    if dim is None:
        return (x * mask).sum() / (mask.sum() + eps)
    return (x * mask).sum(dim) / mask.sum(dim).clamp_min(eps)
