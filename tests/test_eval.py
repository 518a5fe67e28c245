"""The evaluation protocol end to end on synthetic data, external predictions, and the
metric names eval, validation and the table share."""

import json
import math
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


def _untrained_checkpoint(intrinsics: str, tmp_path: Path):
    """An untrained model of ``model/intrinsics=INTRINSICS`` saved as a checkpoint eval loads:
    (the model, the checkpoint's path)."""
    from hydra.utils import instantiate

    from endosfm3d.lit_module import CONFIG_KEY

    train_cfg = compose_train([f"model/intrinsics={intrinsics}"], tmp_path / "train")
    model = instantiate(train_cfg.model, _convert_="partial")
    config = {k: OmegaConf.to_container(train_cfg[k], resolve=True) for k in ("model", "data")}
    path = tmp_path / f"{intrinsics}.ckpt"
    torch.save({"state_dict": model.state_dict(), CONFIG_KEY: config}, path)
    return model, path


def test_a_fixed_K_model_is_scored_with_the_datasets_K(checkpoint, tmp_path):
    """No intrinsics section: the model predicts none, its motion uses the dataset's K."""
    _, path = _untrained_checkpoint("fixed", tmp_path)
    cfg = _external_cfg(checkpoint, tmp_path, [f"ckpt_path={path}"])
    results = evaluate(cfg)
    ((name, pose),) = results["pose"].items()
    assert set(pose) == POSE_METRICS and all(np.isfinite(v) for v in pose.values())
    assert results["intrinsics"] == {}


def _global_model_and_trajectory(tmp_path):
    from hydra.utils import instantiate

    cfg = compose_train(["model/intrinsics=global"], tmp_path)
    torch.manual_seed(0)
    model = instantiate(cfg.model, _convert_="partial").eval()
    datamodule = instantiate(cfg.data)
    datamodule.setup("test")
    return model, next(iter(datamodule.trajectories()))


def test_the_trajectory_s_intrinsics_turn_image_unit_motion_into_metric_motion(tmp_path):
    """eval.trajectory_intrinsics: the model's own K for an unseen video is its camera's
    prior; given that K for every frame the trajectory is the same, and given twice the focal
    the pitch, yaw, t_x and t_y of every pair halve while roll and t_z stay."""
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    from endosfm3d.eval import predict_trajectory
    from endosfm3d.geometry import invert_pose

    model, trajectory = _global_model_and_trajectory(tmp_path)
    assert model.pose.motion_in_image_units
    count = len(trajectory.dataset)
    height, width = trajectory.dataset.height, trajectory.dataset.width
    with torch.no_grad():
        prior = model.camera(height, width).expand(count, 3, 3).clone()
        own, _ = predict_trajectory(model, trajectory)
        given, K_used = predict_trajectory(model, trajectory, K_frames=prior)
        longer = prior.clone()
        longer[:, :2, :2] *= 2
        halved, _ = predict_trajectory(model, trajectory, K_frames=longer)
    assert torch.allclose(given, own, atol=1e-6) and torch.allclose(K_used, prior)
    assert model.intrinsics == "global"
    T_own, T_halved = invert_pose(own), invert_pose(halved)
    rotation_own = rotation_matrix_to_axis_angle(T_own[:, :3, :3])
    rotation_halved = rotation_matrix_to_axis_angle(T_halved[:, :3, :3])
    half = torch.tensor([0.5, 0.5, 1.0])
    assert float(rotation_own[:, :2].abs().min()) > 0
    assert torch.allclose(rotation_halved, rotation_own * half, rtol=1e-3, atol=1e-7)
    assert torch.allclose(T_halved[:, :3, 3], T_own[:, :3, 3] * half, rtol=1e-4, atol=1e-7)


def test_a_trajectory_with_too_few_intrinsics_is_refused(tmp_path):
    from endosfm3d.eval import predict_trajectory

    model, trajectory = _global_model_and_trajectory(tmp_path)
    K = model.camera(64, 80).detach().expand(2, 3, 3)
    with pytest.raises(ValueError, match=rf"trajectory {trajectory.name}: 2 intrinsics for 5"):
        predict_trajectory(model, trajectory, K_frames=K)


def test_trajectory_frames_give_every_frame_of_a_zooming_video_its_own_K(tmp_path):
    """Also the last frame, which is no pair's target: its K is its own, not its
    predecessor's (a zooming camera's focal changes every frame)."""
    from endosfm3d.data.synthetic import SyntheticDataModule
    from endosfm3d.data.synthetic.storage import INTRINSICS_FILE, ensure_sequence, read_intrinsics
    from endosfm3d.eval import trajectory_frames
    from endosfm3d.geometry import scale_intrinsics

    module = SyntheticDataModule(
        scenes=["colon"], num_train_sequences=1, num_val_sequences=1, num_test_sequences=1,
        frames_per_sequence=6, height=16, width=20, intrinsics="zoom", cache_dir=str(tmp_path),
    )  # fmt: skip
    module.setup("test")
    (trajectory,) = module.trajectories()
    frames, K = trajectory_frames(trajectory)
    (config,) = module.sequence_configs("test")
    native = read_intrinsics(ensure_sequence(config, str(tmp_path)) / INTRINSICS_FILE).float()
    expected = scale_intrinsics(native, 20 / config.width, 16 / config.height)
    assert frames.shape == (6, 3, 16, 20) and K.shape == (6, 3, 3)
    torch.testing.assert_close(K, expected)
    assert float((K[-1, 0, 0] / K[-2, 0, 0]).log().abs()) > 1e-4


def test_a_learnable_camera_is_not_scored_without_its_test_time_calibration(tmp_path):
    """The intrinsics of a learnable camera are its calibration on the trajectory, the same
    fit its poses were scored at: without one, scoring refuses instead of fitting again."""
    from endosfm3d.eval import evaluate_intrinsics, trajectory_frames

    model, trajectory = _global_model_and_trajectory(tmp_path)
    views = trajectory_frames(trajectory, torch.device("cpu"))
    ev = OmegaConf.create({"rescale_focal": False})
    with pytest.raises(ValueError, match=rf"trajectory '{trajectory.name}'.*calibration"):
        evaluate_intrinsics(model, trajectory, None, ev, views, None)


def test_trajectory_intrinsics_truth_keeps_a_plain_pose_net_s_motion_and_scores_its_head(
    checkpoint, tmp_path
):
    """The checkpoint's pose net is not in image units: its motion does not depend on K, so
    the truth changes no pose, and the head is still scored on its own K, not the truth."""
    ckpt, _ = checkpoint
    own = evaluate(_external_cfg(checkpoint, tmp_path / "own", [f"ckpt_path={ckpt}"]))
    truth = evaluate(
        _external_cfg(
            checkpoint,
            tmp_path / "truth",
            [f"ckpt_path={ckpt}", "eval.trajectory_intrinsics=truth"],
        )
    )
    assert truth["details"]["pose_intrinsics"] == "truth"
    assert own["details"]["pose_intrinsics"] == "model"
    assert truth["pose"] == own["pose"]
    assert truth["intrinsics"] == own["intrinsics"]
    ((name, intrinsics),) = truth["intrinsics"].items()
    assert intrinsics["fx_err"] > 1.0


@pytest.mark.parametrize(
    ("choice", "message"),
    [
        ("oracle", r"eval.trajectory_intrinsics='oracle'; expected one of"),
        ("calibrated", r"trajectory_intrinsics=calibrated needs a learnable camera.*'predicted'"),
    ],
)
def test_an_unusable_trajectory_intrinsics_is_refused_before_any_scoring(
    checkpoint, tmp_path, choice, message
):
    ckpt, _ = checkpoint
    cfg = _external_cfg(
        checkpoint, tmp_path, [f"ckpt_path={ckpt}", f"eval.trajectory_intrinsics={choice}"]
    )
    with pytest.raises(ValueError, match=message):
        evaluate(cfg)
    assert not (tmp_path / "metrics.json").exists()


def test_eval_calibration_method_tracks_scores_the_track_fit(checkpoint, tmp_path):
    """eval.calibration.method=tracks: a learnable camera's test-time calibration is the
    feature-track fit on the depth network's depth, the one calibrate_from_tracks gives on the
    same frames with the same zoom knots, principal point and aspect (the tolerance its own, no
    frame pairs to spread); an unknown method is refused with the key before any scoring,
    whatever the model."""
    from hydra.utils import instantiate

    from endosfm3d.eval import trajectory_frames
    from endosfm3d.track_calibration import calibrate_from_tracks

    torch.manual_seed(0)
    model, path = _untrained_checkpoint("global", tmp_path)
    overrides = [f"ckpt_path={path}", "eval.calibration.initial_focal=0.6"]
    tracks = [
        "eval.calibration.method=tracks",
        "eval.calibration.zoom_knots=2",
        "eval.calibration.fit_principal_point=true",
        "eval.calibration.fit_aspect=true",
    ]
    results = evaluate(_external_cfg(checkpoint, tmp_path / "tracks", [*overrides, *tracks]))
    ((name, info),) = results["details"]["intrinsics"].items()
    assert info["calibration"]["method"].startswith("feature tracks")
    model.eval()
    datamodule = instantiate(_external_cfg(checkpoint, tmp_path, []).data)
    datamodule.setup("test")
    (trajectory,) = datamodule.trajectories()
    frames, _ = trajectory_frames(trajectory, torch.device("cpu"))
    with torch.no_grad():
        depths = model.predict_depth(frames)[1][0]
    direct = calibrate_from_tracks(
        frames,
        depths,
        0.6 * frames.shape[-1],
        zoom_knots=2,
        fit_principal_point=True,
        fit_aspect=True,
    )
    assert info["calibration"]["principal_point_fitted"] and info["calibration"]["aspect_fitted"]
    assert info["calibration"]["K"]["fy"] == pytest.approx(float(direct.K[1, 1]), rel=1e-5)
    assert info["calibration"]["K"]["fy"] != pytest.approx(direct.focal, rel=1e-4)  # not square
    assert info["calibration"]["K"]["cx"] == pytest.approx(float(direct.K[0, 2]), rel=1e-5)
    assert info["calibration"]["K"]["cy"] == pytest.approx(float(direct.K[1, 2]), rel=1e-5)
    assert info["calibration"]["K"]["cx"] != pytest.approx(40.0, abs=1e-4)  # moved off centre
    assert info["calibration"]["focal"] == pytest.approx(direct.focal, rel=1e-6)
    assert info["calibration"]["focal_per_frame"] == pytest.approx(
        direct.focal_per_frame.tolist(), rel=1e-6
    )
    metrics = results["intrinsics"][name]
    assert metrics["focal_tolerance"] == pytest.approx(direct.focal_tolerance, rel=1e-6)
    assert math.isnan(metrics["focal_pair_spread"])
    # refused up front, also for a model without a learnable camera
    fixed_ckpt, _ = checkpoint
    for ckpt in (path, fixed_ckpt):
        bad = [f"ckpt_path={ckpt}", "eval.calibration.method=bundle"]
        with pytest.raises(ValueError, match="eval.calibration.method='bundle'"):
            evaluate(_external_cfg(checkpoint, tmp_path / "bad", bad))
        assert not (tmp_path / "bad" / "metrics.json").exists()


def test_trajectory_intrinsics_calibrated_scores_the_trajectory_at_the_reported_focal(
    checkpoint, tmp_path
):
    """With a learnable camera, the trajectory is predicted at the per-frame focal length that
    metrics.json reports for the test-time calibration, not at the camera's prior."""
    from hydra.utils import instantiate

    from endosfm3d.eval import predict_trajectory
    from endosfm3d.metrics import PoseMetrics

    torch.manual_seed(0)
    model, path = _untrained_checkpoint("global", tmp_path)
    overrides = [f"ckpt_path={path}", "eval.calibration.initial_focal=0.6"]
    own = evaluate(_external_cfg(checkpoint, tmp_path / "own", overrides))
    calibrated = evaluate(
        _external_cfg(
            checkpoint, tmp_path / "cal", [*overrides, "eval.trajectory_intrinsics=calibrated"]
        )
    )
    ((name, info),) = calibrated["details"]["intrinsics"].items()
    assert calibrated["intrinsics"] == own["intrinsics"]
    focal = torch.tensor(info["calibration"]["focal_per_frame"])
    prior = float(model.camera(64, 80)[0, 0, 0])
    assert float((focal / prior - 1).abs().max()) > 0.01
    # the trajectory again, at the reported focal length
    model.eval()
    datamodule = instantiate(_external_cfg(checkpoint, tmp_path, []).data)
    datamodule.setup("test")
    (trajectory,) = datamodule.trajectories()
    # at the fit's aspect fy / fx and principal point (the tracks fit the aspect)
    fitted = info["calibration"]["K"]
    K = model.camera(64, 80).detach().expand(len(focal), 3, 3).clone()
    K[:, 0, 0], K[:, 1, 1] = focal, focal * (fitted["fy"] / fitted["fx"])
    K[:, 0, 2], K[:, 1, 2] = fitted["cx"], fitted["cy"]
    rel, _ = predict_trajectory(model, trajectory, K_frames=K)
    metric = PoseMetrics(snippet_length=5)
    metric.update(rel, trajectory.gt_relative)
    expected = float(metric.compute()["snippet_ate"])
    assert calibrated["pose"][name]["snippet_ate"] == pytest.approx(expected, rel=1e-5)
    assert own["pose"][name]["snippet_ate"] != pytest.approx(expected, rel=1e-5)
