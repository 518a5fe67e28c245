"""The evaluation protocol end to end on synthetic data, external predictions, and the
metric names eval, validation and the table share."""

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from config_helpers import CONF_DIR, compose_train
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf, open_dict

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
        [
            "model/intrinsics=predicted",
            "trainer.max_steps=2",
            "trainer.limit_val_batches=1",
            "validate_before_training=false",
        ],
        tmp,
    )
    train(cfg)
    return tmp / "checkpoints" / "last.ckpt", str(tmp / "cache")


# the one spelling of every metric (README, validation, eval, table)
DEPTH_METRICS = {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"}
POSE_METRICS = {"snippet_ate", "snippet_ate_std", "ape_sim3_rmse", "rotation_error"}
# a per-pair head on a fixed-K trajectory: its errors and where its estimate started
INTRINSICS_METRICS = {"fx_err", "fy_err", "cx_err", "cy_err", "fx_err_init", "fy_err_init"}


def _eval_cfg(overrides, out):
    GlobalHydra.instance().clear()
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
    assert 0 < metrics["depth"]["abs_rel"] < 1 and metrics["details"]["depth"]["num_images"] == 4
    ((name, pose),) = metrics["pose"].items()
    assert name.startswith("test0") and metrics["details"]["pose"][name]["num_pairs"] == 5
    assert np.isfinite(pose["snippet_ate"])
    assert "abs_rel | sq_rel | rmse | rmse_log | a1 | a2 | a3" in result.stdout

    # every metric eval writes is one of the canonical names, and the table shows each
    assert set(metrics["depth"]) == DEPTH_METRICS and set(pose) == POSE_METRICS
    assert set(metrics["intrinsics"][name]) == INTRINSICS_METRICS
    done = subprocess.run(
        [sys.executable, "-m", "endosfm3d.table", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    saved = json.loads((tmp_path / "run" / "table.json").read_text())
    ((row,),) = [saved["rows"]]
    shown = dict(row["mean"])
    expected = {
        **metrics["depth"],
        **{f"{name}/{k}": v for k, v in pose.items()},
        **metrics["intrinsics"][name],
    }
    assert set(shown) == set(expected)
    assert shown == pytest.approx(expected, rel=1e-12)
    header = (tmp_path / "run" / "table.md").read_text().splitlines()[0]
    assert "RE (rad)" in header and "fx %" in header and saved["skipped"] == []


def test_external_predictions_scored_like_the_model(checkpoint, tmp_path):
    ckpt, cache = checkpoint
    cfg = _eval_cfg(["data=synthetic", *DATA, f"data.cache_dir={cache}"], tmp_path)
    from hydra.utils import instantiate

    dm = instantiate(cfg.data)
    dm.setup("test")
    dataset = dm.dataset("test")
    gt = np.stack([dataset.load_depth(i)[0].numpy() for i in range(len(dataset))])
    # predictions are dense: where the GT is invalid (0) any positive depth will do
    np.save(tmp_path / "perfect.npy", np.where(gt > 0, gt * 3.0, 1.0))
    (trajectory,) = dm.trajectories()
    rel = trajectory.gt_relative.clone()
    rel[:, :3, 3] *= 0.5
    np.save(tmp_path / "poses.npy", rel.numpy())
    with open_dict(cfg):
        cfg.ext_depth = str(tmp_path / "perfect.npy")
        cfg.ext_poses = {trajectory.name: str(tmp_path / "poses.npy")}
    results = evaluate(cfg)
    assert results["depth"]["abs_rel"] < 1e-6 and results["depth"]["a1"] == 1.0
    assert results["pose"][trajectory.name]["snippet_ate"] < 1e-6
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


def _external_cfg(checkpoint, tmp_path, overrides):
    _, cache = checkpoint
    return _eval_cfg(["data=synthetic", *DATA, f"data.cache_dir={cache}", *overrides], tmp_path)


@pytest.mark.parametrize(
    ("fill", "bad"),
    [(0.0, "0.0"), (-2.0, "-2.0"), (np.nan, "nan"), (np.inf, "inf")],
    ids=["zero", "negative", "nan", "inf"],
)
def test_external_depth_must_be_finite_and_positive_naming_file_and_index(
    checkpoint, tmp_path, fill, bad
):
    depth = np.full((4, 64, 80), 5.0, np.float32)
    depth[2, 10, 7] = fill
    np.save(tmp_path / "theirs.npy", depth)
    cfg = _external_cfg(checkpoint, tmp_path, [f"ext_depth={tmp_path}/theirs.npy"])
    message = rf"theirs.npy: ext_depth \(depth\) value {bad} at index \(2, 10, 7\) \(frame 2\)"
    with pytest.raises(ValueError, match=message):
        evaluate(cfg)
    assert not (tmp_path / "metrics.json").exists()


def test_external_disparities_of_zero_are_refused_too(checkpoint, tmp_path):
    np.save(tmp_path / "disp.npy", np.zeros((4, 64, 80), np.float32))
    cfg = _external_cfg(
        checkpoint, tmp_path, [f"ext_depth={tmp_path}/disp.npy", "ext_depth_kind=disp"]
    )
    with pytest.raises(ValueError, match=r"disp.npy: ext_depth \(disp\) value 0.0 at index"):
        evaluate(cfg)
    assert not (tmp_path / "metrics.json").exists()


def test_unknown_external_depth_kind_is_refused(checkpoint, tmp_path):
    np.save(tmp_path / "d.npy", np.ones((4, 64, 80), np.float32))
    cfg = _external_cfg(
        checkpoint, tmp_path, [f"ext_depth={tmp_path}/d.npy", "ext_depth_kind=disparity"]
    )
    with pytest.raises(ValueError, match=r"ext_depth_kind='disparity'; expected one of"):
        evaluate(cfg)
    assert not (tmp_path / "metrics.json").exists()


def test_external_poses_of_an_unknown_trajectory_are_refused_listing_the_valid_ones(
    checkpoint, tmp_path
):
    np.save(tmp_path / "poses.npy", np.tile(np.eye(4), (5, 1, 1)))
    cfg = _external_cfg(checkpoint, tmp_path, [f"ext_poses.sequence1={tmp_path}/poses.npy"])
    with pytest.raises(
        ValueError, match=r"ext_poses.sequence1=.*no trajectory 'sequence1'.*\['test0_\w+'\]"
    ):
        evaluate(cfg)
    assert not (tmp_path / "metrics.json").exists()


def test_external_poses_with_nan_name_the_file(checkpoint, tmp_path):
    cfg = _external_cfg(checkpoint, tmp_path, [])
    from hydra.utils import instantiate

    dm = instantiate(cfg.data)
    dm.setup("test")
    (trajectory,) = dm.trajectories()
    rel = trajectory.gt_relative.numpy().copy()
    rel[3, 0, 3] = np.nan
    np.save(tmp_path / "poses.npy", rel)
    with open_dict(cfg):
        cfg.ext_poses = {trajectory.name: str(tmp_path / "poses.npy")}
    with pytest.raises(ValueError, match=r"poses.npy: ext_poses.test0_\w+ value nan at index"):
        evaluate(cfg)
    assert not (tmp_path / "metrics.json").exists()


def test_readme_external_prediction_command_composes_as_documented():
    readme = (REPO / "README.md").read_text()
    # the README's eval command with ext_poses (joined across its line continuation)
    command = re.search(r"python -m endosfm3d\.eval [^\n]*ext_depth=[^\n]*\\\n[^\n]*", readme)
    assert command, "README has no external-prediction eval command"
    args = shlex.split(command.group(0).replace("\\\n", " "))
    assert args[:3] == ["python", "-m", "endosfm3d.eval"]
    overrides = args[3:]
    assert any(o.startswith("ext_poses.") for o in overrides)
    cfg = _eval_cfg(overrides, "/tmp/unused")
    for override in overrides:
        key, value = override.split("=", 1)
        if key.startswith(("ext_", "data.")):
            assert str(OmegaConf.select(cfg, key)) == value, key
    # the rest of the config stays strict: a typo is still an error
    with pytest.raises(Exception, match="ext_depht"):
        _eval_cfg(["ext_depht=x.npy"], "/tmp/unused")


def test_a_fixed_K_model_is_scored_with_the_datasets_K(checkpoint, tmp_path):
    """No intrinsics section: the model predicts none, its motion uses the dataset's K."""
    from hydra.utils import instantiate

    from endosfm3d.lit_module import CONFIG_KEY

    _, cache = checkpoint
    train_cfg = compose_train(["model/intrinsics=fixed"], tmp_path / "train")
    model = instantiate(train_cfg.model, _convert_="partial")
    config = {k: OmegaConf.to_container(train_cfg[k], resolve=True) for k in ("model", "data")}
    torch.save({"state_dict": model.state_dict(), CONFIG_KEY: config}, tmp_path / "fixed.ckpt")
    cfg = _external_cfg(checkpoint, tmp_path, [f"ckpt_path={tmp_path / 'fixed.ckpt'}"])
    results = evaluate(cfg)
    ((name, pose),) = results["pose"].items()
    assert set(pose) == POSE_METRICS and all(np.isfinite(v) for v in pose.values())
    assert results["intrinsics"] == {}
