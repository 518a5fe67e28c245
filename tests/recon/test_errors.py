"""Bad inputs fail with a message naming the problem and leave no output behind."""

from pathlib import Path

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
    with pytest.raises(FileNotFoundError, match="checkpoint .*missing.ckpt does not exist"):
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


def test_overwrite_replaces_an_earlier_reconstruction(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    out = tmp_path / "out"
    predictor = OraclePredictor(sequence, FrameLookup(source))
    reconstruct(source, predictor, out, ReconstructOptions(end=4, progress=False, device="cpu"))
    (out / "stale.txt").write_text("old")
    options = ReconstructOptions(overwrite=True, end=5, progress=False, device="cpu")
    reconstruct(source, predictor, out, options)
    assert not (out / "stale.txt").exists() and (out / "cloud.ply").is_file()
    assert len(list((out / "depth").iterdir())) == 5
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_overwrite_replaces_an_empty_folder(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    (tmp_path / "out").mkdir()
    options = ReconstructOptions(overwrite=True, end=3, progress=False, device="cpu")
    reconstruct(source, OraclePredictor(sequence, FrameLookup(source)), tmp_path / "out", options)
    assert (tmp_path / "out" / "cloud.ply").is_file()


def test_bad_options_are_named(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    predictor = OraclePredictor(sequence, FrameLookup(source))
    with pytest.raises(FileNotFoundError, match="mask='nomask.png' is neither"):
        reconstruct(source, predictor, tmp_path / "o", ReconstructOptions(mask="nomask.png"))
    with pytest.raises(ValueError, match=r"K must be \[fx, fy, cx, cy\]"):
        reconstruct(source, predictor, tmp_path / "o", ReconstructOptions(K=[1.0, 2.0]))
    # the 64x80 video: cx in (0, 80), cy in (0, 64)
    for K, message in [
        ([-60.0, 60.0, 40.0, 32.0], "focal lengths fx, fy must be > 0"),
        ([60.0, 0.0, 40.0, 32.0], "focal lengths fx, fy must be > 0"),
        ([float("nan"), 60.0, 40.0, 32.0], "has a value that is not finite"),
        ([60.0, 60.0, float("inf"), 32.0], "has a value that is not finite"),
        ([60.0, 60.0, 80.0, 32.0], r"principal point \(cx, cy\) = \(80.0, 32.0\) lies outside"),
        ([60.0, 60.0, 40.0, -1.0], "lies outside the 80x64 input frames"),
    ]:
        with pytest.raises(ValueError, match=message):
            reconstruct(source, predictor, tmp_path / "o", ReconstructOptions(K=K))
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


@pytest.mark.parametrize(
    ("K", "message"),
    [
        ("[-60,-60,40,32]", "focal lengths fx, fy must be > 0"),
        ("[nan,60,40,32]", "not finite"),
        ("[0,0,40,32]", "focal lengths fx, fy must be > 0"),
        ("[60,60,400,32]", "principal point"),
    ],
    ids=["negative", "nan", "zero", "outside"],
)
def test_bad_K_on_the_command_line_fails_before_the_checkpoint_is_read(
    tmp_path, colon_video, K, message
):
    _, video = colon_video
    # the checkpoint does not exist: the K check must come first
    with pytest.raises(ValueError, match=message):
        _run(tmp_path, input=video, ckpt_path=tmp_path / "missing.ckpt", out=tmp_path / "o", K=K)
    assert _listing(tmp_path) == []


def test_an_empty_point_cloud_is_an_error_and_writes_nothing(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    # the colon is nearer than 1000 depth units: no pixel is in range
    options = ReconstructOptions(
        end=4, min_depth=1000.0, max_depth=2000.0, progress=False, device="cpu"
    )
    with pytest.raises(ValueError, match=r"fused point cloud of .*colon.mp4 is empty \(0 pixels"):
        reconstruct(source, OraclePredictor(sequence, FrameLookup(source)), tmp_path / "o", options)
    assert _listing(tmp_path) == []


def test_unset_depth_limits_are_the_networks_disp_to_depth_range(tiny_checkpoint):
    from endosfm3d.checkpoint import load_model
    from endosfm3d.geometry import MAX_DEPTH, MIN_DEPTH
    from endosfm3d.recon import NetworkPredictor
    from endosfm3d.recon.pipeline import with_depth_range

    model, _ = load_model(tiny_checkpoint)
    assert NetworkPredictor(model).depth_range == (0.1, 150.0)
    model.max_depth = 80.0
    options = with_depth_range(ReconstructOptions(min_depth=0.5), NetworkPredictor(model))
    assert (options.min_depth, options.max_depth) == (0.5, 80.0)
    # depth divided by its mean lies between the limits' ratios
    model.normalize_depth = True
    assert NetworkPredictor(model).depth_range == pytest.approx((0.1 / 80.0, 80.0 / 0.1))
    # a predictor without a range (ground truth) gets the geometry's default range
    options = with_depth_range(ReconstructOptions(), object())
    assert (options.min_depth, options.max_depth) == (MIN_DEPTH, MAX_DEPTH)


def test_unknown_option_keys_are_errors_naming_them(tmp_path, tiny_checkpoint, colon_video):
    from omegaconf import OmegaConf

    from endosfm3d.reconstruct import options_from_config

    _, video = colon_video
    with pytest.raises(Exception, match="strde"):
        _run(tmp_path, input=video, ckpt_path=tiny_checkpoint, out=tmp_path / "o", strde=2)
    cfg = OmegaConf.create({"input": "v.mp4", "out": "o", "stride": 2, "strde": 3, "Kk": None})
    with pytest.raises(ValueError, match=r"unknown reconstruct option\(s\) \['Kk', 'strde'\]"):
        options_from_config(cfg, None)
    assert options_from_config(OmegaConf.create({"stride": 2}), (8, 8)).stride == 2
    assert _listing(tmp_path) == []


def test_each_default_is_written_once_in_reconstruct_options():
    import dataclasses

    import yaml
    from config_helpers import CONF_DIR

    raw = yaml.safe_load((Path(CONF_DIR) / "reconstruct.yaml").read_text())
    assert set(raw) == {"defaults", "hydra"}
    cfg = compose_reconstruct(["input=v.mp4", "ckpt_path=c.ckpt", "out=o"])
    options = {f.name: f.default for f in dataclasses.fields(ReconstructOptions)}
    options |= {"progress": False, "device": "cpu"}  # set by compose_reconstruct
    del options["size"]
    assert {k: cfg[k] for k in options} == options
    assert set(cfg) == set(options) | {"input", "ckpt_path", "out", "fps"}
