"""Intrinsics evaluation: percentage errors of fx, fy, cx, cy, per frame pair and per sequence,
and how well per-frame focal lengths follow a zoom."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

INTRINSICS_COLUMNS = ("fx", "fy", "cx", "cy")


def intrinsics_parameters(K: Tensor | np.ndarray, name: str = "K") -> Tensor | np.ndarray:
    """(fx, fy, cx, cy) of pinhole intrinsics: (..., 3, 3) -> (..., 4), in ``INTRINSICS_COLUMNS``
    order; the one place that reads them out of K.

    Args:
        K: a tensor or a NumPy array (the result is of the same kind).
        name: the argument named in the error for another shape.
    """
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must be (..., 3, 3), got {tuple(K.shape)}")
    entries = [K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]]
    return torch.stack(entries, -1) if isinstance(K, Tensor) else np.stack(entries, -1)


def intrinsics_dict(K: Tensor | np.ndarray) -> dict[str, float]:
    """``{"fx": ..., "fy": ..., "cx": ..., "cy": ...}`` of one (3, 3) K, for JSON summaries."""
    return dict(zip(INTRINSICS_COLUMNS, intrinsics_parameters(K).tolist()))


def _percentage_errors(pred: Tensor, gt: Tensor, rescale_focal: bool) -> Tensor:
    if rescale_focal:
        pred = pred * (gt[..., :2] / pred[..., :2]).mean(-1, keepdim=True)
    return 100.0 * (pred - gt).abs() / gt


def intrinsics_error(
    K_pred: Tensor, K_gt: Tensor, rescale_focal: bool = False
) -> dict[str, Tensor]:
    """Percentage absolute errors ``100 * |p - g| / g`` of fx, fy, cx, cy.

    Args:
        K_pred: (..., 3, 3) predicted intrinsics in pixels.
        K_gt: (..., 3, 3) ground-truth intrinsics at the same resolution.
        rescale_focal: first multiply all four predicted parameters by
            ``mean(gt_fx / pred_fx, gt_fy / pred_fy)`` (per matrix). This reproduces the
            EndoSfM3D reference code; it is not a standard protocol (it removes most of the
            focal error and changes the principal point error too).

    Returns:
        Tensors of shape (...) keyed by :data:`INTRINSICS_COLUMNS`, in K_pred's dtype.
    """
    pred = intrinsics_parameters(K_pred, "K_pred")
    gt = intrinsics_parameters(K_gt, "K_gt").to(pred)
    errors = _percentage_errors(pred, gt, rescale_focal)
    return {name: errors[..., i] for i, name in enumerate(INTRINSICS_COLUMNS)}


FOCAL_COLUMNS = INTRINSICS_COLUMNS[:2]


def focal_tracking(K_pred: Tensor, K_true: Tensor) -> dict[str, float]:
    """How well per-frame predicted focal lengths follow the true ones (a zooming video).

    Args:
        K_pred: (N, 3, 3) predicted intrinsics, one per frame.
        K_true: (N, 3, 3) true intrinsics of the same frames, same resolution.

    Returns:
        ``{f}_corr``: Pearson correlation over the N frames (NaN when either series is
        constant) and ``{f}_err``: the mean over frames of ``100 |pred - true| / true``, for f
        in fx, fy.
    """
    if K_pred.ndim != 3 or K_pred.shape != K_true.shape or len(K_pred) < 2:
        raise ValueError(
            f"K_pred {tuple(K_pred.shape)} and K_true {tuple(K_true.shape)} must both be "
            "(N, 3, 3), N >= 2"
        )
    errors = intrinsics_error(K_pred.double(), K_true.double())
    preds, trues = intrinsics_parameters(K_pred.double()), intrinsics_parameters(K_true.double())
    out = {}
    for i, name in enumerate(FOCAL_COLUMNS):
        pred, true = preds[:, i] - preds[:, i].mean(), trues[:, i] - trues[:, i].mean()
        denominator = float(pred.norm() * true.norm())
        out[f"{name}_corr"] = (
            math.nan if denominator == 0 else float((pred * true).sum()) / denominator
        )
        out[f"{name}_err"] = float(errors[name].mean())
    return out


class IntrinsicsMetrics(Metric):
    """Intrinsics errors per sequence and over a split.

    Each prediction comes from one frame pair. Per sequence the estimate is the per-parameter
    median of the predictions over its frame pairs; its percentage error against the
    sequence's ground truth (which must be constant within the sequence) is the
    "estimate" error. The "per-frame" error is the mean of the errors of the individual
    predictions.

    ``compute()`` returns, keyed ``fx, fy, cx, cy``, the estimate errors averaged over
    sequences weighted by their number of frame pairs; ``{name}_per_frame``, the per-frame
    errors averaged over all frame pairs; ``num_sequences`` and ``num_frames``.
    :meth:`compute_per_sequence` gives the details, spread included.

    States are ``cat`` lists, so DDP sync works (padding repeats of a DistributedSampler
    count twice).

    Args:
        rescale_focal: apply the reference code's focal rescaling (see
            :func:`intrinsics_error`) to every prediction and estimate.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, rescale_focal: bool = False, **kwargs) -> None:
        super().__init__(**kwargs)
        self.rescale_focal = rescale_focal
        self.add_state("pred_params", [], "cat")
        self.add_state("gt_params", [], "cat")
        self.add_state("sequence_ids", [], "cat")

    def update(self, K_pred: Tensor, K_gt: Tensor, sequence_ids: Tensor) -> None:
        """Add predictions.

        Args:
            K_pred: (B, 3, 3) predicted intrinsics.
            K_gt: (B, 3, 3) ground-truth intrinsics at the same resolution.
            sequence_ids: (B,) int sequence of each prediction.
        """
        if K_pred.ndim != 3 or K_pred.shape != K_gt.shape:
            raise ValueError(
                f"K_pred {tuple(K_pred.shape)} and K_gt {tuple(K_gt.shape)} must both be (B, 3, 3)"
            )
        if sequence_ids.shape != (K_pred.shape[0],) or sequence_ids.is_floating_point():
            raise ValueError(
                f"sequence_ids must be ({K_pred.shape[0]},) ints, got {tuple(sequence_ids.shape)} "
                f"{sequence_ids.dtype}"
            )
        self.pred_params.append(intrinsics_parameters(K_pred, "K_pred").double())
        self.gt_params.append(intrinsics_parameters(K_gt, "K_gt").double())
        self.sequence_ids.append(sequence_ids.long())

    def compute_per_sequence(self) -> dict[int, dict[str, Tensor]]:
        """Per sequence id: ``{name}`` estimate error, ``{name}_per_frame`` mean per-frame
        error, ``{name}_estimate`` the median prediction, ``{name}_std`` the population std of
        the predictions (the spread), and ``num_frames``."""
        if not self.pred_params:
            raise RuntimeError("IntrinsicsMetrics.compute called before any update")
        pred = dim_zero_cat(self.pred_params)
        gt = dim_zero_cat(self.gt_params)
        ids = dim_zero_cat(self.sequence_ids)
        results = {}
        for sequence in ids.unique().tolist():
            in_sequence = ids == sequence
            p, g = pred[in_sequence], gt[in_sequence]
            if not torch.allclose(g, g[:1].expand_as(g)):
                raise ValueError(f"sequence {sequence}: ground-truth intrinsics vary across frames")
            estimate = torch.quantile(p, 0.5, dim=0)
            estimate_error = _percentage_errors(estimate, g[0], self.rescale_focal)
            frame_error = _percentage_errors(p, g, self.rescale_focal).mean(0)
            spread = p.std(0, correction=0)
            row = {"num_frames": in_sequence.sum()}
            for i, name in enumerate(INTRINSICS_COLUMNS):
                row[name] = estimate_error[i]
                row[f"{name}_per_frame"] = frame_error[i]
                row[f"{name}_estimate"] = estimate[i]
                row[f"{name}_std"] = spread[i]
            results[sequence] = row
        return results

    def compute(self) -> dict[str, Tensor]:
        per_sequence = self.compute_per_sequence().values()
        weights = torch.stack([row["num_frames"] for row in per_sequence]).double()
        out = {}
        for name in INTRINSICS_COLUMNS:
            for key in (name, f"{name}_per_frame"):
                values = torch.stack([row[key] for row in per_sequence])
                out[key] = (weights * values).sum() / weights.sum()
        out["num_sequences"] = torch.tensor(len(weights))
        out["num_frames"] = weights.sum().long()
        return out
