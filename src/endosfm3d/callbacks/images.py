"""Pictures of training and validation, for TensorBoard, W&B and plain PNG files.

:class:`ImageLogger` draws, every ``every_n_steps`` optimiser steps, one row per sample of
the last training batch (what ``SfMLitModule.training_step`` returns):

    target | disparity | warped source | appearance flow (with a flow model) | occlusion mask
    | photometric error

and, at every validation, the first batch's

    target | predicted depth (median-scaled to the GT) | GT depth | AbsRel error map

with a plot of every snippet's camera centres, GT and predicted, placed in the world by the
GT pose of the snippet's target frame. Every panel has a title and every scalar map a colour
bar with its units (:func:`panel_figure`). Each picture goes to every TensorBoard
(``add_image``) and W&B (``log_image``) logger of the trainer and to
``images/{step,val_step,val_trajectory_step}_XXXXXX.png`` in the run folder; the plotted
camera centres also to ``images/val_trajectory_step_XXXXXX.json``
(:data:`TRAJECTORY_FORMAT`), which ``python -m endosfm3d.view RUN_FOLDER`` shows in 3D.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import matplotlib
import matplotlib.image
import numpy as np
import torch
import torch.nn.functional as F
from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from torch import Tensor

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.geometry import invert_pose, relative_pose
from endosfm3d.losses import photometric_error
from endosfm3d.models.flow import AppearanceFlowOutput

DISPARITY_CMAP = "magma"
DEPTH_CMAP = "viridis"
ERROR_CMAP = "inferno"
MASK_CMAP = "gray"
# AbsRel values above this saturate the error map
MAX_SHOWN_ABS_REL = 0.5
# how the predicted snippet centres are placed on the GT (trajectory plot and its JSON)
TRAJECTORY_ALIGNMENT = (
    "per-snippet least-squares scale of the predicted centres onto the GT in the target "
    "camera, then placed in the world by the GT pose of the target frame"
)
# ``images/val_trajectory_step_XXXXXX.json``: {"format", "step", "frame_ids" (in time
# order), "units", "alignment", "gt" and "pred": (snippets, frames, 3) world camera centres}
TRAJECTORY_FORMAT = "endosfm3d.val_trajectory.v1"


@dataclass
class ColourScale:
    """What a colour-mapped tile's colours mean: ``cmap`` maps ``[vmin, vmax]``, in ``label``."""

    cmap: str
    vmin: float
    vmax: float
    label: str


@dataclass
class Tile:
    """One picture of a panel: (H, W, 3) uint8 RGB, its title and, for scalar maps, its scale."""

    image: np.ndarray
    title: str
    scale: ColourScale | None = None


def value_range(values: Tensor, valid: Tensor | None = None) -> tuple[float, float]:
    """5th and 95th percentile of the valid values (how Monodepth2 shows disparities)."""
    values = values.detach().float().cpu()
    shown = values if valid is None else values[valid.detach().cpu().bool()]
    if not shown.numel():
        return 0.0, 1.0
    low, high = torch.quantile(shown.flatten(), torch.tensor([0.05, 0.95])).tolist()
    return low, high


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
        vmin, vmax: range mapped onto the colormap (default: :func:`value_range`).
        valid: (H, W) bool, pixels drawn black where False.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    values = values.detach().float().cpu()
    valid = (
        torch.ones_like(values, dtype=torch.bool) if valid is None else valid.detach().cpu().bool()
    )
    low, high = value_range(values, valid)
    vmin = low if vmin is None else vmin
    vmax = high if vmax is None else vmax
    scaled = ((values - vmin) / max(vmax - vmin, 1e-12)).clamp(0, 1).numpy()
    rgb = matplotlib.colormaps[cmap](scaled)[..., :3]
    rgb[~valid.numpy()] = 0.0
    return np.round(rgb * 255).astype(np.uint8)


def scalar_tile(
    values: Tensor,
    title: str,
    cmap: str,
    label: str,
    vmin: float | None = None,
    vmax: float | None = None,
    valid: Tensor | None = None,
) -> Tile:
    """A :class:`Tile` of :func:`colorize` with the range it used (default percentiles; a
    range that the percentiles leave empty extends to the largest value)."""
    low, high = value_range(values, valid)
    vmin = low if vmin is None else vmin
    vmax = high if vmax is None else vmax
    if vmax <= vmin:
        vmax = max(float(values.detach().float().max()), vmin + 1e-6)
    return Tile(
        colorize(values, cmap, vmin, vmax, valid), title, ColourScale(cmap, vmin, vmax, label)
    )


def to_uint8(image: Tensor) -> np.ndarray:
    """(3, H, W) image in [0, 1] -> (H, W, 3) uint8."""
    return (image.detach().float().cpu().clamp(0, 1).permute(1, 2, 0) * 255).round().byte().numpy()


def panel_figure(rows: list[list[Tile]], title: str = "") -> Figure:
    """The tiles on a grid, each with its title and, for scalar maps, a colour bar below.

    Tiles keep their pixels (drawn without interpolation); ``title`` goes on top.
    """
    columns = max(len(row) for row in rows)
    height, width = rows[0][0].image.shape[:2]
    tile_width = 2.0
    tile_height = tile_width * height / width + 0.75
    figure = Figure(
        figsize=(tile_width * columns, tile_height * len(rows) + (0.3 if title else 0)),
        dpi=100,
        layout="constrained",
    )
    FigureCanvasAgg(figure)
    for r, row in enumerate(rows):
        for c, tile in enumerate(row):
            axes = figure.add_subplot(len(rows), columns, r * columns + c + 1)
            axes.imshow(tile.image, interpolation="nearest")
            axes.set_title(tile.title, fontsize=7)
            axes.set_xticks([])
            axes.set_yticks([])
            if c == 0 and len(rows) > 1:
                axes.set_ylabel(f"sample {r}", fontsize=7)
            if tile.scale is not None:
                scale = tile.scale
                mappable = ScalarMappable(Normalize(scale.vmin, scale.vmax), scale.cmap)
                bar = figure.colorbar(
                    mappable, ax=axes, orientation="horizontal", fraction=0.06, pad=0.03
                )
                bar.set_label(scale.label, fontsize=6)
                bar.ax.tick_params(labelsize=5)
    if title:
        figure.suptitle(title, fontsize=8)
    return figure


def render(figure: Figure) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a figure drawn on its Agg canvas."""
    figure.canvas.draw()
    return np.asarray(figure.canvas.buffer_rgba())[..., :3].copy()


def training_panel(
    batch: Batch,
    output: SfMOutput,
    flow: dict[int, AppearanceFlowOutput] | None,
    frame_ids: tuple[int, ...],
    ssim_alpha: float = 0.85,
    max_samples: int = 2,
) -> list[list[Tile]]:
    """One row per sample: target, disparity, the first source warped into the target, the
    appearance flow (``|transform|`` averaged over colour, with a flow model), the mask the
    loss uses (occlusion mask V with a flow model, else the warp's in-image mask) and the
    per-pixel photometric error against the loss's reference (the refined target with a flow
    model), all at scale 0.

    Returns:
        n = min(B, max_samples) rows of C tiles of (H, W, 3), C = 6 with a flow model, else 5.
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
        mask_title, mask_label = "occlusion mask", "visibility V (0 occluded, 1 visible)"
    else:
        reference = batch.frames[:, 0]
        mask = output.extras[("valid", offset, 0)]
        mask_title, mask_label = "valid mask", "warp inside the source (0 / 1)"
    error = photometric_error(warped.float(), reference.float(), ssim_alpha)
    source = f"frame {offset:+d}"
    rows = []
    for b in range(min(batch.frames.shape[0], max_samples)):
        row = [
            Tile(to_uint8(batch.frames[b, 0]), "target"),
            scalar_tile(
                disparity[b, 0], "disparity", DISPARITY_CMAP, "sigmoid disparity (unitless)"
            ),
            Tile(to_uint8(warped[b]), f"warped source ({source})"),
        ]
        if flow is not None:
            row.append(
                scalar_tile(
                    residual[b],
                    f"appearance flow ({source})",
                    ERROR_CMAP,
                    "|brightness change| (intensity 0-1)",
                    vmin=0.0,
                )
            )
        row += [
            scalar_tile(mask[b, 0].float(), mask_title, MASK_CMAP, mask_label, 0.0, 1.0),
            scalar_tile(
                error[b, 0],
                "photometric error",
                ERROR_CMAP,
                f"SSIM/L1 error, alpha {ssim_alpha:g} (intensity 0-1)",
                vmin=0.0,
            ),
        ]
        rows.append(row)
    return rows


def validation_panel(batch: Batch, output: SfMOutput, max_samples: int = 2) -> list[list[Tile]]:
    """One row per sample: target, predicted depth median-scaled to the GT, GT depth (both
    over the GT's 5-95th percentile range, invalid GT black) and ``|pred - gt| / gt`` on
    [0, 0.5]; without GT depth only target and predicted depth.

    Returns:
        n rows of C tiles at the network's resolution, C = 4 with GT depth, else 2.
    """
    depth = output.depths[0].detach().float()
    size = depth.shape[-2:]
    gt = None
    if batch.depth_gt is not None:
        gt = F.interpolate(batch.depth_gt.float(), size=size, mode="nearest")
    rows = []
    for b in range(min(depth.shape[0], max_samples)):
        row = [Tile(to_uint8(batch.frames[b, 0]), "target")]
        if gt is None:
            rows.append(
                [*row, scalar_tile(depth[b, 0], "predicted depth", DEPTH_CMAP, "depth (mm)")]
            )
            continue
        valid = gt[b, 0] > 0
        if valid.any():
            scaled = depth[b, 0] * gt[b, 0][valid].median() / depth[b, 0][valid].median()
            lo, hi = value_range(gt[b, 0], valid)
            title = "predicted depth (median-scaled)"
        else:
            scaled, title = depth[b, 0], "predicted depth (no valid GT)"
            lo, hi = value_range(scaled)
        abs_rel = (scaled - gt[b, 0]).abs() / gt[b, 0].clamp_min(1e-6)
        rows.append(
            [
                *row,
                scalar_tile(scaled, title, DEPTH_CMAP, "depth (mm)", lo, hi),
                scalar_tile(gt[b, 0], "GT depth", DEPTH_CMAP, "depth (mm)", lo, hi, valid),
                scalar_tile(
                    abs_rel,
                    "error map (AbsRel)",
                    ERROR_CMAP,
                    "|pred - GT| / GT (unitless)",
                    0.0,
                    MAX_SHOWN_ABS_REL,
                    valid,
                ),
            ]
        )
    return rows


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


def trajectory_figure(gt: Tensor, pred: Tensor, title: str = "") -> Figure:
    """Top (x-z) and front (x-y) views of snippets' camera centres, GT solid, predicted dashed.

    Args:
        gt, pred: (N, F, 3) centres from :func:`snippet_centres`, in the GT's units (mm).
        title: a line above both views.

    Returns:
        the figure (:func:`render` draws it).
    """
    figure = Figure(figsize=(8, 4.4), layout="constrained")
    FigureCanvasAgg(figure)
    for k, (axis, name) in enumerate(((2, "z"), (1, "y"))):
        ax = figure.add_subplot(1, 2, k + 1)
        for n in range(gt.shape[0]):
            colour = matplotlib.colormaps["tab10"](n % 10)
            ax.plot(
                gt[n, :, 0],
                gt[n, :, axis],
                "-o",
                color="black",
                markersize=2,
                linewidth=1,
                label="GT" if n == 0 else None,
            )
            ax.plot(
                pred[n, :, 0],
                pred[n, :, axis],
                "--x",
                color=colour,
                markersize=3,
                linewidth=1,
                label="predicted, aligned" if n == 0 else None,
            )
        ax.set_xlabel("x (mm, GT world frame)", fontsize=8)
        ax.set_ylabel(f"{name} (mm, GT world frame)", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(
            f"camera centres, {'top' if name == 'z' else 'front'} view (x-{name})", fontsize=8
        )
        ax.tick_params(labelsize=7)
        if k == 0 and gt.shape[0]:
            ax.legend(fontsize=7, loc="best")
    figure.suptitle(
        (f"{title}\n" if title else "")
        + "alignment: "
        + TRAJECTORY_ALIGNMENT.replace(", then", ",\nthen"),
        fontsize=7,
    )
    return figure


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
        matplotlib.image.imsave(self._folder(trainer) / f"{filename}_{step:06d}.png", image)

    def _folder(self, trainer: L.Trainer) -> Path:
        folder = Path(self.dirpath or Path(trainer.default_root_dir) / "images")
        folder.mkdir(parents=True, exist_ok=True)
        return folder

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        step = trainer.global_step
        if not trainer.is_global_zero or (
            self._last_step is not None and step - self._last_step < self.every_n_steps
        ):
            return
        if not isinstance(outputs, dict) or "batch" not in outputs:
            return
        self._last_step = step
        rows = training_panel(
            outputs["batch"],
            outputs["output"],
            outputs["flow"],
            tuple(pl_module.frame_ids),
            pl_module.objective.ssim_alpha,
            self.max_samples,
        )
        figure = panel_figure(rows, f"training step {step}")
        self._publish(trainer, "train/images", render(figure), "step")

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
        step = trainer.global_step
        if batch_idx == 0:
            figure = panel_figure(
                validation_panel(b, out, self.max_samples), f"validation at step {step}"
            )
            self._publish(trainer, "val/depth", render(figure), "val_step")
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
        gt, pred = gt[:, order], pred[:, order]
        step = trainer.global_step
        self._publish(
            trainer,
            "val/trajectory",
            render(trajectory_figure(gt, pred, f"validation snippets at step {step}")),
            "val_trajectory_step",
        )
        record = {
            "format": TRAJECTORY_FORMAT,
            "step": step,
            "frame_ids": sorted(pl_module.frame_ids),
            "units": "GT pose units (mm)",
            "alignment": TRAJECTORY_ALIGNMENT,
            "gt": gt.tolist(),
            "pred": pred.tolist(),
        }
        path = self._folder(trainer) / f"val_trajectory_step_{step:06d}.json"
        path.write_text(json.dumps(record))
        self._snippets = []
