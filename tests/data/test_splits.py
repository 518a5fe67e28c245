"""Split-file parsing and the shipped split files."""

from __future__ import annotations

import numpy as np
import pytest

from endosfm3d.data.scared import check_disjoint_splits, load_gt_poses
from endosfm3d.data.splits import (
    read_scared_split,
    read_sequence_split,
    read_split,
    resolve_split_file,
    shipped_splits_dir,
)

SHIPPED_SCARED = {
    "train_files.txt": 15351,
    "val_files.txt": 1705,
    "test_files.txt": 551,
    "test_files_sequence1.txt": 410,
    "test_files_sequence2.txt": 833,
    "3d_reconstruction.txt": 6,
}


@pytest.mark.parametrize(("name", "count"), SHIPPED_SCARED.items())
def test_shipped_scared_splits_parse_completely(name, count):
    lines = read_scared_split(resolve_split_file("scared", name))
    assert len(lines) == count
    assert all(line.side == "l" and line.frame >= 1 for line in lines)


def test_whitespace_quirks_of_the_shipped_files():
    val = read_scared_split(shipped_splits_dir("scared") / "val_files.txt")
    assert (val[0].folder, val[0].frame, val[0].side) == (
        "dataset2/keyframe3",
        2,
        "l",
    )  # spaces, not a tab
    test = read_scared_split(shipped_splits_dir("scared") / "test_files.txt")
    assert (test[-1].folder, test[-1].frame) == ("dataset3/keyframe4", 278)  # no final newline
    seq2 = read_scared_split(shipped_splits_dir("scared") / "test_files_sequence2.txt")  # CRLF
    assert [x.frame for x in seq2] == list(range(1, 834))
    assert {x.folder for x in seq2} == {"dataset3/keyframe4"}


def test_shipped_c3vd_split_is_15_train_8_test_disjoint():
    train = read_sequence_split(resolve_split_file("c3vd", "train.txt"))
    test = read_sequence_split(resolve_split_file("c3vd", "test.txt"))
    assert len(train) == 15 and len(test) == 8 and not set(train) & set(test)
    assert all(name.endswith("_under_review") for name in train + test)


@pytest.mark.parametrize(("sequence", "count"), [(1, 410), (2, 833)])
def test_shipped_gt_poses_match_their_sequence_files_and_are_rigid(sequence, count):
    lines = read_scared_split(resolve_split_file("scared", f"test_files_sequence{sequence}.txt"))
    poses = load_gt_poses(shipped_splits_dir("scared") / f"gt_poses_sq{sequence}.npz", len(lines))
    assert poses.shape == (count, 4, 4) and poses.dtype == np.float32
    R = poses[:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(
        R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-4
    )
    np.testing.assert_allclose(poses[:, 3], np.broadcast_to([0, 0, 0, 1], (count, 4)), atol=1e-6)
    assert not np.allclose(poses[0], np.eye(4), atol=1e-3)  # entry 0 relates frames 1 and 2


def test_shipped_val_and_test_are_disjoint():
    check_disjoint_splits(
        resolve_split_file("scared", "val_files.txt"),
        resolve_split_file("scared", "test_files.txt"),
    )


def test_resolve_prefers_an_existing_path_and_lists_shipped_names(tmp_path):
    own = tmp_path / "test_files.txt"
    own.write_text("dataset1/keyframe1 1 l\n")
    assert resolve_split_file("scared", own) == own
    assert resolve_split_file("scared", "test_files.txt").parent == shipped_splits_dir("scared")
    with pytest.raises(
        FileNotFoundError,
        match=r"'nope\.txt' is neither .* shipped scared split .*train_files\.txt",
    ):
        resolve_split_file("scared", "nope.txt")
    with pytest.raises(FileNotFoundError, match="no shipped splits for dataset 'kitti'"):
        shipped_splits_dir("kitti")


def test_read_split_names_file_and_line_of_a_bad_line(tmp_path):
    path = tmp_path / "s.txt"
    path.write_text("a 1 l\r\n\n  b\t2\tl  \nc 3\n")
    with pytest.raises(
        ValueError, match=r"s\.txt:4: expected 3 whitespace-separated fields, got 2"
    ):
        read_split(path, num_fields=3)
    lines = read_split(path)
    assert [(x.fields, x.line_number) for x in lines] == [
        (("a", "1", "l"), 1),
        (("b", "2", "l"), 3),
        (("c", "3"), 4),
    ]
    path.write_text("\n \n")
    with pytest.raises(ValueError, match="has no entries"):
        read_split(path)
