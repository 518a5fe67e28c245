"""What reconstruction needs from a model, and the implementation for trained networks.

:func:`endosfm3d.recon.reconstruct` only calls the :class:`Predictor` methods, so tests
inject ground truth (an "oracle" predictor) in place of the networks. Test-time
refinement additionally needs :meth:`NetworkPredictor.refining` and
:meth:`NetworkPredictor.refinement_loss`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Protocol

import torch
from torch import Tensor, nn

from endosfm3d.batch import Batch
from endosfm3d.lit_module import SfMLitModule


class Predictor(Protocol):
    """Depth and motion for frames at one resolution.

    Attributes:
        predicts_intrinsics: whether the K returned by :meth:`motion` is an estimate worth
            using (False: it is ignored and the given or default K is used).
        depth_range: optional (min, max) depth the predictor can output; depths outside are
            invalid unless the options set ``min_depth`` / ``max_depth``.
    """

    predicts_intrinsics: bool

    def depth(self, images: Tensor) -> Tensor:
        """Images (B, 3, H, W) in [0, 1] -> z-depth (B, 1, H, W); 0 or less = invalid."""

    def motion(
        self, first: Tensor, second: Tensor, K: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Frame pairs (B, 3, H, W) -> ``T_second_from_first`` (B, 4, 4) and K (B, 3, 3).

        ``K`` (B, 3, 3) is the given or default K at this resolution, for a model that does
        not predict K (it may need it to turn its motion into metric units).
        """


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """The torch device for ``device``: "auto" picks CUDA when available, else the CPU."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(
            "device=cuda requested but CUDA is not available; use device=auto or cpu"
        )
    return device


class NetworkPredictor:
    """A trained :class:`SfMLitModule` behind the :class:`Predictor` interface.

    Inference runs under bf16 autocast on CUDA devices that support it (fp32 otherwise);
    outputs are float32.

    Args:
        model: the model (moved to ``device`` and put in eval mode).
        device: where to run it.
    """

    def __init__(self, model: SfMLitModule, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.predicts_intrinsics = model.intrinsics == "predicted"
        self.learns_camera = model.intrinsics == "global"
        self.frame_ids = tuple(model.frame_ids)
        self.depth_range = tuple(float(v) for v in model.depth_range)
        self.autocast = self.device.type == "cuda" and torch.cuda.is_bf16_supported()

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.autocast)

    def depth(self, images: Tensor) -> Tensor:
        with self._autocast():
            return self.model.predict_depth(images)[1][0].float()

    def motion(
        self, first: Tensor, second: Tensor, K: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        with self._autocast():
            T, K = self.model.predict_motion(first, second, offset=1, K=K)
        return T.float(), K.float()

    def camera_intrinsics(self, height: int, width: int) -> Tensor:
        """(3, 3) the K the model's camera gives an unseen video of H x W pixels (the mean of
        its cameras, or the calibration :meth:`use_calibration` set)."""
        with torch.no_grad():
            return self.model.camera(height, width)[0].float().cpu()

    def calibrate(self, frames: Tensor, initial_focal: str | float = "learned", **fit_options):
        """Fit this video's camera with the networks frozen
        (:func:`endosfm3d.calibration.calibrate_video`); :meth:`use_calibration` makes the model
        use it.

        Args:
            frames: (N, 3, H, W) consecutive frames at the network's input size.
            initial_focal: "learned" (the mean of the model's cameras), "prior" (the
                training's initial focal) or f / W.
            fit_options: keywords of :func:`~endosfm3d.calibration.calibrate_video`
                (``zoom_knots``, ``gaps``, ...), passed on as they are.

        Returns:
            the :class:`~endosfm3d.calibration.VideoCalibration`.
        """
        from endosfm3d.calibration import calibrate_video, starting_focal

        start = starting_focal(self.model, initial_focal, "calibration_initial_focal")
        return calibrate_video(self.model, frames.to(self.device), start, **fit_options)

    def calibrate_from_tracks(
        self,
        frames: Tensor,
        initial_focal: str | float = "learned",
        batch_size: int = 8,
        **fit_options,
    ):
        """Fit this video's focal length on feature tracks, the model's depth as the start
        (:func:`endosfm3d.track_calibration.calibrate_from_tracks`); :meth:`use_calibration`
        makes the model use it.

        Args:
            frames: (N, 3, H, W) consecutive frames at the network's input size.
            initial_focal: as :meth:`calibrate`'s.
            batch_size: frames per depth-network call.
            fit_options: keywords of
                :func:`~endosfm3d.track_calibration.calibrate_from_tracks` (``zoom_knots``,
                ...), passed on as they are.

        Returns:
            the :class:`~endosfm3d.track_calibration.TrackCalibration`.
        """
        from endosfm3d.calibration import starting_focal
        from endosfm3d.track_calibration import calibrate_from_tracks

        start = starting_focal(self.model, initial_focal, "calibration_initial_focal")
        frames = frames.to(self.device)
        with torch.no_grad():
            depths = torch.cat(
                [self.depth(frames[i : i + batch_size]) for i in range(0, len(frames), batch_size)]
            )
        return calibrate_from_tracks(frames, depths, start * frames.shape[-1], **fit_options)

    def use_calibration(self, fit, height: int, width: int) -> None:
        """Every camera of the model is set to the fit's K, at the network's input size
        ``height`` x ``width``: its focal lengths (their aspect too, where the track fit
        fitted one) and principal point (in memory only; :func:`~endosfm3d.recon.reconstruct`
        undoes it when the video is done, through :meth:`restoring`)."""
        self.model.camera.set_intrinsics(fit.K, height, width)

    @contextmanager
    def restoring(self, refine: bool) -> Iterator[None]:
        """After the block, the model is as it was on entry: what one video's reconstruction
        writes into it (:meth:`use_calibration`'s focal in the camera, and with ``refine``
        the weights test-time refinement changes) stays that video's, so the next video
        reconstructed with the same predictor starts from the trained model, not from the
        last video's camera."""
        camera = getattr(self.model, "camera", None)
        tensors = [*camera.parameters(), *camera.buffers()] if camera is not None else []
        if refine:
            tensors += self.trainable_parameters()
        saved, seen = [], set()
        for tensor in tensors:
            if id(tensor) not in seen:
                seen.add(id(tensor))
                saved.append((tensor, tensor.detach().clone()))
        try:
            yield
        finally:
            with torch.no_grad():
                for tensor, value in saved:
                    tensor.copy_(value)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What test-time refinement optimises: the pose(-intrinsics) net, and the depth
        net's trainable parameters when an adapter froze the rest (a depth net without
        adapter stays frozen: refining all its weights on one video overfits)."""
        params = [p for p in self.model.pose.parameters() if p.requires_grad]
        depth_params = list(self.model.depth.parameters())
        if not all(p.requires_grad for p in depth_params):
            params += [p for p in depth_params if p.requires_grad]
        return params

    @contextmanager
    def refining(self, fixed_K: bool = False) -> Iterator[list[nn.Parameter]]:
        """Inside, only :meth:`trainable_parameters` require grad (yielded) and the model
        stays in eval mode (batch-norm statistics of a few frames would be noise).

        Args:
            fixed_K: warp with the batch's K even if the model predicts K (the user gave K).
        """
        trainable = self.trainable_parameters()
        chosen = {id(p) for p in trainable}
        saved = [(p, p.requires_grad) for p in self.model.parameters()]
        intrinsics = self.model.intrinsics
        try:
            for p, _ in saved:
                p.requires_grad_(id(p) in chosen)
            if fixed_K:
                self.model.intrinsics = "fixed"
            yield trainable
        finally:
            for p, flag in saved:
                p.requires_grad_(flag)
            self.model.intrinsics = intrinsics

    def refinement_loss(self, batch: dict) -> Tensor:
        """The model's own training objective (its main-step loss) on a batch dict in the
        :mod:`endosfm3d.batch` layout."""
        with self._autocast():
            return self.model.losses(Batch.from_dict(batch))[0]["loss"].float()
