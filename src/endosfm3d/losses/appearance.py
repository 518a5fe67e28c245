"""AF-SfMLearner's appearance-flow losses (the R_k regulariser of EndoSfM3D).

Pure functions returning unweighted scalars; the weights (``transform_constraint``,
``transform_smoothness``, ``position_smoothness``) are applied by the caller from the loss
config. The refined target itself is :func:`endosfm3d.models.flow.refine_target`.
Masks are occlusion masks V (B, 1, H, W), 1 = visible, and are treated as constants.
"""

from __future__ import annotations

import torch
from torch import Tensor

from endosfm3d.losses.smoothness import image_gradients

_EPS = 1e-7


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """sum(values * mask) / sum(mask) over everything; 0 for an empty mask."""
    return (values * mask).sum() / mask.sum().clamp_min(_EPS)


def transform_constraint(refined: Tensor, registration: Tensor, mask: Tensor) -> Tensor:
    """L_ax: masked mean of |refined - registration| with the registration as a constant.

    Aligns the appearance flow with the optical flow: the brightness-corrected target should
    look like the source registered onto it. The registration is detached so this term trains
    the transform net only.

    Args:
        refined: (B, 3, H, W) refined target ``clamp(target + transform * V, 0, 1)``.
        registration: (B, 3, H, W) source registered onto the target by the flow.
        mask: (B, 1, H, W) occlusion mask V.

    Returns:
        scalar: sum over pixels of V * mean_c |refined - registration|, divided by sum(V).
    """
    error = (refined - registration.detach()).abs().mean(1, keepdim=True)
    return _masked_mean(error, mask.detach())


def residual_smoothness(
    transform: Tensor, target: Tensor, registration: Tensor, mask: Tensor
) -> Tensor:
    """L_rs: first-order smoothness of the appearance residual, edge-aware on the residual.

    AF-SfMLearner's ``get_smooth_bright``: with r = target - registration,
    ``sum(mean_c|dx C| * exp(-mean_c|dx r|) * V_x) / sum(V_x)`` plus the same along y, where
    d is a forward difference and V_x, V_y the mask at the first pixel of each difference.
    The residual r only sets the weights, so it is detached (gradient to ``transform`` only).

    Args:
        transform: (B, 3, H, W) appearance residual C_delta.
        target: (B, 3, H, W) target image.
        registration: (B, 3, H, W) source registered onto the target.
        mask: (B, 1, H, W) occlusion mask V.

    Returns:
        scalar loss.
    """
    residual = (target - registration).detach()
    mask = mask.detach()
    cx, cy = image_gradients(transform)
    rx, ry = image_gradients(residual)
    smooth_x = cx.abs().mean(1, keepdim=True) * torch.exp(-rx.abs().mean(1, keepdim=True))
    smooth_y = cy.abs().mean(1, keepdim=True) * torch.exp(-ry.abs().mean(1, keepdim=True))
    return _masked_mean(smooth_x, mask[..., :, :-1]) + _masked_mean(smooth_y, mask[..., :-1, :])


def flow_smoothness(flow: Tensor, image: Tensor) -> Tensor:
    """Position (optical-flow) smoothness: first order, edge-aware, as AF-SfMLearner.

    AF-SfMLearner applies Monodepth2's ``get_smooth_loss`` to the raw flow (no mean
    normalisation, unlike disparity): ``mean(|dx F| * exp(-mean_c|dx I|))`` over both flow
    channels, plus the same along y. AF divides it by 2**s at scale s; the caller does that.

    Args:
        flow: (B, 2, h, w) flow at one scale.
        image: (B, 3, h, w) target image at the same resolution (a constant).

    Returns:
        scalar loss.
    """
    fx, fy = image_gradients(flow)
    ix, iy = image_gradients(image.detach())
    wx = torch.exp(-ix.abs().mean(1, keepdim=True))
    wy = torch.exp(-iy.abs().mean(1, keepdim=True))
    return (fx.abs() * wx).mean() + (fy.abs() * wy).mean()
