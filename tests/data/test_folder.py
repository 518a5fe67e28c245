"""Folder / video loader: natural order, lazy bounded video reads, intrinsics, errors."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest
import torch

from endosfm3d import batch as keys
from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.data.folder import FolderDataModule, FolderDataset, VideoFrames

HEIGHT, WIDTH = 48, 64


def _write_frames(folder, names, values):
    folder.mkdir(parents=True, exist_ok=True)
    for name, value in zip(names, values):
        assert cv2.imwrite(str(folder / name), np.full((HEIGHT, WIDTH, 3), value, np.uint8))


def _write_video(path, count=12):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for i in range(count):
        writer.write(np.full((HEIGHT, WIDTH, 3), 20 * i, np.uint8))
    writer.release()


def _level(image):
    return image.mean().item() * 255


def test_frames_are_sorted_naturally(tmp_path):
    names = ["frame10.png", "frame2.png", "frame1.jpg", "frame3.png", "notes.txt"]
    _write_frames(tmp_path, names[:4], [100, 20, 10, 30])
    (tmp_path / "notes.txt").write_text("not a frame")
    ds = FolderDataset(tmp_path, height=24, width=32)
    assert len(ds) == 2  # frames 1, 2, 3, 10: targets 2 and 3
    assert [round(_level(f)) for f in ds[1][keys.FRAMES]] == [30, 20, 100]


def test_default_K_is_a_centred_guess_and_user_K_is_scaled(tmp_path):
    _write_frames(tmp_path, ["a.png", "b.png"], [0, 0])
    guess = FolderDataset(tmp_path, frame_ids=(0,)).native_intrinsics(0)
    torch.testing.assert_close(
        guess, torch.tensor([[0.8 * WIDTH, 0, WIDTH / 2], [0, 0.8 * WIDTH, HEIGHT / 2], [0, 0, 1]])
    )
    pixels = FolderDataset(tmp_path, frame_ids=(0,), intrinsics=(50, 60, 30, 20)).native_intrinsics(
        0
    )
    torch.testing.assert_close(pixels, torch.tensor([[50.0, 0, 30], [0, 60, 20], [0, 0, 1]]))
    normalized = FolderDataset(
        tmp_path,
        height=24,
        width=32,
        frame_ids=(0,),
        intrinsics=(0.5, 1.0, 0.5, 0.5),
        intrinsics_normalized=True,
    )
    torch.testing.assert_close(
        normalized.native_intrinsics(0), torch.tensor([[32.0, 0, 32], [0, 48, 24], [0, 0, 1]])
    )
    torch.testing.assert_close(
        normalized[0][keys.K][0], torch.tensor([[16.0, 0, 16], [0, 24, 12], [0, 0, 1]])
    )


def test_video_frames_are_read_lazily_with_a_bounded_cache(tmp_path):
    _write_video(tmp_path / "clip.avi")
    frames = VideoFrames(tmp_path / "clip.avi", cache_size=3)
    assert len(frames) == 12
    sequential = [_level(frames[i]) for i in range(12)]
    assert len(frames._cache) == 3
    np.testing.assert_allclose(sequential, 20 * np.arange(12), atol=3)
    for i in (9, 2, 7, 0):  # seeks
        assert _level(frames[i]) == pytest.approx(sequential[i], abs=1.0)
    restored = pickle.loads(pickle.dumps(frames))
    assert restored._capture is None and not restored._cache
    assert _level(restored[5]) == pytest.approx(sequential[5], abs=1.0)


def test_datamodule_over_a_video(tmp_path):
    _write_video(tmp_path / "clip.avi")
    dm = FolderDataModule(str(tmp_path / "clip.avi"), height=24, width=32, batch_size=4)
    batch = next(iter(dm.train_dataloader()))
    assert batch[keys.FRAMES].shape == (4, 3, 3, 24, 32) and keys.DEPTH_GT not in batch
    assert len(dm.dataset("train")) == 10 and len(dm.dataset("test")) == 12


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(
        DatasetLayoutError, match=r"missing is neither a folder of frames nor a video"
    ):
        FolderDataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetLayoutError, match=r"no frames \(\.png, \.jpg, \.jpeg\) in .*empty"):
        FolderDataset(tmp_path / "empty")
    (tmp_path / "broken.mp4").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(DatasetLayoutError, match=r"broken\.mp4"):
        FolderDataset(tmp_path / "broken.mp4")
    _write_frames(tmp_path / "two", ["0.png", "1.png"], [0, 0])
    with pytest.raises(
        DatasetLayoutError, match=r"has 2 frames, too few for frame ids \[0, -1, 1, 2\]"
    ):
        FolderDataset(tmp_path / "two", frame_ids=(0, -1, 1, 2))
    (tmp_path / "two" / "1.png").write_bytes(b"corrupt")
    with pytest.raises(DatasetLayoutError, match=r"cannot read image .*two/1\.png"):
        FolderDataset(tmp_path / "two", frame_ids=(0, 1))[0]


def test_a_frame_of_another_size_is_named_by_file_and_position(tmp_path):
    _write_frames(tmp_path, ["frame1.png", "frame2.png", "frame10.png"], [0, 0, 0])
    odd = tmp_path / "frame2.png"
    assert cv2.imwrite(str(odd), np.zeros((HEIGHT // 2, WIDTH, 3), np.uint8))
    dataset = FolderDataset(tmp_path, height=24, width=32)
    with pytest.raises(
        DatasetLayoutError,
        match=(
            rf"frame 1 \({odd}\) is \({HEIGHT // 2}, {WIDTH}\), "
            rf"the first is \({HEIGHT}, {WIDTH}\)"
        ),
    ):
        dataset[0]


def test_the_folder_is_camera_0s_video_for_calibration_rounds(tmp_path):
    _write_video(tmp_path / "clip.avi", count=12)
    datamodule = FolderDataModule(str(tmp_path / "clip.avi"), height=24, width=32)
    (clip,) = datamodule.camera_videos()[0]
    assert clip.shape == (12, 3, 24, 32)
    # consecutive frames in order (the video's grey levels rise by 20 a frame)
    levels = [_level(frame) for frame in clip]
    assert levels == pytest.approx([20 * i for i in range(12)], abs=3)
    # a long video gives its middle
    (middle,) = datamodule.camera_videos(max_frames=4)[0]
    assert [_level(f) for f in middle] == pytest.approx([80, 100, 120, 140], abs=3)
