"""Evaluation entry point: ``python -m endosfm3d.eval ckpt_path=CKPT [data=NAME data.root=...]``.

Runs the full protocol of a dataset's test split and writes ``metrics.json``:

* depth: ``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``a1``, ``a2``, ``a3`` of the
  disparity resized to the GT resolution, depth = 1 / disp, the GT range mask of the data
  config (``data.min_depth``, ``data.max_depth``), per-image alignment (median by default),
  errors per image then averaged: the protocol of Monodepth2's ``evaluate_depth.py``, which
  AF-SfMLearner and its successors keep;
* pose, for every test trajectory the data module offers: ``snippet_ate`` and
  ``snippet_ate_std`` (the 5-frame snippet ATE, mean and population std over snippets),
  ``ape_sim3_rmse`` (the full-trajectory Sim(3)-aligned APE RMSE, what the reference code
  calls ATE) and ``rotation_error`` (mean residual rotation angle of the relative poses, in
  radians);
* intrinsics, when the model predicts them: ``fx_err``, ``fy_err``, ``cx_err``, ``cy_err``,
  the % error of the per-trajectory median estimate against the GT K.

``metrics.json`` holds exactly these metrics in ``depth``, ``pose.<trajectory>`` and
``intrinsics.<trajectory>`` (the names validation logs and ``endosfm3d.table`` shows), and
counts, alignment scales and the K estimates under ``details``.

Without ``data=...`` the checkpoint's own data config is used. External predictions of any
method can be scored the same way: ``ext_depth=FILE.npy|npz`` ((N, H, W) depths, or
disparities with ``ext_depth_kind=disp``; every value finite and > 0) and
``ext_poses.NAME=FILE`` ((N - 1, 4, 4) relative poses in the ``gt_relative`` convention of
:class:`endosfm3d.data.base.Trajectory`, for a test trajectory called NAME).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import hydra
import numpy as np
import torch
from hydra.core.config_store import ConfigStore
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from endosfm3d import batch as keys
from endosfm3d.checkpoint import check_targets, load_model
from endosfm3d.data.base import Trajectory, resize_image
from endosfm3d.geometry import invert_pose, make_intrinsics
from endosfm3d.lit_module import SfMLitModule
from endosfm3d.metrics import (
    DEPTH_COLUMNS,
    FOCAL_COLUMNS,
    INTRINSICS_COLUMNS,
    POSE_COLUMNS,
    DepthMetrics,
    PoseMetrics,
    focal_tracking,
    intrinsics_dict,
    intrinsics_error,
    intrinsics_parameters,
    pred_disp_to_gt_depth,
)
from endosfm3d.progress import progress_bar
from endosfm3d.train import CONFIG_DIR, write_metrics

if TYPE_CHECKING:
    from endosfm3d.calibration import VideoCalibration
    from endosfm3d.track_calibration import TrackCalibration

log = logging.getLogger(__name__)

EXT_DEPTH_KINDS = ("depth", "disp")
# frames per block when scanning an external prediction file
_SCAN_FRAMES = 16


def _eval_schema() -> DictConfig:
    """Base of conf/eval.yaml: ``ext_poses`` takes new keys, so the command line's
    ``ext_poses.NAME=FILE`` works without Hydra's ``+`` (the rest of the config is strict)."""
    node = OmegaConf.create({"ext_poses": {}})
    OmegaConf.set_struct(node.ext_poses, False)
    return node


ConfigStore.instance().store(name="eval_schema", node=_eval_schema())


def load_array(path: str | Path) -> np.ndarray:
    """An array from ``.npy`` or ``.npz`` (key ``data``, or its only member); never unpickled."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"predictions file {path} does not exist")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as f:
                key = "data" if "data" in f.files else (f.files[0] if len(f.files) == 1 else None)
                if key is None:
                    raise KeyError(f"{path} has members {f.files}; expected 'data'")
                return f[key]
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:
        raise ValueError(
            f"cannot read predictions file {path} as a .npy / .npz array: {error}"
        ) from None


def check_values(array: np.ndarray, path, what: str, positive: bool) -> None:
    """Refuse NaN, infinite (and, if ``positive``, non-positive) values before any use.

    Raises:
        ValueError: naming ``path``, the first bad index (frame first) and its value.
    """
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise ValueError(f"{path}: {what} must be a real numeric array, got dtype {array.dtype}")
    for start in range(0, max(len(array), 1), _SCAN_FRAMES):
        block = np.asarray(array[start : start + _SCAN_FRAMES])
        good = np.isfinite(block)
        if positive:
            good &= block > 0
        if not good.all():
            index = np.unravel_index(np.argmin(good), block.shape)
            value = block[index]
            frame, rest = start + int(index[0]), tuple(int(i) for i in index[1:])
            need = "finite and > 0" if positive else "finite"
            raise ValueError(
                f"{path}: {what} value {value} at index {(frame, *rest)} (frame {frame}); "
                f"every value must be {need}"
            )


@torch.no_grad()
def evaluate_depth(
    dataset,
    metric: DepthMetrics,
    model: SfMLitModule | None = None,
    external=None,
    external_kind: str = "depth",
    batch_size: int = 4,
    device="cpu",
) -> dict[str, float]:
    """Score the depth of every test sample against its native-resolution GT.

    Args:
        dataset: test dataset; ``dataset.load_depth(i)`` gives the native GT.
        metric: configured :class:`DepthMetrics`.
        model: the network to evaluate, or None with ``external``.
        external: (N, H, W) predicted depths or disparities, one per test sample, finite and
            > 0 (:func:`check_values`).
        external_kind: "depth" or "disp".
    """
    if external_kind not in EXT_DEPTH_KINDS:
        raise ValueError(f"ext_depth_kind={external_kind!r}; expected one of {EXT_DEPTH_KINDS}")
    n = len(dataset)
    if external is not None and (external.ndim != 3 or len(external) != n):
        raise ValueError(
            f"external predictions have shape {tuple(external.shape)}; expected ({n}, H, W), "
            "one map per line of the test split"
        )
    loader = DataLoader(range(n), batch_size=batch_size)
    for indices in progress_bar(loader, desc="depth", unit="batch", leave=False):
        indices = indices.tolist()
        gts = [dataset.load_depth(i) for i in indices]
        if any(g is None for g in gts):
            raise ValueError(
                f"test sample {indices} has no GT depth; cannot run the depth protocol"
            )
        if external is None:
            # only the target frame: a full sample would read the GT depth a second time
            images = torch.stack(
                [
                    resize_image(dataset.load_color(i, 0), dataset.height, dataset.width)
                    for i in indices
                ]
            ).to(device)
            disp = 1.0 / model.predict_depth(images)[1][0]
        else:
            maps = torch.tensor(
                np.array(external[indices[0] : indices[-1] + 1]), dtype=torch.float32
            )
            disp = maps if external_kind == "disp" else 1.0 / maps
            disp = disp[:, None].to(device)
        for b, gt in enumerate(gts):
            pred = pred_disp_to_gt_depth(disp[b : b + 1], tuple(gt.shape[-2:]))
            metric.update(pred.cpu(), gt[None].float())
    return {k: float(v) for k, v in metric.compute().items()}


@contextmanager
def warping_with(model: SfMLitModule, K_frames: torch.Tensor | None) -> Iterator[None]:
    """Inside, the model takes the K it is given (``predict_motion(K=...)``), not its camera's
    or its head's, when ``K_frames`` is not None."""
    intrinsics = model.intrinsics
    if K_frames is not None:
        model.intrinsics = "fixed"
    try:
        yield
    finally:
        model.intrinsics = intrinsics


@torch.no_grad()
def predict_trajectory(
    model: SfMLitModule,
    trajectory: Trajectory,
    batch_size: int = 8,
    device="cpu",
    K_frames: torch.Tensor | None = None,
):
    """Relative poses ``rel[k]`` (pose of frame k + 1 in frame k) and per-pair K: the
    intrinsics head's prediction with ``intrinsics=predicted``, else the K the motion was made
    metric with.

    The net sees each pair in temporal order (frame k, frame k + 1), as in training, with the
    dataset's K of frame k where the model does not predict K (as in training).

    Args:
        K_frames: (N, 3, 3) the K of every frame to turn the pose net's motion into metric
            motion with (``eval.trajectory_intrinsics``: the test-time calibration's, or the
            truth), instead of the model's own (its camera for an unseen video, or its head).
    """
    count = len(trajectory.dataset)
    if K_frames is not None and len(K_frames) < count:
        raise ValueError(
            f"trajectory {trajectory.name}: {len(K_frames)} intrinsics for {count} frame pairs"
        )
    rels, Ks = [], []
    loader = DataLoader(trajectory.dataset, batch_size=batch_size)
    first = 0
    predicts_K = model.intrinsics == "predicted"
    with warping_with(model, K_frames):
        for sample in progress_bar(
            loader, desc=f"pose {trajectory.name}", unit="batch", leave=False
        ):
            frames = sample[keys.FRAMES].to(device)
            K = sample[keys.K][:, 0]
            if K_frames is not None:
                K = K_frames[first : first + len(frames)]
            first += len(frames)
            (pair,) = model.predict_motions(frames[:, 0], [frames[:, 1]], [1], K.to(device))
            rels.append(invert_pose(pair.T_source_from_target).cpu())
            Ks.append((pair.K_head if predicts_K else pair.K_target).cpu())
    return torch.cat(rels), torch.cat(Ks)


def trajectory_frames(trajectory: Trajectory, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """The frames (N, 3, H, W) of a trajectory at the dataset's size and their true K (N, 3, 3).

    The trajectory's dataset holds its consecutive pairs (frame k, k + 1), k < N - 1.
    """
    dataset = trajectory.dataset
    # one read of every pair (test datasets do not augment): each pair's first frame, and the
    # last frame, no pair's first: the last pair's source
    pairs = [dataset[i] for i in range(len(dataset))]
    frames, K = (
        torch.stack([pair[key][0] for pair in pairs] + [pairs[-1][key][1]])
        for key in (keys.FRAMES, keys.K_FRAMES)
    )
    return frames.to(device), K


def _track_fit(frames: torch.Tensor, depths: torch.Tensor, start: float, ev: DictConfig):
    """The feature-track fit of ``eval.calibration``'s options from f / W ``start``."""
    from endosfm3d.calibration import check_flag
    from endosfm3d.track_calibration import calibrate_from_tracks

    return calibrate_from_tracks(
        frames,
        depths,
        start * frames.shape[-1],
        zoom_knots=ev.calibration.get("zoom_knots", 0),
        fit_principal_point=check_flag(
            ev.calibration.get("fit_principal_point", False),
            "eval.calibration.fit_principal_point",
        ),
        fit_aspect=check_flag(
            ev.calibration.get("fit_aspect", True), "eval.calibration.fit_aspect"
        ),
    )


def calibrate_trajectory(
    model: SfMLitModule, frames: torch.Tensor, ev: DictConfig, name: str = "the trajectory"
) -> tuple[VideoCalibration | TrackCalibration, float]:
    """The test-time calibration of a learnable camera on one trajectory's frames
    (:func:`trajectory_frames`), networks frozen, and where it started (f / W,
    ``eval.calibration.initial_focal``).

    ``eval.calibration.method``: ``tracks`` (the default,
    :func:`endosfm3d.track_calibration.calibrate_from_tracks` on the depth network's depth;
    a trajectory with too little texture for it falls back to the frame pairs, with a
    warning, its result's ``method`` saying which) or ``photometric``
    (:func:`endosfm3d.calibration.calibrate_video`, frame pairs)."""
    from endosfm3d.calibration import (
        EVAL_CALIBRATION_METHOD,
        MOTION_REFINEMENT,
        TEST_TIME_UNEXPLAINED_FRACTION,
        calibrate_video,
        check_flag,
        check_passes,
        check_unexplained_fraction,
        frame_depths,
        parse_gaps,
        starting_focal,
    )

    start = starting_focal(model, ev.calibration.initial_focal, "eval.calibration.initial_focal")
    method = ev.calibration.get("method", EVAL_CALIBRATION_METHOD)
    check_calibration_method(method)
    if method == "tracks":
        from endosfm3d.track_calibration import TooFewTracks

        depths = frame_depths(model, frames, ev.batch_size)
        try:
            return _track_fit(frames, depths, start, ev), start
        except TooFewTracks as error:
            # the frame pairs need no texture to follow: the fit falls back to them (its
            # result's method says so in metrics.json)
            log.warning("%s: %s; calibrated on its frame pairs instead", name, error)
    gaps = parse_gaps(ev.calibration.get("gaps"), "eval.calibration.gaps")

    unexplained = check_unexplained_fraction(
        ev.calibration.get("unexplained_fraction", TEST_TIME_UNEXPLAINED_FRACTION),
        "eval.calibration.unexplained_fraction",
    )
    flags = {
        key: check_flag(ev.calibration.get(key, False), f"eval.calibration.{key}")
        for key in (
            "fit_depth_contrast",
            "compose_motion",
            "refine_motion",
            "zoom_flow_compensation",
        )
    }
    fit = calibrate_video(
        model,
        frames,
        start,
        gaps=gaps,
        zoom_knots=ev.calibration.get("zoom_knots", 0),
        fit_depth_contrast=flags["fit_depth_contrast"],
        compose_motion=flags["compose_motion"],
        unexplained_fraction=unexplained,
        refinement=MOTION_REFINEMENT if flags["refine_motion"] else None,
        zoom_flow_compensation=flags["zoom_flow_compensation"],
        passes=check_passes(ev.calibration.get("passes", 1), "eval.calibration.passes"),
    )
    return fit, start


def calibrated_intrinsics(fit: VideoCalibration | TrackCalibration) -> torch.Tensor:
    """(N, 3, 3) the K of every frame of a calibrated video: the fitted K with its per-frame
    focal length (the zoom head's relative zoom integrated along the video, with
    ``eval.calibration.zoom_knots`` the fitted profile; a track fit's zoom profile, or its one
    focal), aspect kept."""
    K_frames = fit.K.expand(len(fit.focal_per_frame), 3, 3).clone()
    fx, fy = intrinsics_parameters(fit.K)[:2]
    K_frames[:, 0, 0] = fit.focal_per_frame
    K_frames[:, 1, 1] = fit.focal_per_frame * (fy / fx)
    return K_frames


def evaluate_intrinsics(
    model: SfMLitModule,
    trajectory: Trajectory,
    K_pred: torch.Tensor,
    ev: DictConfig,
    views: tuple[torch.Tensor, torch.Tensor],
    calibration: tuple[VideoCalibration | TrackCalibration, float] | None = None,
) -> tuple[dict[str, float], dict]:
    """The intrinsics metrics of one test trajectory, for a model that estimates K.

    A per-pair head (``intrinsics=predicted``) is scored on its predictions for the
    trajectory's pairs; a learnable camera (``intrinsics=global``) is scored on its
    calibration on the trajectory itself with the networks frozen (``calibration``, from
    :func:`calibrate_trajectory`: :func:`endosfm3d.calibration.calibrate_video`, or the
    feature-track fit with ``eval.calibration.method=tracks``, from
    ``eval.calibration.initial_focal``), as a new video would be.

    Returns:
        metrics: on a trajectory with one true K, ``fx_err`` .. ``cy_err`` (% error of the
        estimate: the head's median, or the calibrated K) and ``fx_err_init``, ``fy_err_init``
        (% error of where the estimate started: the head's initial prediction, or the
        calibration's start); on a zooming trajectory, ``fx_corr``, ``fy_corr`` (Pearson r
        of the per-frame focal with the truth) and ``fx_err``, ``fy_err`` (mean per-frame %
        error). A calibrated camera adds ``focal_tolerance`` (%, see
        :func:`endosfm3d.calibration.focal_identifiability`; a track fit's own) and
        ``focal_pair_spread`` (%, how far the frame pairs' own focal lengths disagree, see
        :meth:`endosfm3d.calibration.IdentifiabilityReport.with_pair_fits`; NaN for a track
        fit).
        details: the estimate, the truth and the calibration's report.

    Args:
        views: the trajectory's :func:`trajectory_frames` (its frames and true K).
        calibration: with a learnable camera, the trajectory's :func:`calibrate_trajectory`
            (required: the trajectory's poses are scored at the same fit).
    """
    frames, K_true = views
    height, width = frames.shape[-2:]
    info: dict = {"units": "K in pixels of the network input; errors in %"}
    if model.intrinsics == "global":
        if calibration is None:
            raise ValueError(
                f"trajectory {trajectory.name!r}: a learnable camera is scored on its test-time "
                "calibration; pass calibrate_trajectory's result"
            )
        fit, start = calibration
        info["calibration"] = fit.to_dict()
        K_frames = calibrated_intrinsics(fit)
        K_estimate = fit.K
        K_start = make_intrinsics(
            *(torch.tensor(v) for v in (start * width, start * width, width / 2, height / 2))
        )
        # a track fit has its own tolerance and no frame pairs to disagree
        report = getattr(fit, "identifiability", None)
        metrics = {
            "focal_tolerance": fit.focal_tolerance if report is None else report.focal_tolerance,
            "focal_pair_spread": math.nan if report is None else report.pair_spread,
        }
    else:
        K_frames = torch.cat([K_pred, K_pred[-1:]])
        K_estimate = make_intrinsics(
            *torch.quantile(intrinsics_parameters(K_pred.double()), 0.5, dim=0).float()
        )
        focal = model.pose.initial_focal
        K_start = make_intrinsics(
            *(torch.tensor(v) for v in (focal * width, focal * height, width / 2, height / 2))
        )
        metrics = {}
    if trajectory.K is not None:
        K_gt = trajectory.K.to(K_estimate)
        errors = intrinsics_error(K_estimate, K_gt, ev.rescale_focal)
        metrics |= {f"{k}_err": float(errors[k]) for k in INTRINSICS_COLUMNS}
        start_errors = intrinsics_error(K_start.to(K_gt), K_gt)
        metrics |= {f"{k}_err_init": float(start_errors[k]) for k in FOCAL_COLUMNS}
        info["estimate"] = intrinsics_dict(K_estimate)
        info["gt"] = intrinsics_dict(K_gt)
    else:
        metrics |= focal_tracking(K_frames.to(K_true), K_true)
        info["focal_per_frame"] = intrinsics_parameters(K_frames)[:, 0].tolist()
        info["gt_focal_per_frame"] = intrinsics_parameters(K_true)[:, 0].tolist()
    return {k: float(v) for k, v in metrics.items()}, info


def load_external_poses(ext_poses, trajectories: list[Trajectory]) -> dict[str, torch.Tensor]:
    """The ``ext_poses.NAME=FILE`` relative poses by trajectory, checked before any scoring.

    Raises:
        ValueError: a NAME that is no test trajectory (the message lists the valid ones), a
            file of the wrong shape, or with NaN / infinite values.
    """
    by_name = {t.name: t for t in trajectories}
    poses = {}
    for name, path in (ext_poses or {}).items():
        if name not in by_name:
            raise ValueError(
                f"ext_poses.{name}={path}: the test split has no trajectory {name!r}; "
                f"its trajectories are {sorted(by_name)}"
            )
        rel = np.array(load_array(path))
        expected = tuple(by_name[name].gt_relative.shape)
        if rel.shape != expected:
            raise ValueError(
                f"{path}: shape {tuple(rel.shape)}, expected {expected} for trajectory {name} "
                "(relative poses T_k_from_k+1, one per consecutive frame pair)"
            )
        check_values(rel, path, f"ext_poses.{name}", positive=False)
        poses[name] = torch.as_tensor(rel, dtype=torch.float64)
    return poses


def evaluate(cfg: DictConfig) -> dict:
    """Run the protocol configured by ``cfg`` and return the metrics (also written to disk)."""
    kind = cfg.get("ext_depth_kind", "depth")
    if kind not in EXT_DEPTH_KINDS:
        raise ValueError(f"ext_depth_kind={kind!r}; expected one of {EXT_DEPTH_KINDS}")
    external = None
    if cfg.get("ext_depth"):
        external = load_array(cfg.ext_depth)
        check_values(external, cfg.ext_depth, f"ext_depth ({kind})", positive=True)
    model, train_cfg = (None, None)
    if cfg.get("ckpt_path"):
        model, train_cfg = load_model(cfg.ckpt_path)
    elif external is None and not cfg.get("ext_poses"):
        raise ValueError(
            "give ckpt_path=... or external predictions (ext_depth=..., ext_poses.NAME=...)"
        )
    trajectory_intrinsics = cfg.eval.get("trajectory_intrinsics", "model")
    check_trajectory_intrinsics(trajectory_intrinsics, model)
    check_calibration_method(cfg.eval.calibration.get("method", "photometric"))
    device = "cuda" if torch.cuda.is_available() and cfg.get("device", "auto") != "cpu" else "cpu"
    if model is not None:
        model.to(device)

    data_cfg = cfg.get("data")
    if data_cfg is None and train_cfg is not None:
        data_cfg = train_cfg.get("data")
        if data_cfg is not None:
            check_targets(data_cfg, str(cfg.ckpt_path), "data")
    if data_cfg is None:
        raise ValueError("no data config: pass data=NAME (and data.root=...)")
    datamodule = instantiate(
        OmegaConf.create(OmegaConf.to_container(data_cfg, resolve=True))
        if isinstance(data_cfg, DictConfig)
        else OmegaConf.create(data_cfg)
    )
    datamodule.setup("test")
    trajectories = list(datamodule.trajectories())
    ext_poses = load_external_poses(cfg.get("ext_poses"), trajectories)
    results: dict = {
        "ckpt_path": cfg.get("ckpt_path"),
        "data": OmegaConf.to_container(OmegaConf.create(data_cfg)),
    }
    details: dict = {"pose": {}, "intrinsics": {}}

    ev = cfg.eval
    dataset = datamodule.dataset("test")
    if model is not None or external is not None:
        metric = DepthMetrics(
            alignment=ev.alignment,
            min_depth=datamodule.min_depth,
            max_depth=datamodule.max_depth,
            crop=ev.get("crop"),
        )
        values = evaluate_depth(dataset, metric, model, external, kind, ev.batch_size, device)
        results["depth"] = {k: values[k] for k in DEPTH_COLUMNS}
        details["depth"] = {k: v for k, v in values.items() if k not in DEPTH_COLUMNS}

    results["pose"], results["intrinsics"] = {}, {}
    details["pose_intrinsics"] = trajectory_intrinsics
    for trajectory in trajectories:
        pose_metric = PoseMetrics(snippet_length=ev.snippet_length)
        calibration = views = None
        if trajectory.name in ext_poses:
            rel, K_pred = ext_poses[trajectory.name], None
        elif model is not None:
            if model.intrinsics != "fixed" or trajectory_intrinsics == "truth":
                views = trajectory_frames(trajectory, device)
            if model.intrinsics == "global":
                calibration = calibrate_trajectory(model, views[0], ev, trajectory.name)
            K_frames = None
            if trajectory_intrinsics == "calibrated":
                K_frames = calibrated_intrinsics(calibration[0])
            elif trajectory_intrinsics == "truth":
                K_frames = views[1]
            rel, K_pred = predict_trajectory(model, trajectory, ev.batch_size, device, K_frames)
        else:
            continue
        pose_metric.update(rel, trajectory.gt_relative)
        values = pose_metric.compute()
        results["pose"][trajectory.name] = {name: float(values[name]) for name in POSE_COLUMNS}
        details["pose"][trajectory.name] = {"num_pairs": int(values["num_pairs"])}
        if model is not None and model.intrinsics != "fixed" and trajectory.name not in ext_poses:
            metrics, info = evaluate_intrinsics(model, trajectory, K_pred, ev, views, calibration)
            results["intrinsics"][trajectory.name] = metrics
            details["intrinsics"][trajectory.name] = info
    results["details"] = details

    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    write_metrics(output_dir / "metrics.json", results)
    print(format_table(results))
    print(f"metrics written to {output_dir / 'metrics.json'}")
    return results


TRAJECTORY_INTRINSICS = ("model", "calibrated", "truth")


def check_calibration_method(method: str) -> None:
    """``eval.calibration.method``: one of :data:`endosfm3d.calibration.CALIBRATION_METHODS`
    (checked before any scoring, whatever the model)."""
    from endosfm3d.calibration import CALIBRATION_METHODS

    if method not in CALIBRATION_METHODS:
        raise ValueError(
            f"eval.calibration.method={method!r}; expected one of {CALIBRATION_METHODS}"
        )


def check_trajectory_intrinsics(choice: str, model: SfMLitModule | None) -> None:
    """``eval.trajectory_intrinsics``: which K turns the pose net's motion into the scored
    trajectory (see conf/eval.yaml).

    Raises:
        ValueError: an unknown choice, or ``calibrated`` for a model without a learnable
            camera.
    """
    if choice not in TRAJECTORY_INTRINSICS:
        raise ValueError(
            f"eval.trajectory_intrinsics={choice!r}; expected one of {TRAJECTORY_INTRINSICS}"
        )
    if choice == "calibrated" and model is not None and model.intrinsics != "global":
        raise ValueError(
            "eval.trajectory_intrinsics=calibrated needs a learnable camera "
            f"(model.intrinsics=global); this checkpoint's is {model.intrinsics!r}"
        )


def format_table(results: dict) -> str:
    """Markdown tables in the papers' column order."""
    lines = []
    if "depth" in results:
        d = results["depth"]
        lines += ["| " + " | ".join(DEPTH_COLUMNS) + " |", "|" + "---|" * len(DEPTH_COLUMNS)]
        lines.append("| " + " | ".join(f"{d[c]:.4f}" for c in DEPTH_COLUMNS) + " |")
        skipped = results.get("details", {}).get("depth", {}).get("skipped")
        if skipped:
            lines.append(f"({int(skipped)} images without valid GT skipped)")
    if results.get("pose"):
        lines += [
            "",
            "| trajectory | " + " | ".join(POSE_COLUMNS) + " |",
            "|---|" + "---|" * len(POSE_COLUMNS),
        ]
        for name, p in results["pose"].items():
            lines.append(f"| {name} | " + " | ".join(f"{p[c]:.4f}" for c in POSE_COLUMNS) + " |")
        lines.append("(rotation_error in radians)")
    if results.get("intrinsics"):
        columns = list(dict.fromkeys(k for row in results["intrinsics"].values() for k in row))
        lines += [
            "",
            "| trajectory | " + " | ".join(columns) + " |",
            "|---|" + "---|" * len(columns),
        ]
        for name, k in results["intrinsics"].items():
            cells = [f"{k[c]:.3f}" if c in k else "-" for c in columns]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append(
            "(*_err: % error of the trajectory's estimate, or mean per-frame % error on a zoom; "
            "*_err_init: where it started; *_corr: per-frame r with the true focal; "
            "focal_tolerance, focal_pair_spread: %, see endosfm3d.calibration)"
        )
    return "\n".join(lines)


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="eval")
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    main()
