"""Bad inputs fail with a message naming the problem and leave no output behind."""

import cv2
import numpy as np
import pytest
import torch
from conftest import FrameLookup, OraclePredictor, compose_reconstruct

from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.recon import FrameSource, ReconstructOptions, reconstruct
from endosfm3d.reconstruct import run


def _listing(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _run(tmp_path, **values):
    overrides = [f"{k}={v}" for k, v in values.items()]
    return run(compose_reconstruct(overrides))


def test_missing_input(tmp_path, tiny_checkpoint):
    with pytest.raises(FileNotFoundError, match="input .*nothing.mp4 does not exist"):
        _run(
            tmp_path,
            input=tmp_path / "nothing.mp4",
            ckpt_path=tiny_checkpoint,
            out=tmp_path / "out",
        )
    assert _listing(tmp_path) == []


def test_unreadable_video(tmp_path, tiny_checkpoint):
    (tmp_path / "broken.mp4").write_bytes(b"this is not a video" * 20)
    with pytest.raises(DatasetLayoutError, match="cannot open video .*broken.mp4"):
        _run(
            tmp_path, input=tmp_path / "broken.mp4", ckpt_path=tiny_checkpoint, out=tmp_path / "out"
        )
    assert _listing(tmp_path) == ["broken.mp4"]


def test_video_with_zero_frames(tmp_path, tiny_checkpoint):
    # an MJPG AVI without frames opens and reports 0 frames (an empty mp4 does not even open)
    writer = cv2.VideoWriter(
        str(tmp_path / "empty.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (80, 64)
    )
    writer.release()
    with pytest.raises(DatasetLayoutError, match="video .*empty.avi has no frames"):
        _run(
            tmp_path, input=tmp_path / "empty.avi", ckpt_path=tiny_checkpoint, out=tmp_path / "out"
        )
    (tmp_path / "frames").mkdir()
    with pytest.raises(DatasetLayoutError, match="no frames .* in .*frames"):
        _run(tmp_path, input=tmp_path / "frames", ckpt_path=tiny_checkpoint, out=tmp_path / "out")
    assert _listing(tmp_path) == ["empty.avi", "frames"]


def test_checkpoint_of_the_wrong_kind(tmp_path, colon_video):
    _, video = colon_video
    torch.save({"state_dict": {}}, tmp_path / "plain.ckpt")
    with pytest.raises(ValueError, match="plain.ckpt is not an endosfm3d training checkpoint"):
        _run(tmp_path, input=video, ckpt_path=tmp_path / "plain.ckpt", out=tmp_path / "out")
    (tmp_path / "text.ckpt").write_text("hello")
    with pytest.raises(ValueError, match="cannot read checkpoint .*text.ckpt"):
        _run(tmp_path, input=video, ckpt_path=tmp_path / "text.ckpt", out=tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="ckpt_path .*missing.ckpt does not exist"):
        _run(tmp_path, input=video, ckpt_path=tmp_path / "missing.ckpt", out=tmp_path / "out")
    assert _listing(tmp_path) == ["plain.ckpt", "text.ckpt"]


def test_existing_output_is_refused_before_any_work(tmp_path, colon_video):
    _, video = colon_video
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("mine")
    # the checkpoint does not exist either: the output check must come first
    with pytest.raises(FileExistsError, match="out=.*out already exists; pass overwrite=true"):
        _run(tmp_path, input=video, ckpt_path=tmp_path / "missing.ckpt", out=tmp_path / "out")
    assert _listing(tmp_path) == ["out", "out/keep.txt"]


def test_output_must_not_contain_the_input(tmp_path, colon_video):
    sequence, video = colon_video
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        cv2.imwrite(str(frames / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="contains .*frames, which the run reads"):
        reconstruct(FrameSource(frames), None, tmp_path, ReconstructOptions(overwrite=True))


class FailingPredictor(OraclePredictor):
    """Fails on the second inference batch, after files have been written."""

    calls = 0

    def depth(self, images):
        self.calls += 1
        if self.calls == 2:
            raise RuntimeError("simulated failure")
        return super().depth(images)


def test_failure_midway_leaves_nothing(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    out = tmp_path / "new" / "nested" / "out"
    options = ReconstructOptions(batch_size=4, progress=False, device="cpu")
    with pytest.raises(RuntimeError, match="simulated failure"):
        reconstruct(source, FailingPredictor(sequence, FrameLookup(source)), out, options)
    assert _listing(tmp_path) == []


def test_overwrite_replaces_the_old_output(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    options = ReconstructOptions(overwrite=True, end=5, progress=False, device="cpu")
    reconstruct(source, OraclePredictor(sequence, FrameLookup(source)), out, options)
    assert not (out / "stale.txt").exists() and (out / "cloud.ply").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_bad_options_are_named(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    predictor = OraclePredictor(sequence, FrameLookup(source))
    with pytest.raises(FileNotFoundError, match="mask='nomask.png' is neither"):
        reconstruct(source, predictor, tmp_path / "o", ReconstructOptions(mask="nomask.png"))
    with pytest.raises(ValueError, match=r"K must be \[fx, fy, cx, cy\]"):
        reconstruct(source, predictor, tmp_path / "o", ReconstructOptions(K=[1.0, 2.0]))
    with pytest.raises(TypeError, match="refine_steps > 0 needs a predictor with refining"):
        reconstruct(source, predictor, tmp_path / "o", ReconstructOptions(refine_steps=5))
    with pytest.raises(ValueError, match="needs at least 2"):
        reconstruct(source, predictor, tmp_path / "o", ReconstructOptions(start=19))
    try:
        import open3d  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="mesh=true needs Open3D"):
            reconstruct(source, predictor, tmp_path / "o", ReconstructOptions(mesh=True))
    assert _listing(tmp_path) == []
