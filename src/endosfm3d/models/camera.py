"""A learnable pinhole camera shared by every frame of a video (``model/intrinsics=global``).

Self-calibration from video works where the camera is one unknown shared by all frames
(Fang et al., "Self-Supervised Camera Self-Calibration from Video", ICRA 2022): the gradient
on its few parameters is averaged over every pixel of every frame pair, so the per-pair
nuisance of the depth and pose nets averages out, while a per-pair head (Gordon et al. 2019,
the ``predicted`` option) must infer the focal length from each pair's appearance.

Parameterisation, for an image of W x H pixels:

* ``fx = exp(log_focal) * W * exp(log_aspect / 2)``,
  ``fy = exp(log_focal) * W * exp(-log_aspect / 2)``: square pixels (``log_aspect = 0``)
  unless the aspect is learned; log units make a learning rate a relative step (an Adam step
  changes f by at most about ``lr`` in relative terms);
* ``cx = (0.5 + principal_offset_x) * W``, ``cy = (0.5 + principal_offset_y) * H``: the image
  centre unless released. A principal-point shift is to first order a pitch or yaw, which is
  why classical bundle adjustment keeps it fixed (COLMAP's ``refine_principal_point = false``).

The initial focal is a field-of-view prior: ``initial_focal = f / W = 1 / (2 tan(hfov / 2))``
(0.82 for the SCARED average camera, hfov 62.7 degrees; 0.5 for 90 degrees).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from endosfm3d.geometry import make_intrinsics


def focal_from_fov(hfov_deg: float) -> float:
    """``f / W`` of a pinhole camera with horizontal field of view ``hfov_deg`` degrees."""
    if not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"the field of view must be in (0, 180) degrees, got {hfov_deg}")
    return 0.5 / math.tan(math.radians(hfov_deg) / 2)


class PinholeCamera(nn.Module):
    """One learnable zero-skew pinhole camera per camera id.

    Args:
        initial_focal: ``f / W`` at the start, e.g. from :func:`focal_from_fov`.
        num_cameras: distinct cameras (a sample's ``camera`` id picks one); 1 for one video
            or one endoscope.
        learn_aspect: learn ``fx / fy`` (else square pixels).
        learn_principal_point: learn the principal point (else the image centre).
        lr: learning rate of the camera's own optimiser group; None: the camera is not
            learned by gradient descent (only by self-calibration rounds, see
            :class:`endosfm3d.callbacks.calibration.CameraCalibration`).
        freeze_steps: the camera stays fixed for this many optimiser steps, while the depth
            and pose nets leave their random start (the caller skips its update; see
            :meth:`frozen_at`).
        zoom_frames: 0 (a camera that does not zoom), or the most frames a camera's video
            has: then each camera also holds a per-frame log zoom ``frame_log_zoom``
            (num_cameras, zoom_frames), zero at the start and not learned by gradient, which
            self-calibration rounds set from each video's fitted zoom profile
            (``model.calibration.zoom_knots``), so that the training warp projects each frame
            with its own focal length instead of leaving the pose net to explain a zoom as
            forward motion.
    """

    def __init__(
        self,
        initial_focal: float = 0.8,
        num_cameras: int = 1,
        learn_aspect: bool = False,
        learn_principal_point: bool = False,
        lr: float | None = 1e-3,
        freeze_steps: int = 0,
        zoom_frames: int = 0,
    ):
        super().__init__()
        if initial_focal <= 0 or num_cameras < 1 or freeze_steps < 0 or zoom_frames < 0:
            raise ValueError(
                "need initial_focal > 0, num_cameras >= 1, freeze_steps >= 0 and zoom_frames "
                f">= 0, got {initial_focal}, {num_cameras}, {freeze_steps}, {zoom_frames}"
            )
        self.initial_focal = float(initial_focal)
        self.lr = lr
        self.freeze_steps = int(freeze_steps)
        self.log_focal = nn.Parameter(
            torch.full((num_cameras,), math.log(initial_focal)), requires_grad=lr is not None
        )
        self.log_aspect = nn.Parameter(
            torch.zeros(num_cameras), requires_grad=learn_aspect and lr is not None
        )
        self.principal_offset = nn.Parameter(
            torch.zeros(num_cameras, 2), requires_grad=learn_principal_point and lr is not None
        )
        # only a zooming camera has the table (a None buffer is not in the state dict), so
        # checkpoints of the others keep their keys
        table = torch.zeros(num_cameras, zoom_frames) if zoom_frames else None
        self.register_buffer("frame_log_zoom", table)

    @property
    def num_cameras(self) -> int:
        return self.log_focal.shape[0]

    @property
    def zoom_frames(self) -> int:
        return 0 if self.frame_log_zoom is None else self.frame_log_zoom.shape[1]

    def frozen_at(self, step: int) -> bool:
        """Whether the camera must not change at optimiser step ``step``."""
        return step < self.freeze_steps

    @torch.no_grad()
    def set_intrinsics(self, K: Tensor, height: int, width: int) -> None:
        """Every camera set to the (3, 3) ``K`` of an ``height`` x ``width`` image: the
        parameterisation above, inverted (its aspect and principal point too, whether or not
        they are learned)."""
        fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        if not (fx > 0 and fy > 0):
            raise ValueError(f"K must have positive focal lengths, got fx={fx}, fy={fy}")
        # fx fy = (exp(log_focal) W)^2 and fx / fy = exp(log_aspect)
        self.log_focal.fill_(0.5 * math.log(fx * fy) - math.log(width))
        self.log_aspect.fill_(math.log(fx / fy))
        self.principal_offset[:, 0] = cx / width - 0.5
        self.principal_offset[:, 1] = cy / height - 0.5

    def forward(
        self,
        height: int,
        width: int,
        camera_ids: Tensor | None = None,
        frame_numbers: Tensor | None = None,
    ) -> Tensor:
        """K (B, 3, 3) in pixels of an H x W image for each sample's camera.

        Args:
            height, width: image size.
            camera_ids: (B,) camera of each sample; -1 is an unseen camera, which gets the
                mean of the learned cameras' parameters (log focal, log aspect, principal
                point) as its prior. None: (1, 3, 3) for an unseen camera.
            frame_numbers: (B,) each sample's frame number in its video, for a zooming camera
                (``zoom_frames``): its focal is times ``exp(frame_log_zoom)`` of that frame
                (an unseen camera has no zoom). None, or a camera without the table: no zoom.
        """
        ids = torch.full((1,), -1, dtype=torch.long, device=self.log_focal.device)
        if camera_ids is not None:
            ids = camera_ids.long().to(self.log_focal.device)
            if ids.numel() and (int(ids.min()) < -1 or int(ids.max()) >= self.num_cameras):
                raise ValueError(
                    f"camera ids {sorted(set(ids.tolist()))} outside the {self.num_cameras} "
                    "cameras of model.camera.num_cameras (-1 = an unseen camera)"
                )
        table = torch.cat(
            [self.log_focal[:, None], self.log_aspect[:, None], self.principal_offset], 1
        )
        table = torch.cat([table, table.mean(0, keepdim=True)])
        # index -1 picks the appended mean row
        log_focal, log_aspect, offset_x, offset_y = table[ids].unbind(-1)
        offset = torch.stack([offset_x, offset_y], -1)
        if frame_numbers is not None and self.frame_log_zoom is not None and camera_ids is not None:
            frame_numbers = frame_numbers.long().to(ids.device)
            # an unseen camera has no zoom, whatever its video's length
            seen = ids >= 0
            numbers = frame_numbers[seen]
            if numbers.numel() and (
                int(numbers.min()) < 0 or int(numbers.max()) >= self.zoom_frames
            ):
                raise ValueError(
                    f"frame numbers {int(numbers.min())}..{int(numbers.max())} outside the "
                    f"{self.zoom_frames} frames of model.camera.zoom_frames"
                )
            zoom = self.frame_log_zoom[
                ids.clamp(min=0), frame_numbers.clamp(0, self.zoom_frames - 1)
            ]
            log_focal = log_focal + torch.where(seen, zoom, torch.zeros_like(zoom))
        focal = log_focal.exp() * width
        half_aspect = 0.5 * log_aspect
        return make_intrinsics(
            focal * half_aspect.exp(),
            focal * (-half_aspect).exp(),
            (0.5 + offset[:, 0]) * width,
            (0.5 + offset[:, 1]) * height,
        )
