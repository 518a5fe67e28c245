"""The preview sheet explains itself: titled panels, a depth colour bar in mm, labelled axes."""

import matplotlib.image
import numpy as np
import torch
from matplotlib.figure import Figure

from endosfm3d.recon.preview import (
    DEPTH_LABEL,
    colorize_depth,
    depth_colorbar,
    preview_figure,
    write_preview,
)

NEAR, FAR = 12.0, 90.0


def _inputs(frames=3):
    torch.manual_seed(0)
    images = [torch.rand(3, 16, 20) for _ in range(frames)]
    depths = [torch.rand(1, 16, 20) * (FAR - NEAR) + NEAR for _ in range(frames)]
    trajectory = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    trajectory[:, 2, 3] = torch.linspace(0, 4, 5)
    points = torch.rand(500, 3) * 50
    return images, depths, [f"frame {2 * i}" for i in range(frames)], trajectory, points


def test_every_panel_has_a_title_and_the_plots_name_units_and_frame():
    images, depths, labels, trajectory, points = _inputs()
    figure = preview_figure(
        images, depths, labels, trajectory, points, torch.rand(500, 3), (NEAR, FAR), "v.mp4"
    )
    titles = [ax.get_title() for ax in figure.axes if ax.get_title()]
    assert titles[:6] == [
        "frame 0: RGB",
        "frame 0: depth",
        "frame 2: RGB",
        "frame 2: depth",
        "frame 4: RGB",
        "frame 4: depth",
    ]
    top_view, oblique = (ax for ax in figure.axes if ax.get_title().startswith(("top", "point")))
    assert top_view.get_xlabel() == "x, right (mm, network units)"
    assert top_view.get_ylabel() == "z, forward (mm, network units)"
    assert "no alignment: the first camera's frame" in top_view.get_title()
    assert "(500 points)" in oblique.get_title()
    assert figure.get_suptitle() == "v.mp4"


def test_the_depth_colour_bar_is_ticked_in_mm_at_the_colours_it_explains():
    figure = Figure()
    bar = depth_colorbar(figure, figure.add_subplot(), NEAR, FAR)
    assert bar.ax.get_ylabel() == DEPTH_LABEL
    depths_shown = [float(t.get_text()) for t in bar.ax.get_yticklabels()]
    assert len(depths_shown) >= 4 and all(NEAR <= d <= FAR for d in depths_shown)
    # the bar is linear in 1 / depth, as colorize_depth colours: a tick at 1 / d names d
    assert np.allclose(bar.get_ticks(), [1.0 / d for d in depths_shown])
    assert np.allclose(bar.ax.get_ylim(), (1.0 / FAR, 1.0 / NEAR))
    for d in depths_shown:
        colour = colorize_depth(torch.full((1, 1, 1), d), NEAR, FAR)[0, 0]
        assert np.abs(np.array(bar.mappable.to_rgba(1.0 / d)[:3]) * 255 - colour).max() <= 1
    # the sheet has one such bar, beside its depth row
    images, depths, labels, trajectory, points = _inputs()
    sheet = preview_figure(
        images, depths, labels, trajectory, points, torch.rand(500, 3), (NEAR, FAR)
    )
    assert [ax.get_ylabel() for ax in sheet.axes].count(DEPTH_LABEL) == 1


def test_write_preview_writes_the_figure_as_png(tmp_path):
    images, depths, labels, trajectory, points = _inputs(2)
    write_preview(
        tmp_path / "preview.png",
        images,
        depths,
        labels,
        trajectory,
        points,
        torch.rand(500, 3),
        (NEAR, FAR),
        title="t",
    )
    image = matplotlib.image.imread(tmp_path / "preview.png")
    assert image.ndim == 3 and image.shape[0] > 400 and image.std() > 0
