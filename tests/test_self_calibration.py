"""Self-calibration through the photometric loss, with exact synthetic geometry (issue 2).

Frames are rendered without the specular lobe and without vignetting: both change the
brightness of a tissue point when the camera moves (vignetting is fixed in the image, not on
the tissue), which breaks brightness constancy. The diffuse shading of the co-located light
still changes with the camera distance; SSIM, the dominant term of the loss, is nearly blind to
that. Frames are also supersampled: the procedural texture has detail finer than a pixel, and
point-sampled frames alias, which doubles the residual of the exact warp.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import pytest
import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d
from torch import Tensor

from endosfm3d.data.synthetic import SequenceConfig, render_sequence
from endosfm3d.geometry import (
    make_intrinsics,
    pose_from_axis_angle,
    relative_pose,
    scale_intrinsics,
    warp_image,
)
from endosfm3d.losses import masked_mean, photometric_error

HEIGHT, WIDTH = 96, 128
# odd, so that the middle sub-pixel of every pixel is centred on the pixel centre
SUPERSAMPLING = 3
NUM_FRAMES = 8
# (target, source) frame pairs: two frames back and forth, so rotation and lateral motion
# constrain focal length and principal point, as Gordon et al. (2019) require
PAIRS = ((2, 0), (2, 4), (5, 3), (5, 7))
INTRINSICS = ("fx", "fy", "cx", "cy")
ENTRIES = ((0, 0), (1, 1), (0, 2), (1, 2))


@dataclass
class FramePairs:
    """P target/source pairs of one sequence with their exact geometry.

    Attributes:
        target, source: (P, 3, H, W) frames.
        depth: (P, 1, H, W) target z-depth in mm, 0 = invalid.
        T_source_from_target: (P, 4, 4).
        K: (3, 3) intrinsics of every frame, in pixels.
    """

    target: Tensor
    source: Tensor
    depth: Tensor
    T_source_from_target: Tensor
    K: Tensor


def render_pairs(scene: str, seed: int = 0) -> FramePairs:
    """Render a sequence at SUPERSAMPLING times the size and box-filter it down to H x W.

    Depth is read at the middle sub-pixel, i.e. exactly at the pixel centre; K scales by
    exactly 1 / SUPERSAMPLING under the continuous pixel convention.
    """
    config = SequenceConfig(
        scene=scene,
        num_frames=NUM_FRAMES,
        height=HEIGHT * SUPERSAMPLING,
        width=WIDTH * SUPERSAMPLING,
        intrinsics="fixed",
        specular=False,
        vignetting=False,
        seed=seed,
    )
    sequence = render_sequence(config)
    images = F.avg_pool2d(sequence.images, SUPERSAMPLING)
    middle = SUPERSAMPLING // 2
    depths = sequence.depths[..., middle::SUPERSAMPLING, middle::SUPERSAMPLING]
    K = scale_intrinsics(sequence.intrinsics[0], 1 / SUPERSAMPLING, 1 / SUPERSAMPLING)
    target, source = (torch.tensor(index) for index in zip(*PAIRS))
    return FramePairs(
        target=images[target],
        source=images[source],
        depth=depths[target],
        T_source_from_target=relative_pose(sequence.poses[source], sequence.poses[target]),
        K=K,
    )


def blurred(pairs: FramePairs, sigma: float) -> FramePairs:
    """The pairs with both images Gaussian-blurred by ``sigma`` pixels (0: unchanged)."""
    if sigma == 0:
        return pairs
    size = 2 * math.ceil(3 * sigma) + 1

    def blur(x: Tensor) -> Tensor:
        return gaussian_blur2d(x, (size, size), (sigma, sigma))

    return replace(pairs, target=blur(pairs.target), source=blur(pairs.source))


def pair_error(pairs: FramePairs, K: Tensor, T: Tensor | None = None) -> Tensor:
    """Mean photometric error of the warped sources over valid target pixels.

    Args:
        K: (3, 3) intrinsics used for the warp.
        T: (P, 4, 4) motion used for the warp (default: the true one).
    """
    T = pairs.T_source_from_target if T is None else T
    warped, inside = warp_image(pairs.source, pairs.depth, T, K.expand(len(T), 3, 3))
    return masked_mean(photometric_error(warped, pairs.target), inside * (pairs.depth > 0))


def intrinsics_vector(K: Tensor) -> Tensor:
    """(fx, fy, cx, cy) of a (3, 3) K."""
    return torch.stack([K[r, c] for r, c in ENTRIES])


@pytest.fixture(scope="module")
def rendered() -> dict[str, FramePairs]:
    return {scene: render_pairs(scene) for scene in ("colon", "abdomen")}


@pytest.mark.parametrize("scene", ["colon", "abdomen"])
def test_true_geometry_gives_much_lower_photometric_error(rendered, scene):
    torch.set_num_threads(1)
    pairs = rendered[scene]
    exact = pair_error(pairs, pairs.K)
    assert exact < 0.03

    # the whole camera 5 % off
    for factor in (0.95, 1.05):
        assert pair_error(pairs, scale_intrinsics(pairs.K, factor, factor)) > 1.3 * exact
    # one parameter 5 % off: always worse, though the colon's forward motion barely sees fx
    # (a radial flow about the principal point does not depend on the focal length)
    for name, (r, c) in zip(INTRINSICS, ENTRIES):
        for factor in (0.95, 1.05):
            K = pairs.K.clone()
            K[r, c] *= factor
            assert pair_error(pairs, K) > exact, f"{scene}: {name} x {factor}"
    # the motion 1 degree or 1 mm off about / along each camera axis (a roll about the
    # optical axis moves pixels least: ~1.4 px at the image border)
    zero = torch.zeros(1, 3)
    for axis, sign in itertools.product(range(3), (-1.0, 1.0)):
        step = torch.zeros(1, 3)
        step[0, axis] = sign
        for rotation, translation in ((step * math.radians(1.0), zero), (zero, step)):
            offset = pose_from_axis_angle(rotation, translation)
            T = offset @ pairs.T_source_from_target
            assert pair_error(pairs, pairs.K, T) > 1.5 * exact, f"{scene}: axis {axis}"


@pytest.mark.parametrize("start", [(1.2, 0.8, 0.8, 1.2), (0.8, 1.2, 1.2, 0.8)])
def test_photometric_loss_recovers_intrinsics_from_20_percent_off(rendered, start):
    torch.set_num_threads(1)
    pairs = rendered["abdomen"]
    truth = intrinsics_vector(pairs.K)
    initial = truth * torch.tensor(start)
    log_scale = torch.zeros(4, requires_grad=True)
    optimizer = torch.optim.Adam([log_scale], lr=0.02)
    # coarse to fine: blurred images widen the basin of the loss, sharp ones pin the optimum
    for sigma in (4.0, 2.0, 1.0, 0.0):
        level = blurred(pairs, sigma)
        for _ in range(50):
            K = make_intrinsics(*(initial * log_scale.exp()))
            loss = pair_error(level, K)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    relative_error = (initial * log_scale.detach().exp() / truth - 1).abs()
    errors = dict(zip(INTRINSICS, relative_error.tolist()))
    assert (relative_error < 0.01).all(), errors
