"""The evaluation protocol end to end on synthetic data, and external predictions."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from config_helpers import CONF_DIR, compose_train
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from endosfm3d.eval import evaluate
from endosfm3d.train import train

REPO = Path(CONF_DIR).parent
DATA = [
    "data.height=64",
    "data.width=80",
    "data.frames_per_sequence=6",
    "data.num_train_sequences=2",
    "data.num_val_sequences=1",
    "data.num_test_sequences=1",
]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    cfg = compose_train(
        ["trainer.max_steps=2", "trainer.limit_val_batches=1", "validate_before_training=false"],
        tmp,
    )
    train(cfg)
    return tmp / "checkpoints" / "last.ckpt", str(tmp / "cache")


def _eval_cfg(overrides, out):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("eval", overrides=overrides)
    with open_dict(cfg):
        cfg.paths.output_dir = str(out)
    return cfg


def test_make_eval_synthetic_end_to_end(checkpoint, tmp_path):
    ckpt, cache = checkpoint
    args = " ".join([*DATA, f"data.cache_dir={cache}", f"hydra.run.dir={tmp_path}/run"])
    env = dict(os.environ, PYTHON=sys.executable)
    result = subprocess.run(
        [
            "make",
            "eval",
            "DATASET=synthetic",
            f"CKPT={ckpt}",
            f"ARGS={args}",
            f"PYTHON={sys.executable}",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert 0 < metrics["depth"]["abs_rel"] < 1 and metrics["depth"]["num_images"] == 4
    ((name, pose),) = metrics["pose"].items()
    assert name.startswith("test0") and pose["num_pairs"] == 5 and np.isfinite(pose["ate_mean"])
    assert "abs_rel | sq_rel | rmse | rmse_log | a1 | a2 | a3" in result.stdout


def test_external_predictions_scored_like_the_model(checkpoint, tmp_path):
    ckpt, cache = checkpoint
    cfg = _eval_cfg(["data=synthetic", *DATA, f"data.cache_dir={cache}"], tmp_path)
    from hydra.utils import instantiate

    dm = instantiate(cfg.data)
    dm.setup("test")
    dataset = dm.dataset("test")
    gt = np.stack([dataset.load_depth(i)[0].numpy() for i in range(len(dataset))])
    np.save(tmp_path / "perfect.npy", gt * 3.0)
    (trajectory,) = dm.trajectories()
    rel = trajectory.gt_relative.clone()
    rel[:, :3, 3] *= 0.5
    np.save(tmp_path / "poses.npy", rel.numpy())
    with open_dict(cfg):
        cfg.ext_depth = str(tmp_path / "perfect.npy")
        cfg.ext_poses = {trajectory.name: str(tmp_path / "poses.npy")}
    results = evaluate(cfg)
    assert results["depth"]["abs_rel"] < 1e-6 and results["depth"]["a1"] == 1.0
    assert results["pose"][trajectory.name]["ate_mean"] < 1e-6
    assert results["pose"][trajectory.name]["rotation_error"] < 1e-6


def test_external_predictions_of_wrong_shape_are_refused(checkpoint, tmp_path):
    _, cache = checkpoint
    np.save(tmp_path / "bad.npy", np.ones((3, 64, 80), np.float32))
    cfg = _eval_cfg(
        ["data=synthetic", *DATA, f"data.cache_dir={cache}", f"ext_depth={tmp_path}/bad.npy"],
        tmp_path,
    )
    with pytest.raises(ValueError, match=r"shape \(3, 64, 80\); expected \(4, H, W\)"):
        evaluate(cfg)
    assert not (tmp_path / "metrics.json").exists()
