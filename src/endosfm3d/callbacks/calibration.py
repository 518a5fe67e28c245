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

The datamodule provides the videos: ``datamodule.camera_videos()`` -> ``{camera id: [frames
(N, 3, H, W), ...]}`` (and optionally ``camera_intrinsics()`` -> ``{camera id: (3, 3) true
K}`` on synthetic data, for logging the error). Every round is appended to
``calibration.json`` in ``dirpath``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import lightning as L
import torch

from endosfm3d.calibration import calibrate_video
from endosfm3d.metrics import intrinsics_parameters

log = logging.getLogger(__name__)


class CameraCalibration(L.Callback):
    """Re-fit every learnable camera at the end of chosen training epochs.

    Args:
        start: the first round runs after this fraction of the training's epochs
            (``trainer.max_epochs``), at least one: the networks need some training before
            their depth and motion say anything about f.
        every_n_epochs: later rounds every this many epochs.
        search: focal factors of each round's profile search around the current focal.
        max_pairs, motion_steps, search_steps, steps: see
            :func:`~endosfm3d.calibration.calibrate_video`.
        max_change: a round changes a camera's focal by at most this factor (either way),
            so that one poor fit early in training cannot throw the camera far off.
        dirpath: where ``calibration.json`` goes (None: the trainer's log folder).

    A video whose fit reports the focal length as not determined leaves its camera unchanged:
    either its geometry does not fix f (see
    :func:`endosfm3d.calibration.focal_identifiability`), or its frame pairs disagree on f,
    which is what a depth net that is still wrong gives (see
    :meth:`endosfm3d.calibration.IdentifiabilityReport.with_pair_fits`).
    """

    def __init__(
        self,
        start: float = 0.4,
        every_n_epochs: int = 1,
        search: tuple[float, ...] = (0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.4),
        max_pairs: int = 16,
        motion_steps: int = 20,
        search_steps: int = 6,
        steps: int = 30,
        max_change: float = 1.25,
        dirpath: str | None = None,
    ):
        if not 0 <= start < 1 or every_n_epochs < 1:
            raise ValueError(
                f"need 0 <= start < 1 and every_n_epochs >= 1, got {start}, {every_n_epochs}"
            )
        self.start, self.every_n_epochs = start, every_n_epochs
        self.options = dict(
            search=tuple(search),
            max_pairs=max_pairs,
            motion_steps=motion_steps,
            search_steps=search_steps,
            steps=steps,
        )
        self.max_change = max_change
        self.dirpath = dirpath

    def due(self, epochs_done: int, max_epochs: int) -> bool:
        """Whether a round runs after ``epochs_done`` of ``max_epochs`` epochs."""
        first = max(1, math.ceil(self.start * max_epochs))
        return epochs_done >= first and (epochs_done - first) % self.every_n_epochs == 0

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        camera = getattr(pl_module, "camera", None)
        epochs_done = trainer.current_epoch + 1
        if camera is None or not self.due(epochs_done, max(1, trainer.max_epochs or 1)):
            return
        datamodule = trainer.datamodule
        if not hasattr(datamodule, "camera_videos"):
            raise TypeError(
                f"callbacks.camera_calibration needs the datamodule to list each camera's videos "
                f"(camera_videos()); {type(datamodule).__name__} has none"
            )
        started = time.perf_counter()
        videos = datamodule.camera_videos()
        truths = datamodule.camera_intrinsics() if hasattr(datamodule, "camera_intrinsics") else {}
        was_training = pl_module.training
        pl_module.eval()
        width = next(iter(videos.values()))[0].shape[-1]
        entries = {}
        for camera_id, clips in videos.items():
            current = float(camera.log_focal[camera_id].exp())
            fits = [
                calibrate_video(pl_module, clip.to(pl_module.device), current, **self.options)
                for clip in clips
            ]
            # f / W of each fit
            fitted = [float(intrinsics_parameters(fit.K)[0]) / width for fit in fits]
            determined = [f for f, fit in zip(fitted, fits) if fit.identifiability.determined]
            if determined:
                log_focals = torch.tensor([math.log(f) for f in determined])
                step = float(log_focals.median()) - math.log(current)
                limit = math.log(self.max_change)
                with torch.no_grad():
                    camera.log_focal[camera_id] = math.log(current) + max(-limit, min(limit, step))
            tolerances = [f.identifiability.focal_tolerance for f in fits]
            entry = {
                "before": current,
                "after": float(camera.log_focal[camera_id].exp()),
                "fits": fitted,
                # None: the video does not constrain f at all (no rotation)
                "tolerance_percent": [t if math.isfinite(t) else None for t in tolerances],
                # how far the video's frame pairs disagree on f (%); over the limit the fit
                # is not a measurement (a depth net that is still wrong), see with_pair_fits
                "pair_spread_percent": [f.identifiability.pair_spread for f in fits],
                "pairs_at_edge": [f.identifiability.pairs_at_edge for f in fits],
                "determined": [f.identifiability.determined for f in fits],
            }
            if determined:
                log.info(
                    "camera %s: f / W %.4f -> %.4f (its video determines f to about +-%.1f %%)",
                    camera_id,
                    current,
                    entry["after"],
                    min(tolerances),
                )
            else:
                log.warning(
                    "camera %s: kept at f / W %.4f, the prior, not a measurement (%s)",
                    camera_id,
                    current,
                    fits[0].identifiability.message,
                )
            if camera_id in truths:
                true = float(intrinsics_parameters(truths[camera_id])[0]) / width
                entry["true"] = true
                entry["error_percent"] = 100.0 * (entry["after"] / true - 1.0)
            entries[str(camera_id)] = entry
        pl_module.train(was_training)
        seconds = time.perf_counter() - started
        errors = [abs(e["error_percent"]) for e in entries.values() if "error_percent" in e]
        if errors:
            pl_module.log("train/camera_focal_err", sum(errors) / len(errors), on_epoch=True)
        log.info(
            "calibration round after epoch %d: %d cameras in %.0f s%s",
            epochs_done,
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
