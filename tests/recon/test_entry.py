"""The network path: a tiny random checkpoint through the Hydra entry point and the CLI."""

import json
import os
import subprocess
import sys

import pytest
import torch
from conftest import compose_reconstruct, write_video

from endosfm3d.data.synthetic.renderer import SequenceConfig, render_sequence
from endosfm3d.recon import io
from endosfm3d.recon.output import MARKER
from endosfm3d.reconstruct import run

EXPECTED_FILES = {
    MARKER,
    "cloud.ply",
    "depth",
    "depth_color",
    "frames",
    "intrinsics.json",
    "mask.png",
    "preview.png",
    "reconstruction.json",
    "trajectory_c2w.txt",
    "trajectory_tum.txt",
}


@pytest.fixture(scope="module")
def large_video(tmp_path_factory):
    """A 96x128 video: the checkpoint's input size is 64x80, so frames get resized."""
    sequence = render_sequence(
        SequenceConfig(scene="abdomen", num_frames=8, height=96, width=128, seed=2)
    )
    return write_video(tmp_path_factory.mktemp("large") / "abdomen.mp4", sequence.images)


def test_network_path_end_to_end(tmp_path, large_video, tiny_checkpoint):
    out = tmp_path / "out"
    cfg = compose_reconstruct(
        [
            f"input={large_video}",
            f"ckpt_path={tiny_checkpoint}",
            f"out={out}",
            "refine_steps=2",
            "refine_batch_size=2",
            "trajectory_refine=true",
            "batch_size=3",
        ]
    )
    summary = run(cfg)
    assert {p.name for p in out.iterdir()} == EXPECTED_FILES
    assert len(list((out / "depth").iterdir())) == 8
    assert io.read_depth_png(out / "depth" / "000000.png").shape == (1, 64, 80)
    intrinsics = json.loads((out / "intrinsics.json").read_text())
    assert intrinsics["source"] == "predicted"
    assert intrinsics["input_size"] == [96, 128] and intrinsics["model_size"] == [64, 80]
    assert intrinsics["K"]["fx"] == pytest.approx(intrinsics["K_model"]["fx"] * 1.6, rel=1e-5)
    assert len(intrinsics["per_pair"]) == 7
    assert summary["refinement"]["steps"] == 2
    # automatic voxel: 0.5 % of the median depth of the first batch (up to coarsening)
    assert summary["cloud"]["voxel_size"] > 0 and summary["cloud"]["points"] >= 1
    assert len(summary["trajectory_consistency"]["status"]) == 7
    _, poses = io.read_tum(out / "trajectory_tum.txt")
    assert poses.shape == (8, 4, 4) and torch.isfinite(poses).all()


def test_command_line_writes_only_the_output_folder(tmp_path, colon_video, tiny_checkpoint):
    _, video = colon_video
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "endosfm3d.reconstruct",
            f"input={video}",
            f"ckpt_path={tiny_checkpoint}",
            "out=recon",
            "end=4",
            "K=[60,60,40,32]",
            "progress=false",
            "device=cpu",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert [p.name for p in tmp_path.iterdir()] == ["recon"]
    intrinsics = json.loads((tmp_path / "recon" / "intrinsics.json").read_text())
    assert intrinsics["source"] == "user" and intrinsics["K"] == {
        "fx": 60,
        "fy": 60,
        "cx": 40,
        "cy": 32,
    }


def test_a_fixed_K_checkpoint_moves_with_the_given_K(tmp_path, colon_video):
    from config_helpers import compose_train
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from endosfm3d.lit_module import CONFIG_KEY

    _, video = colon_video
    cfg = compose_train(["model/intrinsics=fixed"], tmp_path / "train")
    torch.manual_seed(0)
    model = instantiate(cfg.model, _convert_="partial")
    config = {key: OmegaConf.to_container(cfg[key], resolve=True) for key in ("model", "data")}
    torch.save({"state_dict": model.state_dict(), CONFIG_KEY: config}, tmp_path / "fixed.ckpt")
    out = tmp_path / "out"
    run(
        compose_reconstruct(
            [
                f"input={video}",
                f"ckpt_path={tmp_path / 'fixed.ckpt'}",
                f"out={out}",
                "end=4",
                "K=[60,60,40,32]",
            ]
        )
    )
    intrinsics = json.loads((out / "intrinsics.json").read_text())
    assert intrinsics["source"] == "user" and intrinsics["per_pair"] == []
    _, poses = io.read_tum(out / "trajectory_tum.txt")
    assert poses.shape == (4, 4, 4) and torch.isfinite(poses).all()
