"""One intrinsics estimate for a stretch of video from per-pair predictions."""

from __future__ import annotations

import torch
from torch import Tensor

from endosfm3d.geometry import make_intrinsics
from endosfm3d.metrics.intrinsics import INTRINSICS_COLUMNS, intrinsics_parameters

# MAD of a normal distribution times this equals its standard deviation.
_MAD_TO_STD = 1.4826


def aggregate_intrinsics(K: Tensor) -> tuple[Tensor, dict[str, float]]:
    """Robust per-sequence intrinsics: the median of each of fx, fy, cx, cy.

    Per-pair predictions are noisy where the motion constrains K poorly (little rotation,
    see Gordon et al. 2019), so the median is used rather than the mean and the spread is
    reported alongside.

    Args:
        K: (N, 3, 3) predicted intrinsics of N frame pairs, all for the same image size.

    Returns:
        K_est: (3, 3) zero-skew intrinsics from the medians.
        spread: for each parameter p in (fx, fy, cx, cy): ``p_mad_std`` (1.4826 x median
        absolute deviation, a standard deviation robust to outliers) and ``p_iqr``
        (75th minus 25th percentile), in pixels; plus ``num_pairs``.
    """
    if K.ndim != 3 or K.shape[-2:] != (3, 3) or K.shape[0] == 0:
        raise ValueError(f"K must have shape (N, 3, 3) with N >= 1, got {tuple(K.shape)}")
    if not torch.isfinite(K).all():
        raise ValueError("K contains non-finite values")
    values = intrinsics_parameters(K).double()
    quartiles = torch.quantile(values, values.new_tensor([0.25, 0.5, 0.75]), dim=0)
    median = quartiles[1]
    mad = torch.quantile((values - median).abs(), 0.5, dim=0)
    K_est = make_intrinsics(*median.to(K.dtype).unbind(-1))
    spread: dict[str, float] = {"num_pairs": float(K.shape[0])}
    for i, name in enumerate(INTRINSICS_COLUMNS):
        spread[f"{name}_mad_std"] = float(_MAD_TO_STD * mad[i])
        spread[f"{name}_iqr"] = float(quartiles[2, i] - quartiles[0, i])
    return K_est, spread
