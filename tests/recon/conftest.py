"""Shared fixtures: short synthetic videos on disk and ground-truth ("oracle") predictors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from endosfm3d.data.synthetic.renderer import SequenceConfig, render_sequence
from endosfm3d.geometry import relative_pose
from endosfm3d.recon import FrameSource

FPS = 10.0


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny tensors: intra-op threads only add overhead, and under a concurrent CPU load
    two threads make these ops ~100x slower (the root conftest restores the count)."""
    torch.set_num_threads(1)


def write_video(path: Path, images: torch.Tensor, fps: float = FPS, fourcc: str = "mp4v") -> Path:
    """Write (F, 3, H, W) images in [0, 1] as a video; fail if OpenCV cannot write it."""
    height, width = images.shape[-2:]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} video {path}"
    for image in images:
        writer.write((image.permute(1, 2, 0).numpy()[..., ::-1] * 255.0).round().astype(np.uint8))
    writer.release()
    return path


class FrameLookup:
    """Which frame of a video an image is: the decoded frame closest to it (mean abs diff)."""

    def __init__(self, source: FrameSource):
        self.frames = torch.stack([source[i] for i in range(len(source))])

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        return (images[:, None].cpu() - self.frames[None]).abs().mean((2, 3, 4)).argmin(1)


class OraclePredictor:
    """Ground-truth depth, motion and K of a synthetic sequence behind the Predictor API."""

    predicts_intrinsics = True

    def __init__(self, sequence, lookup: FrameLookup):
        self.sequence, self.lookup = sequence, lookup

    def depth(self, images):
        return self.sequence.depths[self.lookup(images)]

    def motion(self, first, second, K=None):
        i, j = self.lookup(first), self.lookup(second)
        poses = self.sequence.poses
        return relative_pose(poses[j], poses[i]), self.sequence.intrinsics[i]


@pytest.fixture(scope="session")
def colon_video(tmp_path_factory):
    """A 20-frame 64x80 colon sequence and its mp4 (default shading: specular, vignetting)."""
    sequence = render_sequence(
        SequenceConfig(scene="colon", num_frames=20, height=64, width=80, seed=1)
    )
    path = write_video(tmp_path_factory.mktemp("video") / "colon.mp4", sequence.images)
    source = FrameSource(path)
    assert len(source) == 20 and source.native_size == (64, 80) and source.fps == FPS
    return sequence, path


def compose_reconstruct(overrides: list[str]):
    """conf/reconstruct.yaml with ``overrides`` (progress bars off, CPU)."""
    from endosfm3d.train import compose_config

    return compose_config("reconstruct", ["progress=false", "device=cpu", *overrides])


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A randomly initialised ResNet depth + pose-intrinsics model saved as training would."""
    from config_helpers import compose_train
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from endosfm3d.lit_module import CONFIG_KEY

    folder = tmp_path_factory.mktemp("ckpt")
    cfg = compose_train(["model/intrinsics=predicted"], folder)
    torch.manual_seed(0)
    model = instantiate(cfg.model, _convert_="partial")
    config = {key: OmegaConf.to_container(cfg[key], resolve=True) for key in ("model", "data")}
    path = folder / "tiny.ckpt"
    torch.save({"state_dict": model.state_dict(), CONFIG_KEY: config}, path)
    return path
