"""C3VD loader: column-major poses, depth units, undistorted frames, splits."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from endosfm3d import batch as keys
from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.data.c3vd import (
    C3VD_CAMERA,
    C3VDDataModule,
    C3VDDataset,
    read_c3vd_depth,
    read_c3vd_poses,
)
from endosfm3d.geometry import scaramuzza_project

SCALE = 0.1  # fixture frames are 135 x 108, the calibration scaled by 0.1
HEIGHT, WIDTH = 108, 135


def write_c3vd_sequence(
    root: Path, name: str, count: int = 5, padded: bool = True, seed: int = 0
) -> dict:
    """Colour PNGs, uint16 depth TIFFs and a column-major pose.txt."""
    rng = np.random.default_rng(seed)
    folder = root / name
    folder.mkdir(parents=True)
    written = {"image": [], "depth": [], "pose": []}
    lines = []
    for i in range(count):
        image = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        colour_name = f"{i:04d}_color.png" if padded else f"{i}_color.png"
        assert cv2.imwrite(str(folder / colour_name), image[..., ::-1].copy())
        depth = rng.integers(1, 65535, (HEIGHT, WIDTH), dtype=np.uint16)
        depth[:3, :3], depth[-1, -1] = 0, 65535
        assert cv2.imwrite(str(folder / f"{i:04d}_depth.tiff"), depth)
        pose = np.eye(4)
        pose[:3, :3] = cv2.Rodrigues(rng.normal(0, 0.3, 3))[0]
        pose[:3, 3] = rng.normal(0, 20, 3)
        lines.append(",".join(f"{v:.10f}" for v in pose.flatten(order="F")))
        written["image"].append(image), written["depth"].append(depth), written["pose"].append(pose)
    (folder / "pose.txt").write_text("\n".join(lines) + "\n")
    return written


def test_pose_txt_is_column_major_with_translation_in_values_13_to_15(tmp_path):
    path = tmp_path / "pose.txt"
    path.write_text("0,1,0,0, -1,0,0,0, 0,0,1,0, 5,6,7,1\n1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1\n")
    poses = read_c3vd_poses(path)
    np.testing.assert_array_equal(poses[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_array_equal(poses[0, :3, 3], [5, 6, 7])
    np.testing.assert_array_equal(poses[1], np.eye(4))
    path.write_text("1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1\n1,0,0,5, 0,1,0,6, 0,0,1,7, 0,0,0,1\n")
    with pytest.raises(ValueError, match=r"pose\.txt:2: last row .* is not \(0, 0, 0, 1\)"):
        read_c3vd_poses(path)


def test_depth_is_value_over_65535_times_100_mm_with_0_and_65535_invalid(tmp_path):
    raw = np.array([[0, 65535, 32768, 13107]], np.uint16)
    cv2.imwrite(str(tmp_path / "0000_depth.tiff"), raw)
    depth = read_c3vd_depth(tmp_path / "0000_depth.tiff")
    np.testing.assert_allclose(depth, [[0, 0, 32768 / 65535 * 100, 20.0]], rtol=1e-6)


def test_depth_of_the_wrong_bit_depth_is_named(tmp_path):
    path = tmp_path / "0000_depth.tiff"
    cv2.imwrite(str(path), np.full((4, 5), 7, np.uint8))
    with pytest.raises(
        DatasetLayoutError, match=rf"{path} should be a single-channel 16-bit TIFF, got dtype uint8"
    ):
        read_c3vd_depth(path)


def test_undistorted_frame_moves_a_blob_to_its_pinhole_projection(tmp_path):
    small = C3VD_CAMERA.scaled(SCALE)
    ray = np.array([30.0, -20.0, small.polynomial(np.hypot(30.0, -20.0))])
    raw_pixel = scaramuzza_project(ray, small)
    folder = tmp_path / "cecum_t1_a"
    folder.mkdir()
    v, u = np.mgrid[:HEIGHT, :WIDTH] + 0.5
    blob = np.exp(-((u - raw_pixel[0]) ** 2 + (v - raw_pixel[1]) ** 2) / (2 * 1.2**2))
    for i in range(2):
        cv2.imwrite(
            str(folder / f"{i}_color.png"),
            np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, -1),
        )
    ds = C3VDDataset(tmp_path, ["cecum_t1_a_under_review"], frame_ids=(0,), with_pose=False)
    image = ds.load_color(0, 0)[0].numpy()
    focal = small.coefficients[0]
    expected = (focal * ray[0] / ray[2] + WIDTH / 2, focal * ray[1] / ray[2] + HEIGHT / 2)
    weights = image * (image > 0.1)
    centroid = ((weights * u).sum() / weights.sum(), (weights * v).sum() / weights.sum())
    np.testing.assert_allclose(centroid, expected, atol=0.25)
    torch.testing.assert_close(
        ds.native_intrinsics(0),
        torch.tensor(
            [[focal, 0, WIDTH / 2], [0, focal, HEIGHT / 2], [0, 0, 1]], dtype=torch.float32
        ),
    )


def test_dataset_reads_frames_depth_and_poses_in_pinhole_approx_mode(tmp_path):
    written = write_c3vd_sequence(tmp_path, "trans_t2_a", padded=False)
    ds = C3VDDataset(
        tmp_path,
        ["trans_t2_a_under_review"],
        height=54,
        width=68,
        camera="pinhole_approx",
        with_depth=True,
        depth_gt_native=True,
    )
    assert len(ds) == 3  # frames 1..3 have both neighbours
    sample = ds[0]
    np.testing.assert_allclose(
        ds.load_color(0, -1).permute(1, 2, 0).numpy() * 255, written["image"][0], atol=1e-3
    )
    raw = written["depth"][1].astype(np.float64)
    expected = np.where((raw == 0) | (raw == 65535), 0, raw / 65535 * 100)
    np.testing.assert_allclose(sample[keys.DEPTH_GT][0].numpy(), expected, rtol=1e-6)
    for i, frame in enumerate((1, 0, 2)):
        np.testing.assert_allclose(
            sample[keys.POSE_GT][i].numpy(), written["pose"][frame], atol=1e-5
        )
    K = ds.native_intrinsics(0)
    np.testing.assert_allclose(K[0].numpy(), [769.2436 * SCALE, 0, 679.0448 * SCALE], rtol=1e-6)
    np.testing.assert_allclose(K[1].numpy(), [0, 769.2436 * SCALE, 543.4759 * SCALE], rtol=1e-6)
    torch.testing.assert_close(sample[keys.K][2, :2], sample[keys.K][0, :2] / 4)


def test_undistorted_depth_keeps_values_and_crop_shifts_K(tmp_path):
    write_c3vd_sequence(tmp_path, "cecum_t1_a", count=3)
    ds = C3VDDataset(
        tmp_path, ["cecum_t1_a"], frame_ids=(0,), with_depth=True, crop=(10, 5, 120, 100)
    )
    depth = ds.load_depth(1)[0].numpy()
    assert depth.shape == (95, 110)
    raw_mm = read_c3vd_depth(tmp_path / "cecum_t1_a" / "0001_depth.tiff")
    assert set(depth.ravel()) <= set(raw_mm.ravel())  # nearest sampling never blends
    assert (depth > 0).mean() > 0.9
    assert ds.load_color(1, 0).shape == (3, 95, 110)
    torch.testing.assert_close(
        ds.native_intrinsics(0)[:2, 2], torch.tensor([WIDTH / 2 - 10, HEIGHT / 2 - 5])
    )


def test_split_names_match_folders_by_prefix(tmp_path):
    write_c3vd_sequence(tmp_path, "sigmoid_t3_a_registered", count=3)
    ds = C3VDDataset(tmp_path, ["sigmoid_t3_a_under_review"], frame_ids=(0,))
    assert ds.sequences[0].folder.name == "sigmoid_t3_a_registered"
    write_c3vd_sequence(tmp_path, "sigmoid_t3_a_copy", count=3)
    with pytest.raises(DatasetLayoutError, match=r"several folders start with sigmoid_t3_a_"):
        C3VDDataset(tmp_path, ["sigmoid_t3_a_under_review"], frame_ids=(0,))
    with pytest.raises(
        DatasetLayoutError, match=r"no C3VD sequence folder for 'desc_t4_a_under_review'"
    ):
        C3VDDataset(tmp_path, ["desc_t4_a_under_review"], frame_ids=(0,))


def test_frames_of_an_uncalibrated_size_are_refused(tmp_path):
    folder = tmp_path / "cecum_t1_a"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}_color.png"), np.zeros((100, 135, 3), np.uint8))
    with pytest.raises(
        DatasetLayoutError, match=r"0_color\.png is 135x100; the calibration is for 1350x1080"
    ):
        C3VDDataset(tmp_path, ["cecum_t1_a"], frame_ids=(0,), with_pose=False)


def test_datamodule_holds_out_validation_frames_and_refuses_test_as_val(tmp_path):
    for name in ("trans_t1_a", "trans_t2_a"):
        write_c3vd_sequence(tmp_path, name, count=10)
    train, test = tmp_path / "train.txt", tmp_path / "test.txt"
    train.write_text("trans_t1_a_under_review\n")
    test.write_text("trans_t2_a_under_review\n")
    dm = C3VDDataModule(
        str(tmp_path),
        height=54,
        width=68,
        batch_size=2,
        train_split=str(train),
        test_split=str(test),
        val_fraction=0.3,
        camera="pinhole_approx",
    )
    train_frames = {
        dm.dataset("train")._frame(i, o)[1]
        for i in range(len(dm.dataset("train")))
        for o in (-1, 0, 1)
    }
    val_frames = {
        dm.dataset("val")._frame(i, o)[1] for i in range(len(dm.dataset("val"))) for o in (-1, 0, 1)
    }
    assert train_frames == set(range(7)) and val_frames == {7, 8, 9}
    batch = next(iter(dm.test_dataloader()))
    assert batch[keys.DEPTH_GT].shape == (2, 1, HEIGHT, WIDTH) and batch[keys.FRAMES].shape == (
        2,
        1,
        3,
        54,
        68,
    )
    with pytest.raises(
        ValueError, match=r"validation sequences \['trans_t2_a'\] are in the test split"
    ):
        C3VDDataModule(
            str(tmp_path), train_split=str(train), val_split=str(test), test_split=str(test)
        )


def test_trajectories_hold_consecutive_relative_poses_of_each_test_sequence(tmp_path):
    written = write_c3vd_sequence(tmp_path, "trans_t2_a", count=4)
    test = tmp_path / "test.txt"
    test.write_text("trans_t2_a_under_review\n")
    dm = C3VDDataModule(
        str(tmp_path),
        height=54,
        width=68,
        train_split=str(test),
        test_split=str(test),
        camera="pinhole_approx",
    )
    (trajectory,) = dm.trajectories()
    assert trajectory.name == "trans_t2_a" and len(trajectory.dataset) == 3
    for k in range(3):
        hand = np.linalg.inv(written["pose"][k]) @ written["pose"][k + 1]
        np.testing.assert_allclose(trajectory.gt_relative[k].numpy(), hand, atol=1e-4)
    np.testing.assert_allclose(
        trajectory.K[0].numpy(),
        [769.2436 * SCALE * 68 / WIDTH, 0, 679.0448 * SCALE * 68 / WIDTH],
        rtol=1e-5,
    )


def test_a_root_without_sequence_folders_lists_its_files(tmp_path):
    (tmp_path / "c3vd_registered_videos.zip").write_bytes(b"PK")
    (tmp_path / "README.txt").write_text("unzip me")
    with pytest.raises(
        DatasetLayoutError,
        match=r"no C3VD sequence folder for 'cecum_t1_a'.* holds "
        r"\['README\.txt', 'c3vd_registered_videos\.zip'\]$",
    ):
        C3VDDataset(tmp_path, ["cecum_t1_a"], frame_ids=(0,))
    for i in range(30):
        (tmp_path / f"frame_{i:02d}.png").write_bytes(b"")
    with pytest.raises(
        DatasetLayoutError, match=r"holds \['README\.txt', .*'frame_09\.png'\] and 20 more$"
    ):
        C3VDDataset(tmp_path, ["cecum_t1_a"], frame_ids=(0,))
