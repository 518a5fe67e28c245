"""Hamlyn loader: rectified layout, 16-bit mm depth, intrinsics files, errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from endosfm3d import batch as keys
from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.data.hamlyn import HamlynDataModule, HamlynDataset, read_hamlyn_intrinsics

HEIGHT, WIDTH = 48, 60


def write_hamlyn_sequence(
    root: Path, name: str, count: int = 4, intrinsics: str | None = None, seed: int = 0
):
    """``name/image01/*.jpg``, ``name/depth01/*.png`` (uint16 mm) and ``intrinsics.txt``."""
    rng = np.random.default_rng(seed)
    (root / name / "image01").mkdir(parents=True)
    (root / name / "depth01").mkdir()
    depths = []
    for i in range(count):
        stem = f"{i:010d}"
        colour = np.full((HEIGHT, WIDTH, 3), 10 * i, np.uint8)
        assert cv2.imwrite(str(root / name / "image01" / f"{stem}.jpg"), colour)
        depth = rng.integers(0, 300, (HEIGHT, WIDTH), dtype=np.uint16)
        assert cv2.imwrite(str(root / name / "depth01" / f"{stem}.png"), depth)
        depths.append(depth)
    text = intrinsics if intrinsics is not None else "100 0 29.5\n0 110 23.5\n0 0 1\n"
    (root / name / "intrinsics.txt").write_text(text)
    return depths


def test_frames_depth_and_K_from_the_intrinsics_file(tmp_path):
    depths = write_hamlyn_sequence(tmp_path, "rectified01")
    ds = HamlynDataset(tmp_path, height=24, width=30, frame_ids=(0, -1, 1), depth_gt_native=True)
    assert len(ds) == 2
    sample = ds[0]
    assert sample[keys.FRAMES][1].mean().item() == pytest.approx(
        0.0, abs=0.02
    )  # frame 0 is the -1 neighbour
    assert sample[keys.FRAMES][0].mean().item() == pytest.approx(10 / 255, abs=0.02)
    np.testing.assert_array_equal(sample[keys.DEPTH_GT][0].numpy(), depths[1].astype(np.float32))
    # OpenCV's integer pixel centres -> continuous coordinates: + 0.5.
    torch.testing.assert_close(
        ds.native_intrinsics(0), torch.tensor([[100, 0, 30.0], [0, 110, 24], [0, 0, 1]])
    )
    torch.testing.assert_close(sample[keys.K][0, :2], torch.tensor([[50, 0, 15.0], [0, 55, 12]]))
    torch.testing.assert_close(sample[keys.K][1, :2], sample[keys.K][0, :2] / 2)


@pytest.mark.parametrize(
    "text",
    [
        "100 0 29.5 0\n0 110 23.5 0\n0 0 1 0\n",
        "100 110 29.5 23.5",
        "100, 0, 29.5, 0, 110, 23.5, 0, 0, 1",
    ],
)
def test_intrinsics_file_variants(tmp_path, text):
    (tmp_path / "intrinsics.txt").write_text(text)
    torch.testing.assert_close(
        read_hamlyn_intrinsics(tmp_path / "intrinsics.txt"),
        torch.tensor([[100, 0, 30.0], [0, 110, 24], [0, 0, 1]]),
    )


def test_bad_intrinsics_file_is_named(tmp_path):
    (tmp_path / "intrinsics.txt").write_text("1 2 3")
    with pytest.raises(DatasetLayoutError, match=r"intrinsics\.txt has 3 numbers"):
        read_hamlyn_intrinsics(tmp_path / "intrinsics.txt")


def test_nested_layout_crop_and_frames_without_depth(tmp_path):
    write_hamlyn_sequence(tmp_path / "rectified14", "rectified14", count=5)
    (tmp_path / "rectified14/rectified14/depth01/0000000002.png").unlink()
    ds = HamlynDataset(tmp_path, frame_ids=(0,), crop=(10, 4, 50, 44), depth_gt_native=True)
    assert len(ds) == 4
    assert ds[0][keys.DEPTH_GT].shape == (1, 40, 40)
    torch.testing.assert_close(ds.native_intrinsics(0)[:2, 2], torch.tensor([20.0, 20.0]))


def test_depth_of_the_wrong_bit_depth_is_named(tmp_path):
    write_hamlyn_sequence(tmp_path, "rectified01", count=2)
    bad = tmp_path / "rectified01/depth01/0000000001.png"
    cv2.imwrite(str(bad), np.zeros((HEIGHT, WIDTH), np.uint8))
    ds = HamlynDataset(tmp_path, frame_ids=(0,))
    with pytest.raises(DatasetLayoutError, match=rf"{bad} should be a single-channel 16-bit PNG"):
        ds[1]


def test_layout_errors_name_what_was_expected(tmp_path):
    (tmp_path / "rectified01" / "color").mkdir(parents=True)
    with pytest.raises(
        DatasetLayoutError, match=r"expected ROOT/rectifiedXX/image01/.*\['rectified01'\]"
    ):
        HamlynDataset(tmp_path)
    write_hamlyn_sequence(tmp_path, "rectified02", count=2)
    (tmp_path / "rectified02/intrinsics.txt").unlink()
    with pytest.raises(DatasetLayoutError, match=r"rectified02 has no intrinsics\.txt"):
        HamlynDataset(tmp_path)
    with pytest.raises(DatasetLayoutError, match=r"sequences \['rectified09'\] not found"):
        HamlynDataset(tmp_path, sequences=["rectified09"])


def test_datamodule_is_a_test_set_unless_told_otherwise(tmp_path):
    write_hamlyn_sequence(tmp_path, "rectified01")
    write_hamlyn_sequence(tmp_path, "rectified02")
    dm = HamlynDataModule(str(tmp_path), height=24, width=30, batch_size=2)
    batch = next(iter(dm.test_dataloader()))
    assert batch[keys.FRAMES].shape == (2, 1, 3, 24, 30) and batch[keys.DEPTH_GT].shape == (
        2,
        1,
        24,
        30,
    )
    assert len(dm.dataset("test")) == 8
    with pytest.raises(ValueError, match="pass train_sequences"):
        dm.dataset("train")
    with pytest.raises(
        ValueError, match=r"validation sequences \['rectified01'\] are in the test split"
    ):
        HamlynDataModule(
            str(tmp_path), val_sequences=["rectified01"], test_sequences=["rectified01"]
        )
    dm = HamlynDataModule(
        str(tmp_path),
        height=24,
        width=30,
        train_sequences=["rectified01"],
        test_sequences=["rectified02"],
    )
    assert len(dm.dataset("train")) == 2 and dm.dataset("train").augment
