"""Pictures of training and validation, for TensorBoard, W&B and plain PNG files.

:class:`ImageLogger` draws, every ``every_n_steps`` optimiser steps, one row per sample of
the last training batch (what ``SfMLitModule.training_step`` returns):

    target | disparity | warped source | appearance residual (with a flow model) | mask | photometric error

and, at every validation, the first batch's

    target | predicted depth (median-scaled to the GT) | GT depth | AbsRel error map

with a plot of every snippet's camera centres, GT and predicted, placed in the world by the
GT pose of the snippet's target frame. Each picture goes to every TensorBoard
(``add_image``) and W&B (``log_image``) logger of the trainer and to
``images/{step,val_step,val_trajectory_step}_XXXXXX.png`` in the run folder.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import matplotlib
import matplotlib.image
import numpy as np
import torch
import torch.nn.functional as F
from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger
from torch import Tensor

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.geometry import invert_pose, relative_pose
from endosfm3d.losses import photometric_error
from endosfm3d.models.flow import AppearanceFlowOutput

DISPARITY_CMAP = "magma"
DEPTH_CMAP = "viridis"
ERROR_CMAP = "inferno"
# AbsRel values above this saturate the error map
MAX_SHOWN_ABS_REL = 0.5


def colorize(
    values: Tensor,
    cmap: str,
    vmin: float | None = None,
    vmax: float | None = None,
    valid: Tensor | None = None,
) -> np.ndarray:
    """A colour-mapped scalar map.

    Args:
        values: (H, W) values.
        cmap: a matplotlib colormap name.
        vmin, vmax: range mapped onto the colormap (default: 5th and 95th percentile of the
            valid values, as Monodepth2 shows disparities).
        valid: (H, W) bool, pixels drawn black where False.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    values = values.detach().float().cpu()
    valid = (
        torch.ones_like(values, dtype=torch.bool) if valid is None else valid.detach().cpu().bool()
    )
    shown = values[valid]
    if vmin is None:
        vmin = float(torch.quantile(shown, 0.05)) if shown.numel() else 0.0
    if vmax is None:
        vmax = float(torch.quantile(shown, 0.95)) if shown.numel() else 1.0
    scaled = ((values - vmin) / max(vmax - vmin, 1e-12)).clamp(0, 1).numpy()
    rgb = matplotlib.colormaps[cmap](scaled)[..., :3]
    rgb[~valid.numpy()] = 0.0
    return np.round(rgb * 255).astype(np.uint8)


def to_uint8(image: Tensor) -> np.ndarray:
    """(3, H, W) image in [0, 1] -> (H, W, 3) uint8."""
    return (image.detach().float().cpu().clamp(0, 1).permute(1, 2, 0) * 255).round().byte().numpy()


def _grid(rows: list[list[np.ndarray]]) -> np.ndarray:
    return np.concatenate([np.concatenate(row, axis=1) for row in rows], axis=0)


def training_panel(
    batch: Batch,
    output: SfMOutput,
    flow: dict[int, AppearanceFlowOutput] | None,
    frame_ids: tuple[int, ...],
    ssim_alpha: float = 0.85,
    max_samples: int = 2,
) -> np.ndarray:
    """One row per sample: target, disparity, the first source warped into the target, the
    appearance residual (``|transform|`` averaged over colour, with a flow model), the mask
    the loss uses (occlusion mask V with a flow model, else the warp's in-image mask) and the
    per-pixel photometric error against the loss's reference (the refined target with a flow
    model), all at scale 0.

    Returns:
        (n * H, C * W, 3) uint8, n = min(B, max_samples), C = 6 with a flow model, else 5.
    """
    offset = frame_ids[1]
    warped = output.warped[(offset, 0)].detach()
    size = batch.frames.shape[-2:]
    disparity = F.interpolate(
        output.disparities[0].detach().float(), size=size, mode="bilinear", align_corners=False
    )
    if flow is not None:
        reference = flow[offset].refined[0].detach()
        mask = flow[offset].visibility
        residual = flow[offset].transforms[0].detach().abs().mean(1)
    else:
        reference = batch.frames[:, 0]
        mask = output.extras[("valid", offset, 0)]
    error = photometric_error(warped.float(), reference.float(), ssim_alpha)
    rows = []
    for b in range(min(batch.frames.shape[0], max_samples)):
        row = [
            to_uint8(batch.frames[b, 0]),
            colorize(disparity[b, 0], DISPARITY_CMAP),
            to_uint8(warped[b]),
        ]
        if flow is not None:
            row.append(colorize(residual[b], ERROR_CMAP, 0.0))
        row += [
            colorize(mask[b, 0].float(), "gray", 0.0, 1.0),
            colorize(error[b, 0], ERROR_CMAP, 0.0),
        ]
        rows.append(row)
    return _grid(rows)


def validation_panel(batch: Batch, output: SfMOutput, max_samples: int = 2) -> np.ndarray:
    """One row per sample: target, predicted depth median-scaled to the GT, GT depth (both
    over the GT's 5-95th percentile range, invalid GT black) and ``|pred - gt| / gt`` on
    [0, 0.5]; without GT depth only target and predicted depth.

    Returns:
        (n * H, C * W, 3) uint8 at the network's resolution, C = 4 with GT depth, else 2.
    """
    depth = output.depths[0].detach().float()
    size = depth.shape[-2:]
    gt = None
    if batch.depth_gt is not None:
        gt = F.interpolate(batch.depth_gt.float(), size=size, mode="nearest")
    rows = []
    for b in range(min(depth.shape[0], max_samples)):
        row = [to_uint8(batch.frames[b, 0])]
        if gt is None:
            rows.append([*row, colorize(depth[b, 0], DEPTH_CMAP)])
            continue
        valid = gt[b, 0] > 0
        if not valid.any():
            rows.append(
                [
                    *row,
                    colorize(depth[b, 0], DEPTH_CMAP),
                    colorize(gt[b, 0], DEPTH_CMAP, valid=valid),
                    colorize(gt[b, 0], ERROR_CMAP, valid=valid),
                ]
            )
            continue
        scaled = depth[b, 0] * gt[b, 0][valid].median() / depth[b, 0][valid].median()
        lo, hi = (float(q) for q in torch.quantile(gt[b, 0][valid], torch.tensor([0.05, 0.95])))
        abs_rel = (scaled - gt[b, 0]).abs() / gt[b, 0].clamp_min(1e-6)
        rows.append(
            [
                *row,
                colorize(scaled, DEPTH_CMAP, lo, hi),
                colorize(gt[b, 0], DEPTH_CMAP, lo, hi, valid),
                colorize(abs_rel, ERROR_CMAP, 0.0, MAX_SHOWN_ABS_REL, valid),
            ]
        )
    return _grid(rows)


def snippet_centres(pose_gt: Tensor, pred_in_target: Tensor) -> tuple[Tensor, Tensor]:
    """Camera centres of each snippet in the world, GT and predicted.

    The prediction is scaled onto the GT by least squares (``s = sum(gt * pred) /
    sum(pred**2)`` over the centres in the target camera, where both start at the origin)
    and placed in the world with the GT pose of the target frame.

    Args:
        pose_gt: (B, F, 4, 4) GT camera-to-world poses, target frame first.
        pred_in_target: (B, F, 4, 4) predicted pose of every frame in the target camera.

    Returns:
        (B, F, 3) GT and (B, F, 3) predicted centres.
    """
    pose_gt = pose_gt.double()
    gt_in_target = relative_pose(pose_gt[:, :1], pose_gt)[..., :3, 3]
    pred = pred_in_target.double()[..., :3, 3]
    norm = (pred**2).sum((1, 2), keepdim=True)
    scale = torch.where(
        norm > 0, (gt_in_target * pred).sum((1, 2), keepdim=True) / norm.clamp_min(1e-30), 0.0
    )
    target_to_world = pose_gt[:, :1]
    return _apply(target_to_world, gt_in_target), _apply(target_to_world, scale * pred)


def _apply(T: Tensor, points: Tensor) -> Tensor:
    """(B, 1, 4, 4) transforms applied to (B, F, 3) points."""
    return (T[..., :3, :3] @ points.unsqueeze(-1)).squeeze(-1) + T[..., :3, 3]


def poses_in_target(output: SfMOutput, frame_ids: tuple[int, ...]) -> Tensor:
    """(B, F, 4, 4) predicted pose of every frame in the target camera (identity for the target)."""
    poses = []
    for offset in frame_ids:
        if offset == 0:
            reference = next(iter(output.poses.values()))
            poses.append(
                torch.eye(4, dtype=reference.dtype, device=reference.device).expand_as(reference)
            )
        else:
            # output.poses maps target points into the source camera (what the warp needs)
            poses.append(invert_pose(output.poses[offset].detach()))
    return torch.stack(poses, 1)


def trajectory_figure(gt: Tensor, pred: Tensor) -> np.ndarray:
    """Top (x-z) and front (x-y) views of snippets' camera centres, GT solid, predicted dashed.

    Args:
        gt, pred: (N, F, 3) centres from :func:`snippet_centres`.

    Returns:
        (H, W, 3) uint8 rendering.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(8, 4), layout="constrained")
    canvas = FigureCanvasAgg(figure)
    for k, (axis, name) in enumerate(((2, "z"), (1, "y"))):
        ax = figure.add_subplot(1, 2, k + 1)
        for n in range(gt.shape[0]):
            colour = matplotlib.colormaps["tab10"](n % 10)
            ax.plot(gt[n, :, 0], gt[n, :, axis], "-o", color="black", markersize=2, linewidth=1)
            ax.plot(pred[n, :, 0], pred[n, :, axis], "--x", color=colour, markersize=3, linewidth=1)
        ax.set_xlabel("x")
        ax.set_ylabel(name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"camera centres x-{name}: GT solid, predicted dashed", fontsize=8)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


class ImageLogger(L.Callback):
    """Training and validation pictures (see the module docstring).

    Args:
        every_n_steps: optimiser steps between training panels (the first step is drawn).
        max_samples: rows of a panel.
        max_snippets: snippets in the trajectory plot.
        dirpath: folder of the PNG files (default ``<trainer.default_root_dir>/images``).
        log_validation: also draw the validation panel and trajectory plot.
    """

    def __init__(
        self,
        every_n_steps: int = 500,
        max_samples: int = 2,
        max_snippets: int = 32,
        dirpath: str | None = None,
        log_validation: bool = True,
    ):
        if every_n_steps < 1:
            raise ValueError(f"every_n_steps must be >= 1, got {every_n_steps}")
        self.every_n_steps = every_n_steps
        self.max_samples = max_samples
        self.max_snippets = max_snippets
        self.dirpath = dirpath
        self.log_validation = log_validation
        self._last_step: int | None = None
        self._snippets: list[tuple[Tensor, Tensor]] = []

    def _publish(self, trainer: L.Trainer, tag: str, image: np.ndarray, filename: str) -> None:
        step = trainer.global_step
        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                logger.experiment.add_image(tag, image, step, dataformats="HWC")
            elif isinstance(logger, WandbLogger):
                logger.log_image(key=tag, images=[image], step=step)
        folder = Path(self.dirpath or Path(trainer.default_root_dir) / "images")
        folder.mkdir(parents=True, exist_ok=True)
        matplotlib.image.imsave(folder / f"{filename}_{step:06d}.png", image)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        step = trainer.global_step
        if not trainer.is_global_zero or (
            self._last_step is not None and step - self._last_step < self.every_n_steps
        ):
            return
        if not isinstance(outputs, dict) or "batch" not in outputs:
            return
        self._last_step = step
        panel = training_panel(
            outputs["batch"],
            outputs["output"],
            outputs["flow"],
            tuple(pl_module.frame_ids),
            pl_module.objective.ssim_alpha,
            self.max_samples,
        )
        self._publish(trainer, "train/images", panel, "step")

    def on_validation_epoch_start(self, trainer, pl_module):
        self._snippets = []

    def on_validation_batch_end(
        self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0
    ):
        if not (self.log_validation and trainer.is_global_zero and not trainer.sanity_checking):
            return
        if not isinstance(outputs, dict) or "batch" not in outputs:
            return
        b, out = outputs["batch"], outputs["output"]
        if batch_idx == 0:
            self._publish(
                trainer, "val/depth", validation_panel(b, out, self.max_samples), "val_step"
            )
        taken = sum(len(gt) for gt, _ in self._snippets)
        if b.pose_gt is None or not out.poses or taken >= self.max_snippets:
            return
        pred = poses_in_target(out, tuple(pl_module.frame_ids))
        self._snippets.append(
            tuple(x[: self.max_snippets - taken].cpu() for x in snippet_centres(b.pose_gt, pred))
        )

    def on_validation_epoch_end(self, trainer, pl_module):
        if not self._snippets:
            return
        gt = torch.cat([g for g, _ in self._snippets])
        pred = torch.cat([p for _, p in self._snippets])
        order = torch.tensor(pl_module.frame_ids).argsort()
        self._publish(
            trainer,
            "val/trajectory",
            trajectory_figure(gt[:, order], pred[:, order]),
            "val_trajectory_step",
        )
        self._snippets = []
