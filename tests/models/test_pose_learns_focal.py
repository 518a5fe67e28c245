"""The pose-intrinsics net learns the focal length from the photometric loss (issue 3).

Oracle setting: ground-truth depth and relative pose drive the warp, and only the K that the
net predicts enters it, so the loss can only be lowered by predicting the right camera.
"""

from __future__ import annotations

import torch

from endosfm3d.data.synthetic import SequenceConfig, render_sequence
from endosfm3d.geometry import relative_pose, warp_image
from endosfm3d.losses import masked_mean, photometric_error
from endosfm3d.models.pose import PoseIntrinsicsNet

HEIGHT, WIDTH = 64, 80
# The synthetic camera has fx = 0.82 x its render width, 2.5 % from the net's initial
# 0.8 W; cropping a 100 px wide render to 80 px gives fx = 82 px = 1.025 W (and fy = 1.02 H).
RENDER_WIDTH = 100
# (target, source) pairs one and two frames apart in both directions
PAIRS = [(t, t + gap) for t in (2, 5) for gap in (-2, -1, 1, 2)]
STEPS = 60


def _cropped_sequence():
    """Frames, depths, c2w poses and K of an abdomen sequence cropped to HEIGHT x WIDTH."""
    config = SequenceConfig(
        scene="abdomen",
        num_frames=8,
        height=HEIGHT,
        width=RENDER_WIDTH,
        specular=False,
        vignetting=False,
        seed=0,
    )
    sequence = render_sequence(config)
    left = (RENDER_WIDTH - WIDTH) // 2
    columns = slice(left, left + WIDTH)
    K = sequence.intrinsics[0].clone()
    # continuous pixel coordinates: a crop only moves the principal point
    K[0, 2] -= left
    return sequence.images[..., columns], sequence.depths[..., columns], sequence.poses, K


def _focal_errors(K_pred, K_true):
    """Relative errors (B,) of the predicted fx and fy."""
    return (K_pred[:, 0, 0] / K_true[0, 0] - 1).abs(), (K_pred[:, 1, 1] / K_true[1, 1] - 1).abs()


def test_pose_intrinsics_net_learns_focal_with_oracle_depth_and_pose():
    torch.set_num_threads(1)
    images, depths, poses, K_true = _cropped_sequence()
    target, source = (torch.tensor(index) for index in zip(*PAIRS))
    T_source_from_target = relative_pose(poses[source], poses[target])
    # the earlier frame goes first, as SfMLitModule.predict_motion does
    earlier = images[torch.minimum(target, source)]
    later = images[torch.maximum(target, source)]
    valid_depth = depths[target] > 0

    torch.manual_seed(0)
    net = PoseIntrinsicsNet(attention_after=(1, 2, 3, 4))
    with torch.no_grad():
        initial = net.eval()(earlier, later).K
    assert all((e > 0.1).all() for e in _focal_errors(initial, K_true)), initial[0]

    net.train()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(STEPS):
        K_pred = net(earlier, later).K
        warped, inside = warp_image(images[source], depths[target], T_source_from_target, K_pred)
        loss = masked_mean(photometric_error(warped, images[target]), inside * valid_depth)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    with torch.no_grad():
        learned = net.eval()(earlier, later).K
    fx_error, fy_error = _focal_errors(learned, K_true)
    assert (fx_error < 0.05).all() and (fy_error < 0.05).all(), (fx_error, fy_error)
