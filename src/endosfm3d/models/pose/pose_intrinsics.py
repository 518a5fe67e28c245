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
        axis_angle: (B, 3) rotation vector in radians.
        translation: (B, 3) translation (scale-free, in the units the depth defines).
        K: (B, 3, 3) intrinsics in pixels of the input image size, zero skew.
    """

    axis_angle: Tensor
    translation: Tensor
    K: Tensor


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
    ):
        super().__init__()
        attention_after = tuple(int(i) for i in attention_after)
        distinct = len(set(attention_after)) == len(attention_after)
        if not distinct or not set(attention_after) <= {1, 2, 3, 4}:
            raise ValueError(
                f"attention_after must be distinct layers in 1..4, got {attention_after}"
            )
        self.motion_scale = motion_scale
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

    def forward(self, frame_a: Tensor, frame_b: Tensor) -> PoseIntrinsicsOutput:
        """Frames (B, 3, H, W) in [0, 1] -> :class:`PoseIntrinsicsOutput` (K for H x W)."""
        if frame_a.shape != frame_b.shape:
            raise ValueError(
                f"frame shapes differ: {tuple(frame_a.shape)} vs {tuple(frame_b.shape)}"
            )
        height, width = frame_a.shape[-2:]
        x = self.features(torch.cat([frame_a, frame_b], 1))
        motion = self.motion_scale * self.motion_head(x).mean((2, 3))
        K = self.intrinsics_from_raw(self.intrinsics_head(x), height, width)
        return PoseIntrinsicsOutput(axis_angle=motion[:, :3], translation=motion[:, 3:], K=K)
