"""A PNG sheet to judge a reconstruction without a 3D viewer, and depth colour maps.

Drawn with matplotlib's Agg canvas on a figure object (no pyplot state, no display). Every
panel has a title; the depth row has a colour bar in depth units (mm) and the plots name
their axes, units and frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib
import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from torch import Tensor

DEPTH_COLORMAP = "turbo"
CLOUD_POINTS_SHOWN = 40_000
DEPTH_LABEL = "depth (mm, network units; colour by 1 / depth)"


def depth_range(depths: Tensor, low: float = 2.0, high: float = 98.0) -> tuple[float, float]:
    """Robust (near, far) of the valid (> 0) depths for the colour scale."""
    valid = depths[depths > 0].float()
    if not len(valid):
        return 1.0, 2.0
    sampled = valid[
        torch.randperm(len(valid), generator=torch.Generator().manual_seed(0))[:100_000]
    ]
    near, far = torch.quantile(sampled, torch.tensor([low / 100, high / 100])).tolist()
    return near, max(far, near * 1.001)


def colorize_depth(depth: Tensor, near: float, far: float) -> np.ndarray:
    """(1, H, W) depth -> (H, W, 3) uint8 RGB, near bright, by inverse depth; invalid black.

    Inverse depth spreads the colours over the near tissue, where the detail is.
    """
    d = depth[0].float().cpu().numpy()
    valid = d > 0
    inv = np.where(valid, 1.0 / np.maximum(d, 1e-6), 0.0)
    t = np.clip((inv - 1.0 / far) / (1.0 / near - 1.0 / far), 0.0, 1.0)
    rgb = matplotlib.colormaps[DEPTH_COLORMAP](t)[..., :3]
    rgb[~valid] = 0.0
    return (rgb * 255.0).round().astype(np.uint8)


def _view_rotation(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Rotation taking first-camera coordinates (x right, y down, z forward) to a view
    looking along the camera's forward axis from above-behind (elevation) and the side."""
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    yaw = np.array([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])
    pitch = np.array([[1, 0, 0], [0, math.cos(e), math.sin(e)], [0, -math.sin(e), math.cos(e)]])
    return pitch @ yaw


def depth_colorbar(figure: Figure, axes, near: float, far: float):
    """A colour bar of :func:`colorize_depth`'s scale beside ``axes``, ticked in depth.

    The colours are linear in inverse depth, so the bar spans [1 / far, 1 / near]; its ticks
    are evenly spaced in inverse depth and labelled with depths rounded to 2 digits (the
    ends, where rounding would leave the range, to 3 digits rounded inwards).
    """
    mappable = ScalarMappable(Normalize(1.0 / far, 1.0 / near), DEPTH_COLORMAP)
    bar = figure.colorbar(mappable, ax=axes, fraction=0.05, pad=0.02)
    depths = {float(f"{1.0 / inv:.2g}") for inv in np.linspace(1.0 / far, 1.0 / near, 6)}
    ends = {near: math.ceil, far: math.floor}
    for end, inwards in ends.items():
        digits = 10 ** (math.floor(math.log10(end)) - 2)
        depths.add(inwards(end / digits) * digits)
    depths = sorted({float(f"{d:.3g}") for d in depths if near <= d <= far})
    bar.set_ticks([1.0 / d for d in depths], labels=[f"{d:g}" for d in depths])
    bar.ax.tick_params(labelsize=7)
    bar.set_label(DEPTH_LABEL, fontsize=7)
    return bar


def preview_figure(
    frames: list[Tensor],
    depths: list[Tensor],
    labels: list[str],
    trajectory: Tensor,
    points: Tensor,
    colours: Tensor,
    depth_limits: tuple[float, float],
    title: str = "",
) -> Figure:
    """The sheet: a strip of frames over their depths, a top view of the trajectory over
    the cloud, and an oblique rendering of the cloud.

    Args:
        frames: (3, H, W) images in [0, 1].
        depths: their (1, H, W) depths.
        labels: one caption per frame.
        trajectory: (N, 4, 4) camera-to-world poses in the first camera's frame.
        points, colours: (M, 3) cloud in the same frame and RGB in [0, 1].
        depth_limits: (near, far) of the depth colour scale.
    """
    columns = max(len(frames), 2)
    figure = Figure(figsize=(2.4 * columns + 0.8, 2.0 * 2 + 4.8), dpi=100)
    FigureCanvasAgg(figure)
    grid = figure.add_gridspec(3, columns, height_ratios=[1, 1, 2.4])
    depth_axes = []
    for i, (frame, depth, label) in enumerate(zip(frames, depths, labels)):
        top = figure.add_subplot(grid[0, i])
        top.imshow(frame.permute(1, 2, 0).clamp(0, 1).cpu().numpy())
        top.set_title(f"{label}: RGB", fontsize=8)
        bottom = figure.add_subplot(grid[1, i])
        bottom.imshow(colorize_depth(depth, *depth_limits))
        bottom.set_title(f"{label}: depth", fontsize=8)
        depth_axes.append(bottom)
        for axes in (top, bottom):
            axes.set_xticks([])
            axes.set_yticks([])
    if depth_axes:
        depth_colorbar(figure, depth_axes, *depth_limits)
    half = columns // 2
    xyz = points.double().cpu().numpy()
    rgb = colours.float().clamp(0, 1).cpu().numpy()
    if len(xyz) > CLOUD_POINTS_SHOWN:
        chosen = np.random.default_rng(0).choice(len(xyz), CLOUD_POINTS_SHOWN, replace=False)
        xyz, rgb = xyz[chosen], rgb[chosen]
    centres = trajectory[:, :3, 3].double().cpu().numpy()

    top_view = figure.add_subplot(grid[2, :half])
    # seen from above: image x to the right, the camera's forward axis z upwards; draw
    # low points (large y, the image's down direction) first so the upper surface shows
    order = np.argsort(-xyz[:, 1])
    top_view.scatter(
        xyz[order, 0], xyz[order, 2], c=rgb[order], s=0.5, linewidths=0, rasterized=True
    )
    top_view.plot(centres[:, 0], centres[:, 2], "-", color="crimson", lw=1.2, label="camera path")
    top_view.plot(centres[:1, 0], centres[:1, 2], "o", color="crimson", ms=4, label="first frame")
    top_view.set_aspect("equal", adjustable="datalim")
    top_view.set_xlabel("x, right (mm, network units)", fontsize=8)
    top_view.set_ylabel("z, forward (mm, network units)", fontsize=8)
    top_view.tick_params(labelsize=7)
    top_view.set_title(
        "top view: trajectory over the cloud\n"
        "no alignment: the first camera's frame, up to the monocular scale",
        fontsize=8,
    )
    top_view.legend(fontsize=7, loc="best")

    oblique = figure.add_subplot(grid[2, half:])
    if len(xyz):
        centre = np.median(xyz, 0)
        view = (xyz - centre) @ _view_rotation(30.0, 35.0).T
        path_view = (centres - centre) @ _view_rotation(30.0, 35.0).T
        order = np.argsort(-view[:, 2])
        oblique.scatter(
            view[order, 0], -view[order, 1], c=rgb[order], s=0.8, linewidths=0, rasterized=True
        )
        oblique.plot(path_view[:, 0], -path_view[:, 1], "-", color="crimson", lw=1.0)
    oblique.set_aspect("equal", adjustable="datalim")
    oblique.set_xticks([])
    oblique.set_yticks([])
    oblique.set_title(
        f"point cloud, oblique view ({len(points)} points)\n"
        "30 deg above, 35 deg to the side of the first camera",
        fontsize=8,
    )
    if title:
        figure.suptitle(title, fontsize=10)
    figure.set_layout_engine("constrained")
    return figure


def write_preview(path: str | Path, *args, **kwargs) -> None:
    """Write :func:`preview_figure` (same arguments) as a PNG."""
    preview_figure(*args, **kwargs).savefig(str(path))
