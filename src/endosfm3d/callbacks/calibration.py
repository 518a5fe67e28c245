"""Self-calibration rounds: the training cameras re-fitted on their own videos every few epochs.

Joint gradient descent on the focal length together with the depth and pose nets is
dominated by the pose net's errors: under image-unit motion a change of f moves only the
quadratic rotation flow ``omega (u - c)^2 / f``, which also correlates with the flow of any
rotation error, so f drifts while the pose net is still learning (measured on the synthetic
benchmark: from 0.65x and from 1.25x the true focal, f drifted *down* by 6-10 % over 700
steps). :class:`CameraCalibration` instead alternates: the networks train with the cameras
held, and at chosen epoch ends every camera is re-fitted by
:func:`endosfm3d.calibration.calibrate_video` on the videos it filmed, with the networks
frozen and every frame pair's motion re-fitted, so that pose-net errors no longer pass into f.
With ``method="tracks"`` a round fits each video's feature tracks instead
(:func:`endosfm3d.track_calibration.calibrate_from_tracks`): the networks' depth only starts
the bundle adjustment, so a round can also run before any training (``before_training``,
every point started at one depth).

The datamodule provides the videos: ``datamodule.camera_videos()`` -> ``{camera id: [frames
(N, 3, H, W), ...]}`` (and optionally, on synthetic data, for logging the error:
``camera_frame_focals()`` -> ``{camera id: (N,) true fx of every frame}``, whose geometric
mean a camera's one focal is scored against, else ``camera_intrinsics()`` -> ``{camera id:
(3, 3) true K}`` of the first frame). Every round is appended to
``calibration.json`` in ``dirpath``. With ``zoom_knots`` the checks at fit start need only
each video's frame count: ``camera_video_lengths()`` -> ``{camera id: [frames, ...]}`` where
the datamodule has it (else the videos of ``camera_videos()`` are counted).
"""

from __future__ import annotations

import inspect
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import torch

from endosfm3d.batch import FRAME_NUMBER
from endosfm3d.calibration import (
    IdentifiabilityReport,
    calibrate_video,
    check_unexplained_fraction,
    check_zoom_knots,
    frame_depths,
)
from endosfm3d.metrics import intrinsics_parameters
from endosfm3d.progress import progress_bar
from endosfm3d.track_calibration import (
    MIN_TRACKS,
    TooFewTracks,
    calibrate_from_tracks,
    focal_profile,
)

log = logging.getLogger(__name__)

UPDATES = ("determined", "identifiable")
UNDETERMINED = ("keep", "pool")
METHODS = ("photometric", "tracks")
# frames per call of the depth net when a tracks round starts its points at the net's depth
_DEPTH_BATCH = 8


@dataclass
class RoundFit:
    """One video's fit in a round, whichever method made it.

    ``focal`` is f / W (a zooming fit's geometric mean over the frames, which its zero-mean
    ``log_zoom`` is relative to); ``log_aspect`` the camera's log(fx / fy) where the fit
    measured it (else None: the camera's aspect stays); ``report`` answers ``determined``,
    ``geometry_determines_focal``, ``focal_tolerance``, ``pair_spread``, ``pairs_at_edge``
    and ``message``.
    """

    focal: float
    report: object
    log_zoom: torch.Tensor | None = None
    log_aspect: float | None = None


@dataclass
class TrackReport:
    """A track fit's verdict in the terms of
    :class:`~endosfm3d.calibration.IdentifiabilityReport` that a round reads: the tracks' own
    profile decides both whether the geometry fixes f and whether the fit measured it (there
    are no frame pairs to disagree)."""

    determined: bool
    focal_tolerance: float
    message: str
    pairs_at_edge: int = 0
    pair_spread: float = math.nan

    @property
    def geometry_determines_focal(self) -> bool:
        return self.determined


class CameraCalibration(L.Callback):
    """Re-fit every learnable camera at the end of chosen training epochs.

    Args:
        method: ``"photometric"`` (each video's frame pairs, at the frozen networks' depth
            and re-fitted motion) or ``"tracks"`` (each video's feature tracks, bundle
            adjusted; the networks' depth only starts the points).
        start: the first round after an epoch runs after this fraction of the training's
            epochs (``trainer.max_epochs``), at least one: the networks need some training
            before their depth and motion say anything about f. None: no round after an
            epoch (with ``before_training``, the cameras are fitted once, before the first
            step).
        every_n_epochs: later rounds every this many epochs; 0: no later rounds.
        before_training: with ``method="tracks"``, also a round before the first training
            step, every point started at one depth (an untrained depth net's says nothing);
            a resumed training skips it (its cameras come from the checkpoint).
        track_options: keywords of
            :func:`~endosfm3d.track_calibration.calibrate_from_tracks` for
            ``method="tracks"`` (``fit_aspect``, ``max_track_length``, ...); ``zoom_knots``
            is this callback's. A video with fewer than its minimum of tracks keeps its
            camera (logged, recorded as not determined).
        search: focal factors of each round's profile search around the current focal.
        max_pairs, motion_steps, search_steps, steps, fit_depth_contrast,
        unexplained_fraction: see
            :func:`~endosfm3d.calibration.calibrate_video`.
        max_change: a round changes a camera's focal by at most this factor (either way),
            so that one poor fit early in training cannot throw the camera far off; None: no
            limit (for track fits, which do not depend on how far the networks have come).
        dirpath: where ``calibration.json`` goes (None: the trainer's log folder).
        zoom_knots: 0 (the cameras do not zoom), or the knots of each video's zoom profile
            (see :func:`~endosfm3d.calibration.calibrate_video`): every round then also sets
            each camera's per-frame zoom (``model.camera.zoom_frames``, one video per camera)
            to its video's fitted profile, so that the next epochs warp each frame with its
            own focal length. Only a fit that moves its camera's focal as a measurement
            (``update``) sets the profile; a kept or pooled camera keeps its zoom as it was.

        update: which fits move their camera. ``"determined"``: only a fit reported
            determined, whose video's geometry fixes f (see
            :func:`endosfm3d.calibration.focal_identifiability`) *and* whose frame pairs agree
            on it (see :meth:`endosfm3d.calibration.IdentifiabilityReport.with_pair_fits`).
            ``"identifiable"``: every fit whose video's geometry fixes f, even while its pairs
            still disagree (a depth net early in training), each move held to
            ``max_change``; the report of the fit is unchanged.
        undetermined: what a camera that no fit moved becomes. ``"keep"``: it stays where it
            is. ``"pool"``: it takes the median focal of the cameras moved in this round (a
            prior for videos filmed with the same kind of endoscope, not a measurement: it is
            logged and recorded as ``"pooled"``).

    The per-round decisions are :meth:`decide`'s, on the fits alone.
    """

    def __init__(
        self,
        start: float | None = 0.4,
        every_n_epochs: int = 1,
        method: str = "photometric",
        before_training: bool = False,
        track_options: dict | None = None,
        search: tuple[float, ...] = (0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.4),
        max_pairs: int = 16,
        motion_steps: int = 20,
        search_steps: int = 6,
        steps: int = 30,
        fit_depth_contrast: bool = False,
        unexplained_fraction: float = 0.0,
        max_change: float | None = 1.25,
        update: str = "determined",
        undetermined: str = "keep",
        dirpath: str | None = None,
        zoom_knots: int = 0,
    ):
        if (start is not None and not 0 <= start < 1) or every_n_epochs < 0:
            raise ValueError(
                f"need 0 <= start < 1 and every_n_epochs >= 0, got {start}, {every_n_epochs}"
            )
        if method not in METHODS:
            raise ValueError(f"model.calibration.method must be one of {METHODS}, got {method!r}")
        if before_training and method != "tracks":
            raise ValueError(
                "model.calibration.before_training needs method=tracks: the photometric fit "
                "uses the networks' depth and motion, which say nothing before they are trained"
            )
        if start is None and not before_training:
            raise ValueError(
                "model.calibration.start=null runs no round after an epoch; without "
                "before_training no round would run at all"
            )
        if track_options and method != "tracks":
            raise ValueError("model.calibration.track_options is for method=tracks")
        # calibrate_from_tracks' own keywords and those of focal_profile it passes on (not the
        # ones it sets itself)
        allowed = (
            set(inspect.signature(calibrate_from_tracks).parameters)
            | set(inspect.signature(focal_profile).parameters)
        ) - {
            "frames",
            "depths",
            "profile_options",
            "tracks",
            "start",
            "initial_focal",
            "centre",
            "num_outliers",
            "zoom_basis",
            "fit_centre",
        }
        unknown = sorted(set(track_options or {}) - allowed - {"zoom_knots"})
        if unknown:
            # refused here, not after the first epoch's training
            raise ValueError(
                f"model.calibration.track_options: unknown keys {unknown}; keywords of "
                "endosfm3d.track_calibration.calibrate_from_tracks"
            )
        if track_options and "zoom_knots" in track_options:
            raise ValueError(
                "model.calibration.track_options.zoom_knots: set model.calibration.zoom_knots"
            )
        if (
            update not in UPDATES
            or undetermined not in UNDETERMINED
            or (max_change is not None and max_change < 1)
        ):
            raise ValueError(
                f"need update in {UPDATES}, undetermined in {UNDETERMINED} and max_change >= 1 "
                f"or None, got {update!r}, {undetermined!r}, {max_change}"
            )
        self.method = method
        self.before_training = before_training
        self.track_options = dict(track_options or {})
        self.update, self.undetermined = update, undetermined
        self.start, self.every_n_epochs = start, every_n_epochs
        self.options = dict(
            search=tuple(search),
            max_pairs=max_pairs,
            motion_steps=motion_steps,
            search_steps=search_steps,
            steps=steps,
            fit_depth_contrast=fit_depth_contrast,
            unexplained_fraction=check_unexplained_fraction(
                unexplained_fraction, "unexplained_fraction"
            ),
        )
        check_zoom_knots(zoom_knots, "zoom_knots")
        if zoom_knots:
            self.options["zoom_knots"] = zoom_knots
        self.zoom_knots = zoom_knots
        self.max_change = max_change
        self.dirpath = dirpath

    def due(self, epochs_done: int, max_epochs: int) -> bool:
        """Whether a round runs after ``epochs_done`` of ``max_epochs`` epochs."""
        if self.start is None:
            return False
        first = max(1, math.ceil(self.start * max_epochs))
        if epochs_done == first:
            return True
        return (
            self.every_n_epochs > 0
            and epochs_done > first
            and (epochs_done - first) % self.every_n_epochs == 0
        )

    def decide(
        self, current: dict[int, float], fits: dict[int, list[tuple[float, IdentifiabilityReport]]]
    ) -> dict[int, tuple[float, str]]:
        """Every camera's focal after a round, and how it got there.

        Args:
            current: each camera's f / W before the round.
            fits: each camera's fits, as (f / W, its
                :class:`~endosfm3d.calibration.IdentifiabilityReport`).

        Returns:
            ``{camera id: (f / W, "measured" | "pooled" | "kept")}``: a measured camera moves
            to the median of its usable fits (see ``update``), a pooled one to the median of
            the measured cameras' new focals, each move held to ``max_change``.
        """
        limit = math.inf if self.max_change is None else math.log(self.max_change)

        def moved(before: float, target_log: float) -> float:
            step = max(-limit, min(limit, target_log - math.log(before)))
            return math.exp(math.log(before) + step)

        decisions = {}
        for camera_id, camera_fits in fits.items():
            # a fit that diverged (a non-finite focal) never moves a camera
            usable = [
                focal
                for focal, report in camera_fits
                if math.isfinite(focal)
                and focal > 0
                and (
                    report.determined
                    if self.update == "determined"
                    else report.geometry_determines_focal
                )
            ]
            if usable:
                target = float(torch.tensor([math.log(f) for f in usable]).median())
                decisions[camera_id] = (moved(current[camera_id], target), "measured")
            else:
                decisions[camera_id] = (current[camera_id], "kept")
        measured = [f for f, how in decisions.values() if how == "measured"]
        if self.undetermined == "pool" and measured:
            pooled = float(torch.tensor([math.log(f) for f in measured]).median())
            for camera_id, (focal, how) in decisions.items():
                if how == "kept":
                    decisions[camera_id] = (moved(focal, pooled), "pooled")
        return decisions

    def check_zooming_camera(self, camera, lengths: dict[int, list[int]]) -> None:
        """Refuse ``zoom_knots`` where no per-frame zoom can be held: a camera without the
        table, a video longer than it or shorter than the knots, or a camera with several
        videos (each its own zoom). ``lengths``: every camera's videos' frame counts."""
        if camera.zoom_frames == 0:
            raise ValueError(
                "model.calibration.zoom_knots needs a camera with a per-frame zoom: set "
                "model.camera.zoom_frames to the most frames a training video has"
            )
        for camera_id, frame_counts in lengths.items():
            if len(frame_counts) != 1:
                raise ValueError(
                    f"model.calibration.zoom_knots: camera {camera_id} filmed "
                    f"{len(frame_counts)} videos, each with its own zoom; use one camera per "
                    "video (data.cameras=per_sequence)"
                )
            (frames,) = frame_counts
            if frames > camera.zoom_frames:
                raise ValueError(
                    f"model.calibration.zoom_knots: camera {camera_id}'s video has "
                    f"{frames} frames, more than model.camera.zoom_frames={camera.zoom_frames}"
                )
            check_zoom_knots(self.zoom_knots, "model.calibration.zoom_knots", frames)

    def on_fit_start(self, trainer, pl_module) -> None:
        # what cannot hold or use the zoom is refused before any training, not after an epoch
        camera = getattr(pl_module, "camera", None)
        if camera is not None and not self.zoom_knots and getattr(camera, "zoom_frames", 0):
            log.warning(
                "model.camera.zoom_frames=%d but model.calibration.zoom_knots=0: nothing fills "
                "the per-frame zoom, so every frame keeps its camera's one focal",
                camera.zoom_frames,
            )
        if not self.zoom_knots or camera is None:
            return
        if getattr(pl_module.pose, "predict_zoom", False):
            raise ValueError(
                "model.calibration.zoom_knots with a zoom head (model.pose.predict_zoom=true) "
                "would apply the head's zoom twice: the fitted profile already holds it"
            )
        datamodule = getattr(trainer, "datamodule", None)
        # the warp finds a frame's zoom by its camera id and frame number: a datamodule that
        # gives its training samples neither would fit profiles that nothing uses
        camera_ids = getattr(datamodule, "camera_ids", None)
        if camera_ids is None or camera_ids("train") is None:
            raise ValueError(
                "model.calibration.zoom_knots needs training samples that carry their camera "
                "and frame numbers: one camera per training video (data.cameras=per_sequence "
                f"on synthetic data); {type(datamodule).__name__} gives none"
            )
        if hasattr(datamodule, "dataset"):
            # camera ids alone are not enough: without frame numbers the warp applies no zoom
            sample = datamodule.dataset("train")[0]
            if FRAME_NUMBER not in sample:
                raise ValueError(
                    "model.calibration.zoom_knots needs training samples that carry their "
                    f"frame numbers (batch key {FRAME_NUMBER!r}); {type(datamodule).__name__}'s "
                    "carry camera ids but no frame numbers, so the fitted zoom would never "
                    "reach the warp"
                )
        if hasattr(datamodule, "camera_video_lengths"):
            self.check_zooming_camera(camera, datamodule.camera_video_lengths())
        elif hasattr(datamodule, "camera_videos"):
            videos = datamodule.camera_videos()
            self.check_zooming_camera(
                camera, {c: [len(clip) for clip in clips] for c, clips in videos.items()}
            )

    def on_train_start(self, trainer, pl_module) -> None:
        # a resumed training has its cameras from the checkpoint, fitted when it began
        if self.before_training and trainer.global_step == 0:
            self.run_round(trainer, pl_module, 0)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        epochs_done = trainer.current_epoch + 1
        if self.due(epochs_done, max(1, trainer.max_epochs or 1)):
            self.run_round(trainer, pl_module, epochs_done)

    def fit_video(self, pl_module, clip: torch.Tensor, focal: float, trained: bool) -> RoundFit:
        """One video's fit from the camera's f / W ``focal`` (fx / W with an aspect).
        ``trained``: the networks have trained (a tracks round then starts its points at the
        depth net's depth, else at one depth)."""
        height, width = clip.shape[-2:]
        if self.method == "photometric":
            fit = calibrate_video(pl_module, clip.to(pl_module.device), focal, **self.options)
            log_zoom = None
            if self.zoom_knots:
                log_zoom = (fit.focal_per_frame.double() / float(fit.K[0, 0])).log()
            return RoundFit(
                float(intrinsics_parameters(fit.K)[0]) / width, fit.identifiability, log_zoom
            )
        if trained:
            with torch.no_grad():
                depths = frame_depths(pl_module, clip.to(pl_module.device), _DEPTH_BATCH).cpu()
        else:
            depths = torch.ones(len(clip), height, width)
        try:
            fit = calibrate_from_tracks(
                clip.cpu(), depths, focal * width, zoom_knots=self.zoom_knots, **self.track_options
            )
        except TooFewTracks as error:
            # too little texture to track: the camera is kept, as for a fit that is no
            # measurement
            return RoundFit(
                math.nan, TrackReport(False, math.inf, f"{error} (fewer than {MIN_TRACKS} tracks)")
            )
        # the camera's one focal: the geometric mean over the frames (and of fx and fy), which
        # the zoom profile and the aspect are relative to
        log_fx = fit.focal_per_frame.double().log()
        log_aspect = fit.log_aspect  # log(fy / fx)
        geometric = float(log_fx.mean()) + 0.5 * (log_aspect or 0.0)
        log_zoom = (log_fx - log_fx.mean()) if self.zoom_knots else None
        return RoundFit(
            math.exp(geometric) / width,
            TrackReport(fit.determined, fit.focal_tolerance, fit.message),
            log_zoom,
            # the camera's log(fx / fy)
            None if log_aspect is None else -float(log_aspect),
        )

    def run_round(self, trainer, pl_module, epochs_done: int) -> None:
        """Re-fit every camera on its videos (``epochs_done``: the epochs trained so far)."""
        camera = getattr(pl_module, "camera", None)
        if camera is None:
            return
        datamodule = trainer.datamodule
        if not hasattr(datamodule, "camera_videos"):
            raise TypeError(
                f"callbacks.camera_calibration needs the datamodule to list each camera's videos "
                f"(camera_videos()); {type(datamodule).__name__} has none"
            )
        started = time.perf_counter()
        videos = datamodule.camera_videos()
        # every frame's true focal, where the datamodule knows it: a zooming video's one focal
        # is scored against the video's geometric mean (what one focal per video estimates,
        # and the camera's focal under its zero-mean zoom profile), not its first frame's;
        # else the first frame's K (read only then: both come from the same files)
        true_frame_focals = (
            datamodule.camera_frame_focals() if hasattr(datamodule, "camera_frame_focals") else {}
        )
        truths = (
            datamodule.camera_intrinsics()
            if not true_frame_focals and hasattr(datamodule, "camera_intrinsics")
            else {}
        )
        was_training = pl_module.training
        pl_module.eval()
        width = next(iter(videos.values()))[0].shape[-1]
        current = {c: float(camera.log_focal[c].exp()) for c in videos}
        # f / W of each fit, with its report
        fits = {}
        # each zooming camera's fitted per-frame log zoom (N,), zero mean
        profiles = {}
        # each camera's fitted log(fx / fy), where its fits measured one
        aspects = {}
        progress = _round_progress(trainer, len(videos), self.method, epochs_done)
        for camera_id, clips in videos.items():
            fits[camera_id] = []
            # the fit starts from the camera's fx
            fx = current[camera_id] * math.exp(0.5 * float(camera.log_aspect[camera_id]))
            for clip in clips:
                fit = self.fit_video(pl_module, clip, fx, trained=epochs_done > 0)
                fits[camera_id].append((fit.focal, fit.report))
                if fit.log_aspect is not None and fit.report.determined:
                    aspects.setdefault(camera_id, []).append(fit.log_aspect)
                if fit.log_zoom is not None:
                    log_zoom = fit.log_zoom
                    # a fit that diverged leaves the camera's profile as it was, like its focal
                    if bool(torch.isfinite(log_zoom).all()):
                        profiles[camera_id] = (log_zoom - log_zoom.mean()).float()
                    else:
                        log.warning(
                            "camera %s: its zoom profile diverged, kept as it was", camera_id
                        )
            if progress is not None:
                progress.update(1)
        if progress is not None:
            progress.close()
        decisions = self.decide(current, fits)
        num_measured = sum(how == "measured" for _, how in decisions.values())
        entries = {}
        for camera_id, (target, how) in decisions.items():
            if how != "kept":
                with torch.no_grad():
                    camera.log_focal[camera_id] = math.log(target)
                    # the aspect follows only the camera's own measured fits
                    if how == "measured" and camera_id in aspects:
                        camera.log_aspect[camera_id] = float(
                            torch.tensor(aspects[camera_id]).median()
                        )
            after = float(camera.log_focal[camera_id].exp())
            # the camera's fx / W: what the truth's fx is scored against
            after_fx = after * math.exp(0.5 * float(camera.log_aspect[camera_id]))
            reports = [report for _, report in fits[camera_id]]
            tolerances = [r.focal_tolerance for r in reports]
            entry = {
                "method": self.method,
                "before": current[camera_id],
                "after": after,
                # fy / fx (1: square pixels)
                "aspect": math.exp(-float(camera.log_aspect[camera_id])),
                # "measured" (moved by its own fits), "pooled" (the median of the measured
                # cameras) or "kept"
                "update": how,
                "fits": [focal for focal, _ in fits[camera_id]],
                # None: the video does not constrain f at all (no rotation)
                "tolerance_percent": [t if math.isfinite(t) else None for t in tolerances],
                # how far the video's frame pairs disagree on f (%); over the limit the fit
                # is not a measurement (a depth net that is still wrong), see with_pair_fits
                # (NaN: a track fit, which has no frame pairs)
                "pair_spread_percent": [r.pair_spread for r in reports],
                "pairs_at_edge": [r.pairs_at_edge for r in reports],
                "determined": [r.determined for r in reports],
            }
            if how == "measured":
                log.info(
                    "camera %s: f / W %.4f -> %.4f (its video determines f to about +-%.1f %%%s)",
                    camera_id,
                    current[camera_id],
                    after,
                    min(tolerances),
                    "" if any(entry["determined"]) else ", its frame pairs still disagree",
                )
            elif how == "pooled":
                if any(r.geometry_determines_focal for r in reports):
                    reason = "its frame pairs disagree on f"
                elif math.isfinite(min(tolerances)):
                    reason = f"its video does not see a focal error under {min(tolerances):.0f} %"
                else:
                    reason = "its video does not constrain f"
                log.warning(
                    "camera %s: f / W %.4f -> %.4f, the median of the %d measured cameras: a "
                    "prior, not a measurement (%s)",
                    camera_id,
                    current[camera_id],
                    after,
                    num_measured,
                    reason,
                )
            else:
                log.warning(
                    "camera %s: kept at f / W %.4f, not measured in this round (%s)",
                    camera_id,
                    current[camera_id],
                    reports[0].message,
                )
            if camera_id in true_frame_focals:
                true = float(true_frame_focals[camera_id].double().log().mean().exp()) / width
            elif camera_id in truths:
                true = float(intrinsics_parameters(truths[camera_id])[0]) / width
            else:
                true = None
            if true is not None:
                entry["true"] = true
                entry["error_percent"] = 100.0 * (after_fx / true - 1.0)
            # the profile follows its fit's focal: one that is not a measurement (kept or
            # pooled) leaves the camera's zoom as it was, as it leaves its focal
            if camera_id in profiles and how != "measured":
                log.warning(
                    "camera %s: its zoom profile kept as it was, its fit not a measurement",
                    camera_id,
                )
            elif camera_id in profiles:
                profile = profiles[camera_id]
                with torch.no_grad():
                    camera.frame_log_zoom[camera_id] = 0.0
                    camera.frame_log_zoom[camera_id, : len(profile)] = profile.to(
                        camera.frame_log_zoom
                    )
                entry["zoom_percent"] = [100.0 * float(z.exp() - 1) for z in profile]
                if camera_id in true_frame_focals:
                    entry.update(profile_scores(profile, true_frame_focals[camera_id]))
            entries[str(camera_id)] = entry
        pl_module.train(was_training)
        seconds = time.perf_counter() - started
        errors = [abs(e["error_percent"]) for e in entries.values() if "error_percent" in e]
        if errors:
            pl_module.log("train/camera_focal_err", sum(errors) / len(errors), on_epoch=True)
        zoom_errors = [e["zoom_error_percent"] for e in entries.values() if "zoom_r" in e]
        zoom_rs = [e["zoom_r"] for e in entries.values() if e.get("zoom_r") is not None]
        if zoom_errors:
            mean_zoom_error = sum(zoom_errors) / len(zoom_errors)
            pl_module.log("train/camera_zoom_err", mean_zoom_error, on_epoch=True)
            log.info(
                "zoom profiles: mean |error| of the relative per-frame focal %.2f %% over %d "
                "videos%s",
                mean_zoom_error,
                len(zoom_errors),
                f", mean r {sum(zoom_rs) / len(zoom_rs):+.2f} over the {len(zoom_rs)} zooming"
                if zoom_rs
                else "",
            )
        log.info(
            "calibration round (%s) %s: %d cameras in %.0f s%s",
            self.method,
            f"after epoch {epochs_done}" if epochs_done else "before training",
            len(entries),
            seconds,
            f", mean |focal error| {sum(errors) / len(errors):.2f} %" if errors else "",
        )
        folder = Path(self.dirpath or trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / "calibration.json"
        rounds = json.loads(path.read_text()) if path.is_file() else []
        rounds.append(
            {
                "epoch": epochs_done,
                "step": trainer.global_step,
                "seconds": seconds,
                "cameras": entries,
            }
        )
        path.write_text(json.dumps(rounds, indent=2) + "\n")


def _round_progress(trainer, total: int, method: str, epochs_done: int):
    """A progress bar over a round's cameras (a tracks round takes minutes), where the trainer
    shows one; else None."""
    if not getattr(trainer, "progress_bar_callback", None) or total < 2:
        return None
    label = f"calibration ({method}) " + (f"after epoch {epochs_done}" if epochs_done else "start")
    return progress_bar(total=total, desc=label, unit="camera", leave=False)


def profile_scores(log_zoom: torch.Tensor, true_focal: torch.Tensor) -> dict[str, float]:
    """A fitted per-frame log zoom (N,) against the true per-frame focal (N,): Pearson r
    (None for a camera that does not zoom) and the mean |error| (%) of the relative profile
    (each over its own geometric mean)."""
    fitted = log_zoom.double()
    true = true_focal.double().log()
    true = true - true.mean()
    r = float(torch.corrcoef(torch.stack([fitted, true]))[0, 1]) if true.std() > 0 else None
    error = 100.0 * float((fitted - true).exp().sub(1).abs().mean())
    return {"zoom_r": r, "zoom_error_percent": error}
