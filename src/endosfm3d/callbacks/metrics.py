"""Callbacks that score validation / test batches with the metrics of :mod:`endosfm3d.metrics`.

Each reads what ``SfMLitModule.validation_step`` returns (``{"batch", "output"}``) and logs
``{stage}/<metric>`` once per epoch, so checkpoint selection and the paper tables use the
same numbers. Batches without the ground truth a callback needs are skipped and counted.
"""

from __future__ import annotations

import logging

import lightning as L
import torch
import torch.nn.functional as F

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.geometry import disp_to_depth, invert_pose, relative_pose
from endosfm3d.metrics import (
    DEPTH_COLUMNS,
    GT_MAX_DEPTH,
    GT_MIN_DEPTH,
    INTRINSICS_COLUMNS,
    DepthMetrics,
    IntrinsicsMetrics,
    rotation_angles,
    snippet_ate,
)

log = logging.getLogger(__name__)


class _StageMetricCallback(L.Callback):
    """Resets per epoch, feeds batches of validation and test, logs at epoch end."""

    def reset(self, device: torch.device) -> None:
        raise NotImplementedError

    def update(self, batch: Batch, output: SfMOutput, pl_module) -> bool:
        """Add one batch; False if it lacks the ground truth needed."""
        raise NotImplementedError

    def results(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def _start(self, pl_module) -> None:
        self.reset(pl_module.device)
        self.batches = 0
        self.skipped = 0

    def _batch(self, outputs, pl_module) -> None:
        if not isinstance(outputs, dict) or "batch" not in outputs:
            return
        self.batches += 1
        if not self.update(outputs["batch"], outputs["output"], pl_module):
            self.skipped += 1

    def _end(self, pl_module, stage: str) -> None:
        if self.batches == self.skipped:
            return
        if self.skipped:
            log.info(
                "%s: %d of %d %s batches lacked ground truth",
                type(self).__name__,
                self.skipped,
                self.batches,
                stage,
            )
        values = {f"{stage}/{k}": v.float() for k, v in self.results().items()}
        pl_module.log_dict(values, sync_dist=True)

    def on_validation_epoch_start(self, trainer, pl_module):
        self._start(pl_module)

    def on_validation_batch_end(
        self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0
    ):
        self._batch(outputs, pl_module)

    def on_validation_epoch_end(self, trainer, pl_module):
        self._end(pl_module, "val")

    def on_test_epoch_start(self, trainer, pl_module):
        self._start(pl_module)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
        self._batch(outputs, pl_module)

    def on_test_epoch_end(self, trainer, pl_module):
        self._end(pl_module, "test")


# fraction of predicted pixels at the network's depth limits above which validation warns
DEPTH_AT_LIMIT_WARNING = 0.25
# a pixel is "at the limit" within this factor of model.min_depth or model.max_depth (a
# sigmoid output above about 0.91 at the near limit)
DEPTH_LIMIT_FACTOR = 1.1


class DepthMetricsCallback(_StageMetricCallback):
    """AbsRel, SqRel, RMSE, RMSElog, a1-a3 of the full-resolution depth, per-image aligned.

    Logged as ``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``a1``, ``a2``, ``a3``
    (:data:`~endosfm3d.metrics.DEPTH_COLUMNS`), with ``scale_median``, ``skipped`` and
    ``depth_at_limit``: the fraction of predicted pixels within 10 % of the network's depth
    range (``model.min_depth``, ``model.max_depth``), where its sigmoid saturates (read from
    the disparities, so also with ``model.normalize_depth``). Monocular
    depth has no scale, and the scale can drift into a limit during training: measured on the
    quick-start data, the predicted median depth fell from 0.2 to about 0.11 with
    ``model.min_depth=0.1``, the abdomen's pixels all sat at 0.100-0.106 and validation AbsRel
    rose after step 200. Above ``DEPTH_AT_LIMIT_WARNING`` of the pixels the callback warns.

    Args:
        alignment: "median" (community protocol), "mean_inverse", "lstsq_scale_shift", "none".
        min_depth, max_depth: valid GT range and clamp of the aligned prediction (the data
            config's ``data.min_depth``, ``data.max_depth``).
        crop: optional (top, left, bottom, right) evaluation box.
    """

    def __init__(
        self,
        alignment: str = "median",
        min_depth: float = GT_MIN_DEPTH,
        max_depth: float = GT_MAX_DEPTH,
        crop=None,
    ):
        self.kwargs = dict(alignment=alignment, min_depth=min_depth, max_depth=max_depth, crop=crop)

    def reset(self, device):
        self.metric = DepthMetrics(**self.kwargs).to(device)
        self.pixels_at_limit = torch.zeros((), device=device)
        self.pixels = torch.zeros((), device=device)

    def update(self, batch, output, pl_module):
        pred = output.depths[0]
        limits = getattr(pl_module, "min_depth", None), getattr(pl_module, "max_depth", None)
        if None not in limits:
            # the network's own depth, before model.normalize_depth divides out its scale
            raw = disp_to_depth(output.disparities[0], *limits)[1] if output.disparities else pred
            at_limit = (raw <= limits[0] * DEPTH_LIMIT_FACTOR) | (
                raw >= limits[1] / DEPTH_LIMIT_FACTOR
            )
            self.pixels_at_limit += at_limit.sum()
            self.pixels += raw.numel()
        if batch.depth_gt is None:
            return False
        if pred.shape[-2:] != batch.depth_gt.shape[-2:]:
            # the protocol resizes disparity, not depth, to the GT resolution
            disp = F.interpolate(
                1.0 / pred, size=batch.depth_gt.shape[-2:], mode="bilinear", align_corners=False
            )
            pred = 1.0 / disp
        self.metric.update(pred.detach(), batch.depth_gt)
        return True

    def results(self):
        values = self.metric.compute()
        results = {k: values[k] for k in (*DEPTH_COLUMNS, "scale_median", "skipped")}
        if self.pixels > 0:
            results["depth_at_limit"] = self.pixels_at_limit / self.pixels
        return results

    def _end(self, pl_module, stage: str) -> None:
        super()._end(pl_module, stage)
        fraction = float(self.pixels_at_limit / self.pixels) if self.pixels > 0 else 0.0
        if fraction > DEPTH_AT_LIMIT_WARNING:
            if getattr(pl_module, "normalize_depth", False):
                # the loss does not see the scale, so the depth's own range has spread to
                # the limits, or the scale wandered there unopposed
                cause = (
                    "with model.normalize_depth the loss does not push the scale, so the "
                    "depth's range has grown into the limits or its scale has wandered there"
                )
            else:
                cause = (
                    "the scale of the monocular depth has drifted into a limit. Widen the range "
                    f"(e.g. model.min_depth={pl_module.min_depth / 10:g}) or set "
                    "model.normalize_depth=true"
                )
            log.warning(
                "%s: %.0f %% of the predicted depth sits at the network's depth limits "
                "(model.min_depth=%g, model.max_depth=%g), where its sigmoid saturates and "
                "passes almost no gradient: %s.",
                stage,
                100 * fraction,
                pl_module.min_depth,
                pl_module.max_depth,
                cause,
            )


class IntrinsicsMetricsCallback(_StageMetricCallback):
    """Per-frame percentage error of the predicted fx, fy, cx, cy against the dataset's K.

    Only runs when the model predicts intrinsics; logged as ``fx_err``, ``fy_err``,
    ``cx_err``, ``cy_err`` (%).
    """

    def reset(self, device):
        self.metric = IntrinsicsMetrics().to(device)
        self.offset = 0

    def update(self, batch, output, pl_module):
        if getattr(pl_module, "intrinsics", "fixed") != "predicted" or output.K_pred is None:
            return False
        n = output.K_pred.shape[0]
        # each frame is its own "sequence": a per-frame error, valid for zooming video too
        ids = torch.arange(self.offset, self.offset + n, device=output.K_pred.device)
        self.offset += n
        self.metric.update(output.K_pred.detach(), batch.K[:, 0], ids)
        return True

    def results(self):
        values = self.metric.compute()
        return {f"{k}_err": values[k] for k in INTRINSICS_COLUMNS}


class SnippetPoseCallback(_StageMetricCallback):
    """Snippet ATE and rotation error of each sample's own frames (a snippet of len(frame_ids)).

    The camera centres of frames (-1, 0, +1) in the target frame, predicted and GT, are
    aligned and scored with :func:`endosfm3d.metrics.snippet_ate`, the 5-frame protocol's
    formula on the sample's 3-frame snippet. Logged as ``snippet_ate`` and ``snippet_ate_std``
    (mean and population std over the snippets) and ``rotation_error`` (radians: the mean
    angle of the residual rotation of each target-to-source relative pose, as ``eval``'s
    ``rotation_error`` of consecutive frames). The full 5-frame protocol runs in
    ``endosfm3d.eval``.
    """

    def reset(self, device):
        self.ates: list[float] = []
        self.rot: list[float] = []

    def update(self, batch, output, pl_module):
        if batch.pose_gt is None or not output.poses:
            return False
        frame_ids = list(pl_module.frame_ids)
        order = sorted(range(len(frame_ids)), key=lambda i: frame_ids[i])
        for b in range(batch.pose_gt.shape[0]):
            # each frame's pose in the target camera, GT and predicted
            gt_in_target, pred_in_target = [], []
            for i in order:
                offset = frame_ids[i]
                if offset == 0:
                    gt_in_target.append(torch.eye(4, dtype=torch.float64))
                    pred_in_target.append(torch.eye(4, dtype=torch.float64))
                    continue
                gt = relative_pose(batch.pose_gt[b, 0], batch.pose_gt[b, i]).double().cpu()
                pred = invert_pose(output.poses[offset][b]).detach().double().cpu()
                gt_in_target.append(gt)
                pred_in_target.append(pred)
                self.rot.append(rotation_angles(gt[None], pred[None]).item())
            # positions relative to the snippet's first frame, as the 5-frame protocol has them
            gt_xyz = relative_pose(gt_in_target[0], torch.stack(gt_in_target))[:, :3, 3]
            pred_xyz = relative_pose(pred_in_target[0], torch.stack(pred_in_target))[:, :3, 3]
            self.ates.append(snippet_ate(gt_xyz, pred_xyz).item())
        return True

    def results(self):
        ates = torch.tensor(self.ates, dtype=torch.float64)
        return {
            "snippet_ate": ates.mean(),
            "snippet_ate_std": ates.std(correction=0),
            "rotation_error": torch.tensor(self.rot, dtype=torch.float64).mean(),
        }
