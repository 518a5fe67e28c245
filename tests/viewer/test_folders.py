"""Reading reconstruction and training run folders, and the frustum geometry (no viser)."""

import json
import shutil

import numpy as np
import pytest

from endosfm3d.viewer.folders import (
    frame_intrinsics,
    frustum_corners,
    frustum_segments,
    is_reconstruction,
    is_training_run,
    load_reconstruction,
    load_training_run,
    subsample,
    transform,
)

K_OFF_CENTRE = np.array([[60.0, 0.0, 35.0], [0.0, 50.0, 36.0], [0.0, 0.0, 1.0]])


def test_a_reconstruction_reads_back_with_each_frames_own_intrinsics(synthetic_reconstruction):
    sequence, folder = synthetic_reconstruction
    recon = load_reconstruction(folder)
    assert is_reconstruction(folder) and not is_training_run(folder)
    assert len(recon.points) == recon.summary["cloud"]["points"] == len(recon.colours)
    assert recon.c2w.shape == (12, 4, 4) and recon.frame_indices == list(range(12))
    assert recon.image_size == (64, 80) and recon.source_name == "zoom_colon.mp4"
    # the oracle predicts K of the pair's first frame; the last frame takes the last pair's
    truth = sequence.intrinsics.double().numpy()
    assert np.allclose(recon.K[:11], truth[:11], rtol=1e-5)
    assert np.allclose(recon.K[11], truth[10], rtol=1e-5)
    assert recon.K[11, 0, 0] > recon.K[0, 0, 0] * 1.05, "the sequence zooms in"
    assert np.allclose(recon.timestamps, np.arange(12) / 10.0)
    frame = recon.frame_path(4)
    assert frame.name == "000004.jpg" and recon.depth_color_path(4).is_file()


def test_frames_without_per_pair_predictions_share_the_folders_K():
    intrinsics = {"K": {"fx": 60.0, "fy": 50.0, "cx": 35.0, "cy": 36.0}, "per_pair": []}
    assert np.allclose(frame_intrinsics(intrinsics, 3), K_OFF_CENTRE[None].repeat(3, 0))
    with pytest.raises(ValueError, match="2 frame pairs for 5 frames"):
        frame_intrinsics({"per_pair": [intrinsics["K"]] * 2}, 5)


def test_frustum_corners_project_back_onto_the_image_corners():
    corners = frustum_corners(K_OFF_CENTRE, (64, 80), depth=3.0)
    assert np.allclose(corners[:, 2], 3.0)
    pixels = corners @ K_OFF_CENTRE.T
    assert np.allclose(pixels[:, :2] / pixels[:, 2:], [[0, 0], [80, 0], [80, 64], [0, 64]])
    # a longer focal length (zoom in) gives a narrower frustum
    zoomed = K_OFF_CENTRE.copy()
    zoomed[[0, 1], [0, 1]] *= 1.2
    narrow = frustum_corners(zoomed, (64, 80), 3.0)
    assert np.allclose(narrow[:, :2], corners[:, :2] / 1.2)


def test_frustum_segments_join_the_apex_the_corners_and_an_up_marker():
    segments = frustum_segments(K_OFF_CENTRE, (64, 80), 2.0)
    corners = frustum_corners(K_OFF_CENTRE, (64, 80), 2.0)
    assert segments.shape == (10, 2, 3)
    assert np.allclose(segments[:4, 0], 0) and np.allclose(segments[:4, 1], corners)
    assert np.allclose(segments[4:8, 0], corners)
    # the marker's tip sits above the top edge (y points down)
    assert segments[8, 1, 1] < corners[0, 1]
    c2w = np.eye(4)
    c2w[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    assert np.allclose(transform(c2w, segments)[0, 0], [1.0, 2.0, 3.0])
    assert np.allclose(transform(c2w, corners)[0], c2w[:3, :3] @ corners[0] + [1, 2, 3])


def test_subsample_keeps_at_most_the_budget_of_distinct_items():
    assert np.array_equal(subsample(5, 10), np.arange(5))
    chosen = subsample(1000, 300)
    assert len(chosen) == len(np.unique(chosen)) == 300 and np.all(np.diff(chosen) > 0)
    assert np.array_equal(chosen, subsample(1000, 300)), "the same draw every time"
    with pytest.raises(ValueError, match="budget"):
        subsample(10, 0)


def test_missing_or_inconsistent_files_are_named(synthetic_reconstruction, tmp_path):
    _, folder = synthetic_reconstruction
    with pytest.raises(FileNotFoundError, match="cloud.ply, trajectory_tum.txt"):
        load_reconstruction(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    (broken / "depth" / "000011.png").unlink()
    with pytest.raises(ValueError, match="12 poses in trajectory_tum.txt but 11 depth maps"):
        load_reconstruction(broken)


def test_a_training_runs_validations_read_back_in_step_order(tmp_path, write_validation):
    gt_late = write_validation(tmp_path, 120)
    write_validation(tmp_path, 6, snippets=2)
    (tmp_path / "images" / "val_step_000120.png").write_bytes(b"png")
    run = load_training_run(tmp_path)
    assert is_training_run(tmp_path)
    assert [v.step for v in run.validations] == [6, 120]
    assert run.validations[0].gt.shape == (2, 3, 3)
    assert np.allclose(run.validations[1].gt, gt_late)
    assert np.allclose(run.validations[1].pred - run.validations[1].gt, 0.1)
    assert (
        run.validations[0].panel is None and run.validations[1].panel.name == "val_step_000120.png"
    )


def test_a_run_without_trajectories_or_with_another_format_is_refused(tmp_path, write_validation):
    with pytest.raises(FileNotFoundError, match="val_trajectory_step"):
        load_training_run(tmp_path)
    write_validation(tmp_path, 2)
    path = tmp_path / "images" / "val_trajectory_step_000002.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "format": "other"}))
    with pytest.raises(ValueError, match="format 'other'"):
        load_training_run(tmp_path)
