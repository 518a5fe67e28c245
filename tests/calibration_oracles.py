"""Stand-in networks with exact synthetic geometry, for self-calibration tests."""

from __future__ import annotations

import torch
from kornia.geometry.conversions import rotation_matrix_to_axis_angle
from torch import nn

from endosfm3d.data.synthetic import SequenceConfig, render_sequence
from endosfm3d.geometry import relative_pose
from endosfm3d.models.pose import PoseIntrinsicsOutput, image_unit_factors

MIN_DEPTH, MAX_DEPTH = 0.1, 150.0


def render_clean(
    scene: str,
    motion: str,
    seed: int,
    frames: int = 16,
    size=(64, 80),
    intrinsics: str = "fixed",
    supersampling: int = 1,
):
    """A synthetic video without specular highlights or vignetting, whose photometric error
    at the true geometry is at the renderer's floor."""
    return render_sequence(
        SequenceConfig(
            scene=scene,
            motion=motion,
            num_frames=frames,
            height=size[0],
            width=size[1],
            intrinsics=intrinsics,
            specular=False,
            vignetting=False,
            supersampling=supersampling,
            seed=seed,
        )
    )


def frame_index(sequence, images):
    """The index in ``sequence`` of each of ``images`` (B, 3, H, W): its closest frame."""
    return (images[:, None] - sequence.images[None]).abs().mean((2, 3, 4)).argmin(1)


def as_disparity(depth):
    """The sigmoid disparity whose ``disp_to_depth`` (MIN_DEPTH, MAX_DEPTH) is ``depth``."""
    return (1 / depth - 1 / MAX_DEPTH) / (1 / MIN_DEPTH - 1 / MAX_DEPTH)


class GroundTruthDepth(nn.Module):
    """Disparity whose ``disp_to_depth`` is the frame's GT depth (misses: the far limit)."""

    def __init__(self, sequence):
        super().__init__()
        self.sequence = sequence

    def forward(self, images):
        depth = self.sequence.depths[frame_index(self.sequence, images)]
        depth = torch.where(
            depth > 0, depth.clamp(MIN_DEPTH, MAX_DEPTH), torch.full_like(depth, MAX_DEPTH)
        )
        return [as_disparity(depth)]


class DistortedDepth(GroundTruthDepth):
    """GT depth raised to ``exponent`` about its median: the shape of the scene wrong, its
    median right (what a poorly trained depth net gives)."""

    def __init__(self, sequence, exponent: float):
        super().__init__(sequence)
        self.exponent = exponent

    def forward(self, images):
        disparity = super().forward(images)[0]
        depth = 1 / (disparity * (1 / MIN_DEPTH - 1 / MAX_DEPTH) + 1 / MAX_DEPTH)
        median = depth.median()
        depth = (depth / median) ** self.exponent * median
        return [as_disparity(depth)]


class ObservedMotion(nn.Module):
    """The true motion of a pair in image units at ``reference_focal``: what a pose net
    trained on the video's flow predicts, whatever focal length the caller assumes."""

    def __init__(self, sequence, reference_focal: float):
        super().__init__()
        self.sequence, self.reference_focal = sequence, reference_focal
        self.motion_in_image_units = True

    def metric_motion(self, axis_angle, translation, K, width):
        reference = torch.full_like(K[:, 0, 0], self.reference_focal * width)
        rotation, lateral = image_unit_factors(K, reference)
        return axis_angle * rotation, translation * lateral

    def forward(self, a, b):
        i, j = frame_index(self.sequence, a), frame_index(self.sequence, b)
        T = relative_pose(self.sequence.poses[j], self.sequence.poses[i])
        K = self.sequence.intrinsics[i]
        reference = self.reference_focal * a.shape[-1]
        fx, fy = K[:, 0, 0], K[:, 1, 1]
        one = torch.ones_like(fx)
        axis_angle = rotation_matrix_to_axis_angle(T[:, :3, :3]) / torch.stack(
            [reference / fy, reference / fx, one], -1
        )
        translation = T[:, :3, 3] / torch.stack([reference / fx, reference / fy, one], -1)
        return PoseIntrinsicsOutput(axis_angle, translation, K)


class ZoomAsForwardMotion(ObservedMotion):
    """The true motion with each pair's relative zoom d = log(f_b / f_a) taken for forward
    motion, ``t_z - d * radial_depth`` (one camera for both frames explains the pair's flow
    to first order with that translation): what a pose net trained with one camera per video
    predicts on a zooming one (README, "The zoom profile: the forward motion took it")."""

    def forward(self, a, b):
        from endosfm3d.calibration import radial_depth, zoom_compensated_translation

        out = super().forward(a, b)
        i, j = frame_index(self.sequence, a), frame_index(self.sequence, b)
        focal = self.sequence.intrinsics[:, 0, 0]
        depth = self.sequence.depths[i]
        depth = torch.where(
            depth > 0, depth.clamp(MIN_DEPTH, MAX_DEPTH), torch.full_like(depth, MAX_DEPTH)
        )
        # the zoom undone: the translation that, with no zoom, moves the pixels as the
        # true zoom and translation do
        out.translation = zoom_compensated_translation(
            out.translation, -(focal[j] / focal[i]).log(), radial_depth(depth)
        )
        return out


class NoMotion(nn.Module):
    """A pose net that learned nothing: no motion for every pair."""

    def forward(self, a, b):
        zeros = a.new_zeros(a.shape[0], 3)
        eye = torch.eye(3, dtype=a.dtype, device=a.device)
        return PoseIntrinsicsOutput(zeros, zeros, eye.repeat(a.shape[0], 1, 1))


class ConsecutiveOnlyMotion(ObservedMotion):
    """A pose net trained on consecutive frames only: the true motion for a pair one frame
    apart, none for a wider pair (a gap it never saw)."""

    def forward(self, a, b):
        out = super().forward(a, b)
        i, j = frame_index(self.sequence, a), frame_index(self.sequence, b)
        seen = ((j - i).abs() <= 1).to(out.axis_angle.dtype)[:, None]
        return PoseIntrinsicsOutput(out.axis_angle * seen, out.translation * seen, out.K)


def paste_sliding_patch(sequence, side: int, speed: float) -> None:
    """Paste into ``sequence``'s frames (in place) a ``side``-pixel square of texture in the
    lower left corner that slides ``speed`` pixels per frame whatever the camera does, as an
    instrument in front of the tissue would: pixels that no focal length explains."""
    texture = sequence.images[0].flip(-1).flip(-2).clone()
    height = sequence.images.shape[-2]
    for t in range(len(sequence.images)):
        shift = int(round(speed * t))
        patch = torch.roll(texture, shifts=(0, shift), dims=(1, 2))[:, :side, :side]
        sequence.images[t, :, height - side :, :side] = patch
