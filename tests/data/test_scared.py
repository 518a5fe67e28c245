"""SCARED loader: on-disk layouts, K scaling, ZYX point maps, poses and split validation.

The writers below produce SCARED's exact file formats (paths spelled out by hand, not taken
from the loader); ``test_export_gt.py`` reuses them.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from endosfm3d import batch as keys
from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.data.scared import (
    SCARED_K_NORMALIZED,
    ScaredDataModule,
    ScaredDataset,
    read_scared_depth,
)
from endosfm3d.geometry import pose_from_axis_angle, relative_pose

HEIGHT, WIDTH = 64, 80  # native size of the fixture frames
MAP_ROWS = 72  # point maps taller than the frames, as the peers' [0:1024] crop expects


def write_float_tiff(path: Path, channels: np.ndarray) -> None:
    """Uncompressed little-endian float32 RGB TIFF, channels stored in the given order."""
    h, w, c = channels.shape
    data = np.ascontiguousarray(channels, dtype="<f4").tobytes()
    extra = struct.pack(f"<{c}H", *([32] * c)) + struct.pack(f"<{c}H", *([3] * c))
    data_offset, extra_offset = 8, 8 + len(data)
    ifd_offset = extra_offset + len(extra)
    entries = [  # tag, type (3 SHORT, 4 LONG), count, value or offset
        (256, 4, 1, w),
        (257, 4, 1, h),
        (258, 3, c, extra_offset),
        (259, 3, 1, 1),
        (262, 3, 1, 2),
        (273, 4, 1, data_offset),
        (277, 3, 1, c),
        (278, 4, 1, h),
        (279, 4, 1, len(data)),
        (284, 3, 1, 1),
        (339, 3, c, extra_offset + 2 * c),
    ]
    ifd = struct.pack("<H", len(entries))
    for tag, kind, count, value in entries:
        inline = (
            struct.pack("<HH", value, 0) if kind == 3 and count == 1 else struct.pack("<I", value)
        )
        ifd += struct.pack("<HHI", tag, kind, count) + inline
    ifd += struct.pack("<I", 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"II*\x00" + struct.pack("<I", ifd_offset) + data + extra + ifd)


def write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def scared_paths(root: Path, folder: str, frame: int, layout: str = "afsfm", ext: str = ".png"):
    """(image, point map, frame data) paths of a left frame, spelled out per layout."""
    index = frame - 1
    if layout == "afsfm":
        base = root / folder / "image_02" / "data"
        return (
            base / f"{frame:010d}{ext}",
            base / "groundtruth" / f"scene_points{index:06d}.tiff",
            base / "frame_data" / f"frame_data{index:06d}.json",
        )
    part = "train" if int(folder.split("/")[0].removeprefix("dataset")) < 8 else "test"
    base = root / part / folder / "data"
    return (
        base / "left" / f"frame_data{index:06d}{ext}",
        base / "scene_points" / f"scene_points{index:06d}.tiff",
        base / "frame_data" / f"frame_data{index:06d}.json",
    )


def write_scared_keyframe(
    root: Path, folder: str, frames, layout: str = "afsfm", ext: str = ".png", seed: int = 0
) -> dict:
    """Frames, XYZ point maps and frame_data json of one keyframe; returns what was written."""
    rng = np.random.default_rng(seed)
    written = {"image": {}, "xyz": {}, "camera_pose": {}}
    for frame in frames:
        image_path, map_path, pose_path = scared_paths(root, folder, frame, layout, ext)
        image = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        write_png(image_path, image)
        xyz = np.stack(
            [
                rng.uniform(-20, 20, (MAP_ROWS, WIDTH)),
                rng.uniform(-20, 20, (MAP_ROWS, WIDTH)),
                rng.uniform(30, 120, (MAP_ROWS, WIDTH)),
            ],
            -1,
        ).astype(np.float32)
        xyz[0, 0, 2] = np.nan  # a hole in the point map
        write_float_tiff(map_path, xyz)
        pose = pose_from_axis_angle(
            torch.from_numpy(rng.normal(0, 0.2, (1, 3))),
            torch.from_numpy(rng.normal(0, 10, (1, 3))),
        )[0].numpy()
        pose_path.parent.mkdir(parents=True, exist_ok=True)
        pose_path.write_text(json.dumps({"camera-calibration": {}, "camera-pose": pose.tolist()}))
        written["image"][frame], written["xyz"][frame], written["camera_pose"][frame] = (
            image,
            xyz,
            pose,
        )
    return written


def write_split(path: Path, lines) -> Path:
    path.write_text("\n".join(lines))
    return path


def _dataset(root, split, **kwargs):
    kwargs = {"height": 32, "width": 40, **kwargs}
    return ScaredDataset(root, split, **kwargs)


def test_opencv_returns_the_xyz_point_map_as_zyx(tmp_path):
    xyz = np.zeros((2, 3, 3), np.float32)
    xyz[..., 0], xyz[..., 1], xyz[..., 2] = 1.0, 2.0, 3.0
    write_float_tiff(tmp_path / "p.tiff", xyz)
    read = cv2.imread(str(tmp_path / "p.tiff"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(read[0, 0], [3.0, 2.0, 1.0])
    np.testing.assert_array_equal(read_scared_depth(tmp_path / "p.tiff"), np.full((2, 3), 3.0))


def test_sample_frames_depth_is_z_and_pose_inverts_camera_pose(tmp_path):
    written = write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 5))
    split = write_split(
        tmp_path / "split.txt", ["dataset1/keyframe1\t2\tl", "dataset1/keyframe1  3 l"]
    )
    ds = _dataset(tmp_path, split, with_depth=True, with_pose=True, depth_gt_native=True)
    assert len(ds) == 2
    sample = ds[1]
    assert sample[keys.FRAMES].shape == (3, 3, 32, 40)
    native = ds.load_color(1, -1)
    np.testing.assert_allclose(
        native.permute(1, 2, 0).numpy() * 255, written["image"][2], atol=1e-3
    )
    expected_z = written["xyz"][3][:HEIGHT, :, 2].copy()
    expected_z[0, 0] = 0.0  # NaN becomes invalid
    np.testing.assert_allclose(sample[keys.DEPTH_GT][0].numpy(), expected_z)
    poses = sample[keys.POSE_GT].double()
    for i, frame in enumerate((3, 2, 4)):
        np.testing.assert_allclose(
            poses[i].numpy(), np.linalg.inv(written["camera_pose"][frame]), atol=1e-5
        )
    T_next_from_target = relative_pose(poses[2], poses[0]).numpy()
    hand = written["camera_pose"][4] @ np.linalg.inv(written["camera_pose"][3])
    np.testing.assert_allclose(T_next_from_target, hand, atol=1e-4)


def test_K_is_the_normalised_K_times_native_size_and_halves_per_scale(tmp_path):
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 4))
    split = write_split(tmp_path / "split.txt", ["dataset1/keyframe1 2 l"])
    ds = _dataset(tmp_path, split, num_scales=4)
    native = ds.native_intrinsics(0)
    np.testing.assert_allclose(native[0].numpy(), [0.82 * WIDTH, 0, 0.5 * WIDTH], rtol=1e-6)
    np.testing.assert_allclose(native[1].numpy(), [0, 1.02 * HEIGHT, 0.5 * HEIGHT], rtol=1e-6)
    K = ds[0][keys.K]
    expected0 = SCARED_K_NORMALIZED * torch.tensor([[40.0], [32.0], [1.0]])
    torch.testing.assert_close(K[0], expected0)
    for s in range(4):
        torch.testing.assert_close(K[s, :2], expected0[:2] / 2**s)
        torch.testing.assert_close(K[s, 2], torch.tensor([0.0, 0.0, 1.0]))
    torch.testing.assert_close(ds[0][keys.INV_K], torch.linalg.inv(K))


def test_endodac_layout_reads_the_same_files(tmp_path):
    written = write_scared_keyframe(tmp_path, "dataset9/keyframe2", range(1, 4), layout="endodac")
    split = write_split(tmp_path / "split.txt", ["dataset9/keyframe2 2 l"])
    ds = _dataset(tmp_path, split, layout="endodac", with_depth=True, depth_gt_native=True)
    np.testing.assert_allclose(
        ds.load_color(0, 1).permute(1, 2, 0).numpy() * 255, written["image"][3], atol=1e-3
    )
    np.testing.assert_allclose(ds[0][keys.DEPTH_GT][0, 5].numpy(), written["xyz"][2][5, :, 2])


def test_missing_neighbour_names_file_split_and_line(tmp_path):
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 6))
    split = write_split(
        tmp_path / "split.txt",
        ["dataset1/keyframe1 2 l", "", "dataset1/keyframe1 5 l", "dataset1/keyframe1 3 l"],
    )
    missing = tmp_path / "dataset1/keyframe1/image_02/data/0000000006.png"
    with pytest.raises(
        DatasetLayoutError, match=rf"split\.txt:3: missing image file {missing}.*offset \+1"
    ):
        _dataset(tmp_path, split)


def test_missing_point_map_is_reported_when_depth_is_asked(tmp_path):
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 4))
    (tmp_path / "dataset1/keyframe1/image_02/data/groundtruth/scene_points000001.tiff").unlink()
    split = write_split(tmp_path / "split.txt", ["dataset1/keyframe1 2 l"])
    _dataset(tmp_path, split)
    with pytest.raises(
        DatasetLayoutError, match=r"split\.txt:1: missing depth file .*scene_points000001\.tiff"
    ):
        _dataset(tmp_path, split, with_depth=True)


def test_root_in_the_other_layout_is_recognised(tmp_path):
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 4), layout="endodac")
    split = write_split(tmp_path / "split.txt", ["dataset1/keyframe1 2 l"])
    with pytest.raises(
        DatasetLayoutError, match=r"not in the afsfm layout.*endodac layout.*pass layout=endodac"
    ):
        _dataset(tmp_path, split)


def test_jpg_frames_get_an_image_ext_hint(tmp_path):
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 4), ext=".jpg")
    split = write_split(tmp_path / "split.txt", ["dataset1/keyframe1 2 l"])
    with pytest.raises(DatasetLayoutError, match=r"image_ext=\.jpg"):
        _dataset(tmp_path, split)
    assert len(_dataset(tmp_path, split, image_ext=".jpg")) == 1


def test_unknown_root_lists_its_contents_and_datasets_8_9_hint_renaming(tmp_path):
    write_scared_keyframe(tmp_path, "dataset8/keyframe0", range(1, 4))
    split = write_split(tmp_path / "split.txt", ["dataset8/keyframe1 2 l"])
    with pytest.raises(
        DatasetLayoutError, match=r"split\.txt:1: expected .*contains \['dataset8'.*rename"
    ):
        _dataset(tmp_path, split)


def test_corrupt_frame_is_named(tmp_path):
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 4))
    bad = tmp_path / "dataset1/keyframe1/image_02/data/0000000003.png"
    bad.write_bytes(b"not a png")
    ds = _dataset(tmp_path, write_split(tmp_path / "split.txt", ["dataset1/keyframe1 2 l"]))
    with pytest.raises(DatasetLayoutError, match=rf"cannot read image {bad}"):
        ds[0]


def test_malformed_split_line_is_named(tmp_path):
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 4))
    split = write_split(tmp_path / "split.txt", ["dataset1/keyframe1 2 l", "keyframe1 2 l"])
    with pytest.raises(ValueError, match=r"split\.txt:2: expected 'datasetN/keyframeM"):
        _dataset(tmp_path, split)


def test_datamodule_builds_splits_with_their_frame_ids_and_gt(tmp_path):
    write_scared_keyframe(tmp_path, "dataset1/keyframe1", range(1, 6))
    train = write_split(
        tmp_path / "train.txt", ["dataset1/keyframe1 2 l", "dataset1/keyframe1 3 l"]
    )
    val = write_split(tmp_path / "val.txt", ["dataset1/keyframe1 4 l"])
    test = write_split(tmp_path / "test.txt", ["dataset1/keyframe1 1 l", "dataset1/keyframe1 5 l"])
    dm = ScaredDataModule(
        str(tmp_path),
        height=32,
        width=40,
        batch_size=2,
        train_split=str(train),
        val_split=str(val),
        test_split=str(test),
    )
    batch = next(iter(dm.train_dataloader()))
    assert batch[keys.FRAMES_AUG].shape == (2, 3, 3, 32, 40) and keys.DEPTH_GT not in batch
    assert dm.dataset("train").augment and not dm.dataset("val").augment
    test_batch = next(iter(dm.test_dataloader()))
    assert test_batch[keys.FRAMES].shape == (2, 1, 3, 32, 40)
    assert test_batch[keys.DEPTH_GT].shape == (2, 1, HEIGHT, WIDTH)


def test_val_split_may_not_be_or_overlap_the_test_split(tmp_path):
    test = write_split(tmp_path / "test.txt", ["dataset1/keyframe1 1 l", "dataset1/keyframe1 5 l"])
    with pytest.raises(ValueError, match="validation split is the test split"):
        ScaredDataModule(str(tmp_path), val_split=str(test), test_split=str(test))
    val = write_split(tmp_path / "val.txt", ["dataset1/keyframe1 4 l", "dataset1/keyframe1 5 l"])
    with pytest.raises(
        ValueError, match=r"val\.txt:2: validation frame dataset1/keyframe1 5 is in the test split"
    ):
        ScaredDataModule(str(tmp_path), val_split=str(val), test_split=str(test))
    ScaredDataModule(str(tmp_path))  # the shipped val and test splits are disjoint


def test_trajectories_pair_each_sequence_frame_with_the_next_and_the_shipped_gt(tmp_path):
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    for frame in range(1, 412):  # test_files_sequence1.txt lists 1..410; pairs need 411
        write_png(scared_paths(tmp_path, "dataset5/keyframe4", frame)[0], image)
    dm = ScaredDataModule(str(tmp_path), height=32, width=40, pose_sequences=(1,))
    (trajectory,) = dm.trajectories()
    assert trajectory.name == "sequence1" and len(trajectory.dataset) == 410
    assert trajectory.dataset.frame_ids == (0, 1)
    assert (
        trajectory.dataset._path("image", trajectory.dataset.lines[-1], 1).name == "0000000411.png"
    )
    shipped = np.load(
        Path(__file__).parents[2] / "src/endosfm3d/data/splits/scared/gt_poses_sq1.npz"
    )["data"]
    # the shipped entries map frame f into f + 1; the trajectory holds their inverses
    product = trajectory.gt_relative @ torch.from_numpy(shipped).double()
    torch.testing.assert_close(
        product, torch.eye(4, dtype=torch.float64).expand_as(product), atol=1e-4, rtol=0
    )
    torch.testing.assert_close(
        trajectory.K, SCARED_K_NORMALIZED * torch.tensor([[40.0], [32.0], [1.0]])
    )
    with pytest.raises(
        DatasetLayoutError, match=r"pose sequence 2: .*pass pose_sequences=\[\] to skip it"
    ):
        ScaredDataModule(str(tmp_path), pose_sequences=(2,)).trajectories()
