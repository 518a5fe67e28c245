"""GT export: streamed depth npz round trip, relative poses, count checks."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import torch
from test_scared import HEIGHT, WIDTH, write_float_tiff, write_scared_keyframe, write_split

from endosfm3d import batch as keys
from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.data.export_gt import (
    export_scared_depths,
    export_scared_poses,
    load_gt_depths,
    load_gt_poses,
    main,
)
from endosfm3d.data.scared import ScaredDataset
from endosfm3d.geometry import relative_pose


@pytest.fixture
def scared(tmp_path):
    written = write_scared_keyframe(tmp_path, "dataset3/keyframe4", range(1, 7))
    lines = [f"dataset3/keyframe4\t{f}\tl" for f in (4, 1, 2, 5)]
    return tmp_path, written, write_split(tmp_path / "test.txt", lines), [4, 1, 2, 5]


def test_depth_export_round_trip(scared, tmp_path):
    root, written, split, frames = scared
    out = export_scared_depths(
        root, split, tmp_path / "out" / "gt_depths.npz", rows=HEIGHT, progress=False
    )
    with np.load(out) as archive:
        data = archive["data"]
    assert data.shape == (4, HEIGHT, WIDTH) and data.dtype == np.float32
    for i, frame in enumerate(frames):
        expected = np.nan_to_num(written["xyz"][frame][:HEIGHT, :, 2], nan=0.0)
        np.testing.assert_array_equal(data[i], expected)
    mapped = load_gt_depths(out, expected_count=4, split_file=split)
    assert isinstance(mapped, np.memmap)
    np.testing.assert_array_equal(mapped, data)


def test_dataset_reads_exported_depths_like_the_tiffs(scared, tmp_path):
    root, _, split, _ = scared
    out = export_scared_depths(root, split, tmp_path / "gt.npz", rows=HEIGHT, progress=False)
    kwargs = dict(height=32, width=40, frame_ids=(0,), with_depth=True, depth_gt_native=True)
    from_file = ScaredDataset(root, split, gt_depths=out, **kwargs)
    from_tiffs = ScaredDataset(root, split, **kwargs)
    for i in range(4):
        torch.testing.assert_close(from_file[i][keys.DEPTH_GT], from_tiffs[i][keys.DEPTH_GT])


def test_depth_export_memory_stays_at_a_few_maps(tmp_path):
    rows, width, count = 128, 160, 40
    z = np.ones((rows, width, 3), np.float32)
    for frame in range(1, count + 1):
        write_float_tiff(
            tmp_path
            / f"dataset1/keyframe1/image_02/data/groundtruth/scene_points{frame - 1:06d}.tiff",
            z,
        )
    split = write_split(
        tmp_path / "split.txt", [f"dataset1/keyframe1 {f} l" for f in range(1, count + 1)]
    )
    tracemalloc.start()
    export_scared_depths(tmp_path, split, tmp_path / "gt.npz", rows=rows, progress=False)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    map_bytes = rows * width * 3 * 4
    assert peak < 3 * map_bytes < count * rows * width * 4


def test_gt_depth_count_must_match_the_split(scared, tmp_path):
    root, _, split, _ = scared
    out = export_scared_depths(root, split, tmp_path / "gt.npz", rows=HEIGHT, progress=False)
    longer = write_split(
        tmp_path / "longer.txt", [f"dataset3/keyframe4 {f} l" for f in range(1, 6)]
    )
    with pytest.raises(
        ValueError, match=rf"{out} holds 4 depth maps but the split {longer} has 5 lines"
    ):
        load_gt_depths(out, expected_count=5, split_file=longer)
    with pytest.raises(ValueError, match=r"gt\.npz holds 4 depth maps"):
        ScaredDataset(
            root, longer, height=32, width=40, frame_ids=(0,), with_depth=True, gt_depths=out
        )
    with pytest.raises(
        FileNotFoundError, match=r"missing\.npz does not exist.*export_gt scared_depth"
    ):
        load_gt_depths(tmp_path / "missing.npz")


def test_point_map_of_another_width_is_named(scared, tmp_path):
    root, _, split, _ = scared
    odd = root / "dataset3/keyframe4/image_02/data/groundtruth/scene_points000001.tiff"
    write_float_tiff(odd, np.ones((HEIGHT, WIDTH + 2, 3), np.float32))
    with pytest.raises(ValueError, match=rf"test\.txt:3: point map {odd} gives a \(64, 82\)"):
        export_scared_depths(root, split, tmp_path / "gt.npz", rows=HEIGHT, progress=False)


def test_pose_export_is_next_pose_times_pinv_pose(scared, tmp_path):
    root, written, split, frames = scared
    data = export_scared_poses(root, split, tmp_path / "gt_poses.npz")
    assert data.shape == (4, 4, 4) and data.dtype == np.float32
    P = written["camera_pose"]
    for i, frame in enumerate(frames):
        np.testing.assert_allclose(data[i], P[frame + 1] @ np.linalg.pinv(P[frame]), atol=1e-4)
    np.testing.assert_array_equal(load_gt_poses(tmp_path / "gt_poses.npz", expected_count=4), data)
    ds = ScaredDataset(root, split, height=32, width=40, frame_ids=(0, 1), with_pose=True)
    c2w = ds[0][keys.POSE_GT]
    torch.testing.assert_close(
        relative_pose(c2w[1], c2w[0]), torch.from_numpy(data[0]), atol=1e-4, rtol=0
    )


def test_command_line_exports_both(scared, tmp_path):
    root, _, split, _ = scared
    main(
        [
            "scared_depth",
            "--root",
            str(root),
            "--split",
            str(split),
            "--out",
            str(tmp_path / "d.npz"),
            "--rows",
            str(HEIGHT),
        ]
    )
    assert load_gt_depths(tmp_path / "d.npz", expected_count=4).shape == (4, HEIGHT, WIDTH)
    main(
        [
            "scared_poses",
            "--root",
            str(root),
            "--split",
            str(split),
            "--out",
            str(tmp_path / "p.npz"),
        ]
    )
    assert load_gt_poses(tmp_path / "p.npz", expected_count=4).shape == (4, 4, 4)
    with pytest.raises(SystemExit):
        main(["scared_poses", "--root", str(root), "--out", str(tmp_path / "p.npz")])


def test_missing_files_fail_before_writing_and_name_the_line(scared, tmp_path):
    root, _, split, _ = scared
    missing = root / "dataset3/keyframe4/image_02/data/groundtruth/scene_points000004.tiff"
    missing.unlink()
    with pytest.raises(DatasetLayoutError, match=rf"test\.txt:4: missing point map {missing}"):
        export_scared_depths(root, split, tmp_path / "gt.npz", rows=HEIGHT, progress=False)
    assert not (tmp_path / "gt.npz").exists()
    (root / "dataset3/keyframe4/image_02/data/frame_data/frame_data000005.json").unlink()
    with pytest.raises(
        SystemExit, match=r"error: .*test\.txt:4: missing frame data .*frame_data000005\.json"
    ):
        main(
            [
                "scared_poses",
                "--root",
                str(root),
                "--split",
                str(split),
                "--out",
                str(tmp_path / "p.npz"),
            ]
        )


def test_missing_root_is_named_rather_than_its_first_file(scared, tmp_path):
    _, _, split, _ = scared
    root = tmp_path / "no_such_root"
    for command in ("scared_depth", "scared_poses"):
        with pytest.raises(SystemExit, match=rf"error: SCARED root {root} is not a folder"):
            main([command, "--root", str(root), "--split", str(split), "--out", str(root)])


def test_failed_depth_export_keeps_the_earlier_file(scared, tmp_path):
    root, _, split, _ = scared
    out = tmp_path / "out" / "gt_depths.npz"
    export_scared_depths(root, split, out, rows=HEIGHT, progress=False)
    good = out.read_bytes()
    # the last split line (frame 5): read after three maps are already streamed out
    corrupt = root / "dataset3/keyframe4/image_02/data/groundtruth/scene_points000004.tiff"
    corrupt.write_bytes(b"II*\x00" + b"\x00" * 64)
    with pytest.raises(DatasetLayoutError, match=rf"cannot read SCARED point map {corrupt}"):
        export_scared_depths(root, split, out, rows=HEIGHT, progress=False)
    assert out.read_bytes() == good
    assert [p.name for p in out.parent.iterdir()] == ["gt_depths.npz"]
    assert load_gt_depths(out, expected_count=4).shape == (4, HEIGHT, WIDTH)
