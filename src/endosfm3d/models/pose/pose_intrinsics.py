"""Pose-Intrinsics Net: relative motion and pinhole intrinsics from a pair of frames."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from endosfm3d.geometry import make_intrinsics
from endosfm3d.models.encoders import ResnetEncoder
from endosfm3d.models.pose.attention import SpatialMultiHeadAttention


@dataclass
class PoseIntrinsicsOutput:
    """Prediction for one ordered frame pair.

    Attributes:
        axis_angle: (B, 3) rotation vector in radians (in image units with
            ``motion_in_image_units``: see :meth:`PoseIntrinsicsNet.metric_motion`).
        translation: (B, 3) translation (scale-free, in the units the depth defines; the
            same caveat).
        K: (B, 3, 3) intrinsics in pixels of the input image size, zero skew.
        log_zoom: (B,) relative zoom ``log(f_b / f_a)`` of the second frame's focal length
            over the first's, or None without a zoom head.
    """

    axis_angle: Tensor
    translation: Tensor
    K: Tensor
    log_zoom: Tensor | None = None


def image_unit_factors(K: Tensor, reference: Tensor) -> tuple[Tensor, Tensor]:
    """Factors (B, 3) that turn image-unit rotation and translation into radians and depth
    units at K (B, 3, 3): pitch (about x, moving the image along y) and ``t_y`` by
    ``reference / fy``, yaw and ``t_x`` by ``reference / fx``, roll and ``t_z`` by 1.

    Args:
        K: (B, 3, 3) intrinsics the motion is used with.
        reference: (B,) the focal length in pixels at which image units equal the plain ones.
    """
    to_x, to_y = reference / K[:, 0, 0], reference / K[:, 1, 1]
    one = torch.ones_like(to_x)
    return torch.stack([to_y, to_x, one], -1), torch.stack([to_x, to_y, one], -1)


def _inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


class PoseIntrinsicsNet(nn.Module):
    """ResNet on the 6-channel pair ``cat(a, b)`` with optional attention and two heads.

    The motion head is Monodepth2's pose decoder (1x1 squeeze, two 3x3 convs, 1x1 to 6
    values, spatial mean, times ``motion_scale``). The intrinsics head (its own convs on the
    same layer4 features, global mean, linear to 4 values a, b, c, d) gives, for an input of
    size H x W (Gordon et al. 2019)::

        fx = softplus(a) * W,  fy = softplus(b) * H,  cx = (c + 0.5) * W,  cy = (d + 0.5) * H

    with zero skew. Its last layer starts with small weights and a bias that predicts
    ``fx = initial_focal * W``, ``fy = initial_focal * H`` and the image centre.

    **Motion in image units** (``motion_in_image_units``). A focal error is, to first order,
    a gauge of the motion: the flow of pitch, yaw and lateral translation is ``f * omega``
    and ``f * t / Z``, so a net that predicts radians and depth units must re-learn its
    output scale whenever f changes, and the gradient on f is dominated by that coupling.
    With this option the head's outputs are image-plane quantities and
    :meth:`metric_motion` divides them by the current focal length,
    ``omega_x = rho_x f_ref / f_y``, ``omega_y = rho_y f_ref / f_x``,
    ``t_x = tau_x f_ref / f_x``, ``t_y = tau_y f_ref / f_y`` (roll and ``t_z`` unchanged),
    with ``f_ref = reference_focal * W``: at fixed outputs a change of f keeps the
    first-order flow fixed and only the identifying second-order term ``omega (u - c)^2 / f``
    moves. At ``fx = fy = f_ref`` it is the plain parameterisation.

    **Relative zoom** (``predict_zoom``). A zooming endoscope changes f between frames. The
    head predicts ``log(f_b / f_a)`` as ``g(a, b) - g(b, a)``, antisymmetric by construction
    (the trunk runs on both orders in one batched call), from a zero-initialised linear
    layer, so it starts at "no zoom".

    The network only predicts the motion for the ordered pair (a, b); which transform that
    is (and whether to invert it, as Monodepth2 does for frames before the target) is the
    caller's convention, applied with :func:`endosfm3d.geometry.pose_from_axis_angle`.

    Args:
        num_layers: ResNet depth.
        weights: optional local torchvision ImageNet state dict; its first conv is adapted
            to 6 channels.
        attention_after: ResNet layers (1..4) followed by a
            :class:`SpatialMultiHeadAttention` block. The paper places one after every layer
            (default); the reference code only after layers 1 and 3; empty for plain ResNet.
        num_heads: heads of each attention block.
        motion_scale: factor on the raw motion output (0.01 in Monodepth2).
        kv_stride: key/value downsampling of the attention blocks (1 = full attention).
        initial_focal: focal lengths of the initial prediction, as fractions of W and H.
        motion_in_image_units: predict motion in image units (see above).
        reference_focal: ``f / W`` at which image-unit motion equals the plain motion.
        predict_zoom: add the relative-zoom head.
    """

    def __init__(
        self,
        num_layers: int = 18,
        weights: str | None = None,
        attention_after: Sequence[int] = (1, 2, 3, 4),
        num_heads: int = 8,
        motion_scale: float = 0.01,
        kv_stride: int = 1,
        initial_focal: float = 0.8,
        motion_in_image_units: bool = False,
        reference_focal: float = 0.8,
        predict_zoom: bool = False,
    ):
        super().__init__()
        attention_after = tuple(int(i) for i in attention_after)
        distinct = len(set(attention_after)) == len(attention_after)
        if not distinct or not set(attention_after) <= {1, 2, 3, 4}:
            raise ValueError(
                f"attention_after must be distinct layers in 1..4, got {attention_after}"
            )
        self.motion_scale = motion_scale
        self.initial_focal = initial_focal
        self.motion_in_image_units = motion_in_image_units
        self.reference_focal = reference_focal
        self.predict_zoom = predict_zoom
        self.encoder = ResnetEncoder(num_layers, in_channels=6, weights=weights)
        channels = self.encoder.num_ch_enc
        self.attention = nn.ModuleDict(
            {
                f"layer{i}": SpatialMultiHeadAttention(channels[i], num_heads, kv_stride)
                for i in sorted(attention_after)
            }
        )
        top = channels[-1]
        self.motion_head = nn.Sequential(
            nn.Conv2d(top, 256, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 6, 1),
        )
        self.intrinsics_head = nn.Sequential(
            nn.Conv2d(top, 256, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
            nn.Linear(256, 4),
        )
        self.zoom_head = None
        if predict_zoom:
            self.zoom_head = nn.Sequential(
                nn.Conv2d(top, 128, 1),
                nn.ReLU(inplace=True),
                nn.AdaptiveAvgPool2d(1),
                nn.Flatten(),
                nn.Linear(128, 1),
            )
            nn.init.zeros_(self.zoom_head[-1].weight)
            nn.init.zeros_(self.zoom_head[-1].bias)
        last = self.intrinsics_head[-1]
        nn.init.normal_(last.weight, 0.0, 1e-3)
        focal = _inverse_softplus(initial_focal)
        with torch.no_grad():
            last.bias.copy_(torch.tensor([focal, focal, 0.0, 0.0]))

    def features(self, pair: Tensor) -> Tensor:
        """Layer4 features (B, C, ~H/32, ~W/32) of the pair (B, 6, H, W), attention included."""
        x = pair
        for index in range(5):
            x = self.encoder.stage(index, x)
            name = f"layer{index}"
            if name in self.attention:
                x = self.attention[name](x)
        return x

    @staticmethod
    def intrinsics_from_raw(raw: Tensor, height: int, width: int) -> Tensor:
        """Map raw head outputs (B, 4) = (a, b, c, d) to K (B, 3, 3) for an H x W image."""
        a, b, c, d = raw.unbind(-1)
        return make_intrinsics(
            F.softplus(a) * width, F.softplus(b) * height, (c + 0.5) * width, (d + 0.5) * height
        )

    def metric_motion(
        self, axis_angle: Tensor, translation: Tensor, K: Tensor, width: int
    ) -> tuple[Tensor, Tensor]:
        """Radians and depth units from the head's motion (a no-op without image units).

        Args:
            axis_angle, translation: (B, 3) as in :class:`PoseIntrinsicsOutput`.
            K: (B, 3, 3) the intrinsics the motion is used with.
            width: image width W (the reference focal is ``reference_focal * W``).
        """
        if not self.motion_in_image_units:
            return axis_angle, translation
        rotation, lateral = image_unit_factors(
            K, torch.full_like(K[:, 0, 0], self.reference_focal * width)
        )
        return axis_angle * rotation, translation * lateral

    def forward(self, frame_a: Tensor, frame_b: Tensor) -> PoseIntrinsicsOutput:
        """Frames (B, 3, H, W) in [0, 1] -> :class:`PoseIntrinsicsOutput` (K for H x W)."""
        if frame_a.shape != frame_b.shape:
            raise ValueError(
                f"frame shapes differ: {tuple(frame_a.shape)} vs {tuple(frame_b.shape)}"
            )
        height, width = frame_a.shape[-2:]
        pairs = torch.cat([frame_a, frame_b], 1)
        if self.zoom_head is not None:
            pairs = torch.cat([pairs, torch.cat([frame_b, frame_a], 1)])
        x = self.features(pairs)
        log_zoom = None
        if self.zoom_head is not None:
            forward_zoom, backward_zoom = self.zoom_head(x)[:, 0].chunk(2)
            log_zoom = forward_zoom - backward_zoom
            x = x[: frame_a.shape[0]]
        motion = self.motion_scale * self.motion_head(x).mean((2, 3))
        K = self.intrinsics_from_raw(self.intrinsics_head(x), height, width)
        return PoseIntrinsicsOutput(
            axis_angle=motion[:, :3], translation=motion[:, 3:], K=K, log_zoom=log_zoom
        )
