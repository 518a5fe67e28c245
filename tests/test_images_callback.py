"""The image callback: colour maps, titled panels with colour bars, aligned snippet
trajectories and their JSON, PNGs of a real run."""

import json
import os
import shutil
from pathlib import Path

import matplotlib
import matplotlib.image
import numpy as np
import pytest
import torch
from config_helpers import CONF_DIR, compose_train
from omegaconf import OmegaConf, open_dict
from PIL import Image

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.callbacks.images import (
    DISPARITY_CMAP,
    ERROR_CMAP,
    MAX_SHOWN_ABS_REL,
    TRAJECTORY_ALIGNMENT,
    TRAJECTORY_FORMAT,
    ImageLogger,
    colorize,
    panel_figure,
    poses_in_target,
    render,
    snippet_centres,
    to_uint8,
    training_panel,
    trajectory_figure,
    validation_panel,
)
from endosfm3d.geometry import invert_pose, make_intrinsics, pose_from_axis_angle, relative_pose
from endosfm3d.models.flow import AppearanceFlowOutput
from endosfm3d.train import train

H, W = 8, 10
FRAME_IDS = (0, -1, 1)


def _rgb(cmap, value):
    return np.round(np.array(matplotlib.colormaps[cmap](value)[:3]) * 255).astype(np.uint8)


def _batch(B=2):
    torch.manual_seed(0)
    c2w = pose_from_axis_angle(torch.randn(B * 3, 3) * 0.1, torch.randn(B * 3, 3)).view(B, 3, 4, 4)
    K = make_intrinsics(*[torch.tensor(v) for v in (10.0, 10.0, 5.0, 4.0)]).expand(B, 4, 3, 3)
    depth = torch.rand(B, 1, H, W) * 40 + 10
    depth[:, :, 0] = 0
    frames = torch.rand(B, 3, 3, H, W)
    return Batch(
        frames=frames,
        frames_aug=frames,
        K=K,
        inv_K=torch.linalg.inv(K),
        index=torch.arange(B),
        depth_gt=depth,
        pose_gt=c2w,
    )


def _output(batch, warped_equals_target=True):
    B = batch.frames.shape[0]
    target = batch.frames[:, 0]
    poses = {
        o: invert_pose(relative_pose(batch.pose_gt[:, 0], batch.pose_gt[:, i]))
        for i, o in ((1, -1), (2, 1))
    }
    out = SfMOutput(
        disparities=[torch.rand(B, 1, H, W)],
        depths=[2.0 * batch.depth_gt.clamp_min(1.0)],
        poses=poses,
    )
    for offset in (-1, 1):
        out.warped[(offset, 0)] = (
            target.clone() if warped_equals_target else torch.rand_like(target)
        )
        out.extras[("valid", offset, 0)] = torch.ones(B, 1, H, W)
    return out


def _tile(rows, row, col):
    return rows[row][col].image


def _titles(rows):
    return [[tile.title for tile in row] for row in rows]


def test_colorize_maps_the_range_onto_the_colormap_and_invalid_to_black():
    values = torch.linspace(0, 1, H * W).view(H, W)
    valid = torch.ones(H, W, dtype=torch.bool)
    valid[0, 0] = False
    rgb = colorize(values, DISPARITY_CMAP, 0.0, 1.0, valid)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 0] == 0).all()
    assert (rgb[-1, -1] == _rgb(DISPARITY_CMAP, 1.0)).all() and (
        rgb[0, 1] == _rgb(DISPARITY_CMAP, 1 / (H * W - 1))
    ).all()
    # values beyond the range saturate
    assert (
        colorize(values * 10, DISPARITY_CMAP, 0.0, 1.0)[-1, -1] == _rgb(DISPARITY_CMAP, 1.0)
    ).all()


def test_training_panel_without_flow_shows_target_and_zero_error_for_a_perfect_warp():
    batch = _batch()
    panel = training_panel(batch, _output(batch), None, FRAME_IDS, max_samples=2)
    assert len(panel) == 2 and all(len(row) == 5 for row in panel)
    assert all(tile.image.shape == (H, W, 3) for row in panel for tile in row)
    assert _titles(panel)[0] == [
        "target",
        "disparity",
        "warped source (frame -1)",
        "valid mask",
        "photometric error",
    ]
    assert (_tile(panel, 1, 0) == to_uint8(batch.frames[1, 0])).all()
    assert (_tile(panel, 1, 2) == to_uint8(batch.frames[1, 0])).all()
    assert (_tile(panel, 0, 3) == 255).all()
    assert (_tile(panel, 0, 4) == _rgb(ERROR_CMAP, 0.0)).all()
    wrong = training_panel(
        batch, _output(batch, warped_equals_target=False), None, FRAME_IDS, max_samples=1
    )
    assert len(wrong) == 1 and (_tile(wrong, 0, 4) != _rgb(ERROR_CMAP, 0.0)).any()


def test_training_panel_with_flow_shows_the_residual_and_the_occlusion_mask():
    batch = _batch()
    out = _output(batch)
    visibility = torch.ones(2, 1, H, W)
    visibility[..., : W // 2] = 0
    residual = torch.zeros(2, 3, H, W)
    residual[:, :, 0, 0] = 0.5
    flow = {
        o: AppearanceFlowOutput(
            flows=[],
            registrations=[],
            visibility=visibility,
            transforms=[residual],
            refined=[batch.frames[:, 0]],
        )
        for o in (-1, 1)
    }
    panel = training_panel(batch, out, flow, FRAME_IDS)
    assert len(panel) == 2 and all(len(row) == 6 for row in panel)
    assert _titles(panel)[1][3:5] == ["appearance flow (frame -1)", "occlusion mask"]
    # the residual's colour bar starts at 0; its 95th percentile is 0 (one pixel is 0.5), so
    # the bar reaches the largest value instead of an empty range
    assert (panel[0][3].scale.vmin, panel[0][3].scale.vmax) == (0.0, 0.5)
    residual_tile, mask_tile = _tile(panel, 0, 3), _tile(panel, 0, 4)
    assert (residual_tile[0, 0] == _rgb(ERROR_CMAP, 1.0)).all() and (
        residual_tile[1, 1] == _rgb(ERROR_CMAP, 0.0)
    ).all()
    assert (mask_tile[:, : W // 2] == 0).all() and (mask_tile[:, W // 2 :] == 255).all()


def test_validation_panel_median_scales_the_prediction_onto_the_gt():
    batch = _batch()
    out = _output(batch)
    panel = validation_panel(batch, out)
    assert len(panel) == 2 and all(len(row) == 4 for row in panel)
    assert _titles(panel)[0] == [
        "target",
        "predicted depth (median-scaled)",
        "GT depth",
        "error map (AbsRel)",
    ]
    # predicted and GT depth share the GT's colour scale, in mm; the error map is unitless
    pred_scale, gt_scale, error_scale = (tile.scale for tile in panel[0][1:])
    assert pred_scale == gt_scale and gt_scale.label == "depth (mm)"
    assert (error_scale.vmin, error_scale.vmax) == (0.0, MAX_SHOWN_ABS_REL)
    assert "unitless" in error_scale.label
    pred, gt, error = _tile(panel, 0, 1), _tile(panel, 0, 2), _tile(panel, 0, 3)
    # the prediction is twice the GT: after median scaling they agree on valid pixels
    assert (pred[1:] == gt[1:]).all() and (gt[0] == 0).all() and (error[0] == 0).all()
    assert (error[1:] == _rgb(ERROR_CMAP, 0.0)).all()
    without_gt = validation_panel(Batch(**{**batch.__dict__, "depth_gt": None}), out)
    assert _titles(without_gt) == [["target", "predicted depth"]] * 2


def test_panel_figure_titles_every_tile_and_puts_a_colour_bar_under_every_scalar_map():
    batch = _batch()
    rows = validation_panel(batch, _output(batch))
    figure = panel_figure(rows, "validation at step 3")
    images = [ax for ax in figure.axes if ax.get_title()]
    bars = [ax for ax in figure.axes if not ax.get_title()]
    assert [ax.get_title() for ax in images] == [t for row in _titles(rows) for t in row]
    # one colour bar per depth or error tile (3 per row), labelled with its units
    assert [ax.get_xlabel() for ax in bars] == [
        "depth (mm)",
        "depth (mm)",
        "|pred - GT| / GT (unitless)",
    ] * 2
    assert figure.get_suptitle() == "validation at step 3"
    # the error bar spans the error map's range
    assert bars[2].get_xlim() == (0.0, MAX_SHOWN_ABS_REL)
    pixels = render(figure)
    assert pixels.dtype == np.uint8 and pixels.shape[2] == 3


def test_snippet_centres_recover_the_gt_from_a_prediction_off_by_scale():
    batch = _batch()
    out = _output(batch)
    for pose in out.poses.values():
        pose[:, :3, 3] *= 0.1
    gt, pred = snippet_centres(batch.pose_gt, poses_in_target(out, FRAME_IDS))
    assert gt.shape == pred.shape == (2, 3, 3)
    assert torch.allclose(gt, batch.pose_gt[..., :3, 3].double(), atol=1e-6)
    assert torch.allclose(pred, gt, atol=1e-6)
    still = SfMOutput(
        disparities=[], depths=[], poses={o: torch.eye(4).expand(2, 4, 4) for o in (-1, 1)}
    )
    _, stuck = snippet_centres(batch.pose_gt, poses_in_target(still, FRAME_IDS))
    # a prediction without motion cannot be scaled: every centre sits on the target's
    assert torch.allclose(stuck, gt[:, :1].expand_as(stuck), atol=1e-6)


def test_trajectory_figure_labels_the_units_and_the_alignment():
    gt = torch.cumsum(torch.rand(4, 3, 3), 1)
    figure = trajectory_figure(gt, gt + 0.1, "validation snippets at step 7")
    top, front = figure.axes
    assert (top.get_xlabel(), top.get_ylabel()) == (
        "x (mm, GT world frame)",
        "z (mm, GT world frame)",
    )
    assert front.get_ylabel() == "y (mm, GT world frame)"
    title = figure.get_suptitle()
    assert title.startswith("validation snippets at step 7\nalignment: ")
    assert title.replace("\n", " ").endswith(TRAJECTORY_ALIGNMENT.split(", then")[1])
    # 4 GT and 4 predicted lines in each view, one legend entry each
    assert len(top.lines) == 8 and [t.get_text() for t in top.get_legend().get_texts()] == [
        "GT",
        "predicted, aligned",
    ]
    image = render(figure)
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8 and image.std() > 0


def test_a_run_with_the_image_callback_writes_pngs_at_the_configured_steps(tmp_path):
    torch.set_num_threads(1)
    cfg = compose_train(
        [
            "model/flow=af",
            "trainer.max_epochs=1",
            "trainer.limit_train_batches=3",
            "trainer.limit_val_batches=1",
            "+trainer.enable_checkpointing=false",
        ],
        tmp_path,
    )
    with open_dict(cfg):
        # no checkpoints (hundreds of MB with the flow nets), the image callback added
        cfg.callbacks = {
            k: v for k, v in cfg.callbacks.items() if not v._target_.endswith("ModelCheckpoint")
        }
        cfg.callbacks.merge_with(OmegaConf.load(Path(CONF_DIR) / "callbacks" / "images.yaml"))
        cfg.callbacks.images.every_n_steps = 4
    train(cfg)
    # two optimiser steps per batch with the flow model: steps 2, 4, 6; drawn at 2 and 6
    images = tmp_path / "images"
    names = sorted(p.name for p in images.iterdir())
    assert names == [
        "step_000002.png",
        "step_000006.png",
        "val_step_000000.png",
        "val_step_000006.png",
        "val_trajectory_step_000000.json",
        "val_trajectory_step_000000.png",
        "val_trajectory_step_000006.json",
        "val_trajectory_step_000006.png",
    ]
    # six titled tiles per row, each 2 inches at 100 dpi
    image = matplotlib.image.imread(images / "step_000006.png")
    assert image.shape[1] == 6 * 200
    record = json.loads((images / "val_trajectory_step_000006.json").read_text())
    assert record["format"] == TRAJECTORY_FORMAT and record["step"] == 6
    assert record["frame_ids"] == [-1, 0, 1] and record["alignment"] == TRAJECTORY_ALIGNMENT
    gt, pred = torch.tensor(record["gt"]), torch.tensor(record["pred"])
    assert gt.shape == pred.shape and gt.shape[1:] == (3, 3) and len(gt) >= 1
    # the predicted snippet is placed at the GT pose of its target frame (the middle one)
    assert torch.allclose(pred[:, 1], gt[:, 1], atol=1e-9)
    assert not torch.allclose(pred, gt)
    doc_images = os.environ.get("ENDOSFM3D_DOC_IMAGES")
    if doc_images:
        for name, saved in [
            ("step_000006.png", "train_panel.png"),
            ("val_step_000006.png", "val_panel.png"),
            ("val_trajectory_step_000006.png", "val_trajectory.png"),
        ]:
            shutil.copyfile(images / name, Path(doc_images) / saved)
            # a 256-colour palette keeps the README's pictures small
            picture = Image.open(Path(doc_images) / saved).convert("RGB").quantize(256)
            picture.save(Path(doc_images) / saved, optimize=True)


@pytest.mark.parametrize("every", [0, -1])
def test_every_n_steps_must_be_positive(every):
    with pytest.raises(ValueError, match="every_n_steps"):
        ImageLogger(every_n_steps=every)
