"""Monocular depth evaluation: per-image alignment, the seven standard errors, a Metric.

The community protocol (Monodepth2, Godard et al. 2019, as the SCARED peers AF-SfMLearner,
Shao et al. 2022, and EndoDAC, Cui et al. 2024, run it): resize the predicted disparity to the
ground-truth resolution, take ``depth = 1 / disp``, keep pixels with ``min_depth < gt <
max_depth``, scale each prediction by ``median(gt) / median(pred)``, clamp it to
``[min_depth, max_depth]``, compute the errors per image and average them over images.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

# the valid ground-truth range of the community protocol (mm; SCARED's), the default of a
# data config's min_depth / max_depth (conf/data/shared/datamodule.yaml)
GT_MIN_DEPTH = 1e-3
GT_MAX_DEPTH = 150.0
DEPTH_COLUMNS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
ALIGNMENT_MODES = ("median", "mean_inverse", "lstsq_scale_shift", "none")


def pred_disp_to_gt_depth(scaled_disp: Tensor, gt_size: tuple[int, int]) -> Tensor:
    """Predicted depth at ground-truth resolution, as the evaluation protocol builds it.

    The disparity is resized (bilinear, ``align_corners=False``, the half-pixel convention of
    ``cv2.resize`` that the peers use) before inverting, so depth is interpolated in disparity
    space.

    Args:
        scaled_disp: (B, 1, h, w) disparity already mapped by ``disp_to_depth`` (its first
            output ``1 / depth``, not the raw sigmoid).
        gt_size: (H, W) of the ground-truth depth maps.

    Returns:
        (B, 1, H, W) depth ``1 / resize(scaled_disp)``.
    """
    if scaled_disp.ndim != 4 or scaled_disp.shape[1] != 1:
        raise ValueError(f"scaled_disp must be (B, 1, h, w), got {tuple(scaled_disp.shape)}")
    disp = F.interpolate(scaled_disp, size=tuple(gt_size), mode="bilinear", align_corners=False)
    if not (disp > 0).all():
        raise ValueError(
            "scaled_disp has non-positive values; pass the scaled disparity from disp_to_depth"
        )
    return 1.0 / disp


def align_depth(
    pred: Tensor, gt: Tensor, mask: Tensor, mode: str = "median"
) -> tuple[Tensor, Tensor]:
    """Align each predicted depth map to its ground truth over the valid pixels.

    Modes (statistics over the pixels where ``mask`` is True, separately per image):

    * ``"median"``: ``pred * s`` with ``s = median(gt) / median(pred)`` (community default;
      the median of an even count is the mean of the two middle values, as ``np.median``).
    * ``"mean_inverse"``: ``pred * s`` with ``s = mean(1 / pred) / mean(1 / gt)``, so that the
      mean inverse depth of the scaled prediction equals that of the ground truth (what the
      EndoSfM3D reference code does).
    * ``"lstsq_scale_shift"``: ``s * pred + t`` with (s, t) minimising
      ``sum((s * pred + t - gt)**2)`` in *depth* space (not disparity space):
      ``s = cov(pred, gt) / var(pred)``, ``t = mean(gt) - s * mean(pred)``; s = 0 if the
      prediction is constant. The result may be non-positive; the metric clamps it.
    * ``"none"``: ``pred`` unchanged, ``s = 1``.

    Args:
        pred: (B, ...) predicted depth, one image per index of the first dimension.
        gt: (B, ...) ground-truth depth, same shape.
        mask: (B, ...) bool, True where the ground truth is valid.
        mode: one of :data:`ALIGNMENT_MODES`.

    Returns:
        (aligned, scale): the aligned prediction (B, ...) in ``pred``'s dtype (pixels outside
        the mask are transformed too) and the scale factor s per image (B,) in float64.

    Raises:
        ValueError: for an unknown mode, mismatched shapes, an image without a valid pixel,
            or a median / mean inverse depth that is not positive.
    """
    if mode not in ALIGNMENT_MODES:
        raise ValueError(f"unknown alignment mode {mode!r}; choose one of {ALIGNMENT_MODES}")
    if pred.shape != gt.shape or mask.shape != gt.shape:
        raise ValueError(
            f"pred {tuple(pred.shape)}, gt {tuple(gt.shape)} and mask {tuple(mask.shape)} "
            "must have the same shape"
        )
    scales, shifts = [], []
    for i in range(pred.shape[0]):
        p = pred[i][mask[i]].double()
        g = gt[i][mask[i]].double()
        if p.numel() == 0:
            raise ValueError(f"image {i} has no valid ground-truth pixel to align on")
        scale, shift = _scale_and_shift(p, g, mode, i)
        scales.append(scale)
        shifts.append(shift)
    scale = torch.stack(scales)
    shift = torch.stack(shifts)
    view = (-1,) + (1,) * (pred.ndim - 1)
    aligned = pred.double() * scale.view(view) + shift.view(view)
    return aligned.to(pred.dtype), scale


def _scale_and_shift(p: Tensor, g: Tensor, mode: str, image: int) -> tuple[Tensor, Tensor]:
    zero = p.new_zeros(())
    if mode == "none":
        return p.new_ones(()), zero
    if mode == "median":
        median_pred = torch.quantile(p, 0.5)
        if median_pred <= 0:
            raise ValueError(f"image {image}: median predicted depth is {median_pred.item()}")
        return torch.quantile(g, 0.5) / median_pred, zero
    if mode == "mean_inverse":
        if (p <= 0).any():
            raise ValueError(f"image {image}: mean_inverse alignment needs positive depths")
        return (1.0 / p).mean() / (1.0 / g).mean(), zero
    p_centred = p - p.mean()
    variance = (p_centred**2).sum()
    scale = (p_centred * (g - g.mean())).sum() / variance if variance > 0 else zero
    return scale, g.mean() - scale * p.mean()


def depth_errors(gt: Tensor, pred: Tensor) -> dict[str, Tensor]:
    """The seven standard depth errors over a set of valid pixels.

    ``thresh = max(gt / pred, pred / gt)``; ``a1, a2, a3 = mean(thresh < 1.25 ** k)`` for
    k = 1, 2, 3; ``abs_rel = mean(|gt - pred| / gt)``; ``sq_rel = mean((gt - pred)**2 / gt)``;
    ``rmse = sqrt(mean((gt - pred)**2))``; ``rmse_log = sqrt(mean((log gt - log pred)**2))``.

    Args:
        gt: (...) positive ground-truth depths (only valid pixels).
        pred: (...) positive predicted depths, same shape.

    Returns:
        Scalar float64 tensors keyed by :data:`DEPTH_COLUMNS`, in that order.
    """
    if gt.shape != pred.shape:
        raise ValueError(f"gt {tuple(gt.shape)} and pred {tuple(pred.shape)} differ in shape")
    if gt.numel() == 0:
        raise ValueError("depth_errors needs at least one valid pixel")
    gt = gt.double().flatten()
    pred = pred.double().flatten()
    thresh = torch.maximum(gt / pred, pred / gt)
    diff = gt - pred
    errors = {
        "abs_rel": (diff.abs() / gt).mean(),
        "sq_rel": (diff**2 / gt).mean(),
        "rmse": (diff**2).mean().sqrt(),
        "rmse_log": ((gt.log() - pred.log()) ** 2).mean().sqrt(),
    }
    for k, name in enumerate(("a1", "a2", "a3"), start=1):
        errors[name] = (thresh < 1.25**k).double().mean()
    return errors


class DepthMetrics(Metric):
    """Per-image depth errors averaged over a split, with per-image scale alignment.

    Each image: valid pixels ``min_depth < gt < max_depth`` (0 and NaN ground truth are
    invalid) inside the optional crop; alignment by ``alignment`` (see :func:`align_depth`);
    optional clamp of the aligned prediction to ``[min_depth, max_depth]``; the errors of
    :func:`depth_errors`. Images without any valid pixel are skipped and counted.

    ``compute()`` returns the per-image means keyed by :data:`DEPTH_COLUMNS` plus
    ``num_images`` (evaluated), ``skipped``, and ``scale_median`` / ``scale_std`` (median and
    population std of the per-image scale factors, the ratios Monodepth2 prints). Error sums
    are float64 ``sum`` states and the scale factors a ``cat`` state, so DDP sync gives the
    same numbers as one process (up to the duplicates a padding DistributedSampler adds).

    Args:
        min_depth, max_depth: valid ground-truth range and clamp range (mm).
        alignment: one of :data:`ALIGNMENT_MODES`.
        crop: optional evaluation box ``(top, left, bottom, right)``, bottom/right exclusive.
            If any entry is a float, all are fractions in [0, 1] of the height (top, bottom)
            and width (left, right), truncated to pixels as Monodepth2 does; if all are ints
            they are pixel indices. (EndoDAC's C3VD crop ``(200, 180, 1150, 900)`` is an image
            crop in (left, top, right, bottom) order applied before resizing, not this box.)
        clamp: clamp aligned predictions to ``[min_depth, max_depth]`` (the protocol does).
    """

    is_differentiable = False
    higher_is_better = None
    full_state_update = False

    def __init__(
        self,
        min_depth: float = GT_MIN_DEPTH,
        max_depth: float = GT_MAX_DEPTH,
        alignment: str = "median",
        crop: Sequence[float] | None = None,
        clamp: bool = True,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if not 0 <= min_depth < max_depth:
            raise ValueError(f"need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
        if alignment not in ALIGNMENT_MODES:
            raise ValueError(f"unknown alignment {alignment!r}; choose one of {ALIGNMENT_MODES}")
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        self.alignment = alignment
        self.crop = _check_crop(crop)
        self.clamp = clamp
        self.add_state("error_sums", torch.zeros(len(DEPTH_COLUMNS), dtype=torch.float64), "sum")
        self.add_state("num_images", torch.zeros((), dtype=torch.long), "sum")
        self.add_state("skipped", torch.zeros((), dtype=torch.long), "sum")
        self.add_state("scale_factors", [], "cat")

    def update(self, pred_depth: Tensor, gt_depth: Tensor) -> None:
        """Add a batch of predictions.

        Args:
            pred_depth: (B, 1, H, W) predicted depth at ground-truth resolution (see
                :func:`pred_disp_to_gt_depth`); must be finite everywhere.
            gt_depth: (B, 1, H, W) ground-truth depth, 0 where invalid.
        """
        if pred_depth.ndim != 4 or pred_depth.shape[1] != 1:
            raise ValueError(f"pred_depth must be (B, 1, H, W), got {tuple(pred_depth.shape)}")
        if gt_depth.shape != pred_depth.shape:
            raise ValueError(
                f"gt_depth {tuple(gt_depth.shape)} and pred_depth {tuple(pred_depth.shape)} "
                "differ; resize the prediction to the ground truth with pred_disp_to_gt_depth"
            )
        finite = torch.isfinite(pred_depth).flatten(1).all(1)
        if not finite.all():
            bad = (~finite).nonzero().flatten().tolist()
            raise ValueError(f"pred_depth has NaN or inf values in batch images {bad}")
        valid = (gt_depth > self.min_depth) & (gt_depth < self.max_depth)
        if self.crop is not None:
            valid &= self._crop_mask(*gt_depth.shape[-2:], device=gt_depth.device)
        has_valid = valid.flatten(1).any(1)
        self.skipped += (~has_valid).sum()
        if not has_valid.any():
            return
        pred, gt, valid = pred_depth[has_valid], gt_depth[has_valid], valid[has_valid]
        aligned, scale = align_depth(pred.double(), gt.double(), valid, self.alignment)
        for i in range(aligned.shape[0]):
            p = aligned[i][valid[i]]
            if self.clamp:
                p = p.clamp(self.min_depth, self.max_depth)
            errors = depth_errors(gt[i][valid[i]], p)
            self.error_sums += torch.stack([errors[name] for name in DEPTH_COLUMNS])
        self.num_images += aligned.shape[0]
        self.scale_factors.append(scale)

    def compute(self) -> dict[str, Tensor]:
        if self.num_images == 0:
            raise RuntimeError(
                f"DepthMetrics: no image had a ground-truth pixel in ({self.min_depth}, "
                f"{self.max_depth}) ({int(self.skipped)} skipped); check depth units and layout"
            )
        means = self.error_sums / self.num_images
        scales = dim_zero_cat(self.scale_factors)
        out = {name: means[i] for i, name in enumerate(DEPTH_COLUMNS)}
        out["scale_median"] = torch.quantile(scales, 0.5)
        out["scale_std"] = scales.std(correction=0)
        out["num_images"] = self.num_images
        out["skipped"] = self.skipped
        return out

    def _crop_mask(self, height: int, width: int, device: torch.device) -> Tensor:
        top, left, bottom, right = self.crop
        if isinstance(top, float):
            top, bottom = int(top * height), int(bottom * height)
            left, right = int(left * width), int(right * width)
        elif bottom > height or right > width:
            raise ValueError(f"crop {self.crop} exceeds the {height}x{width} ground truth")
        mask = torch.zeros(height, width, dtype=torch.bool, device=device)
        mask[top:bottom, left:right] = True
        return mask


def _check_crop(crop: Sequence[float] | None) -> tuple | None:
    if crop is None:
        return None
    crop = tuple(crop)
    if len(crop) != 4:
        raise ValueError(f"crop must be (top, left, bottom, right), got {crop}")
    if any(isinstance(v, float) for v in crop):
        crop = tuple(float(v) for v in crop)
        if not all(0.0 <= v <= 1.0 for v in crop):
            raise ValueError(f"fractional crop {crop} must lie in [0, 1]; give pixels as ints")
    elif not all(isinstance(v, int) and v >= 0 for v in crop):
        raise ValueError(f"crop {crop} must be non-negative ints (pixels) or floats (fractions)")
    top, left, bottom, right = crop
    if not (top < bottom and left < right):
        raise ValueError(f"crop {crop} is empty: need top < bottom and left < right")
    return crop
