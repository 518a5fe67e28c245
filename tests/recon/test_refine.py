"""Test-time refinement recovers the intrinsics of a synthetic video from a 15 % wrong start.

The model is a real SfMLitModule whose depth net returns ground-truth disparity and whose
pose net returns the ground-truth motion with a learnable K (4 parameters, normalised by
the image size), so refinement runs the same code as with trained networks: the
NetworkPredictor, the batch layout and the model's own objective.
"""

import json

import pytest
import torch
from calibration_oracles import MAX_DEPTH, MIN_DEPTH, as_disparity
from conftest import FrameLookup, write_video
from kornia.geometry.conversions import rotation_matrix_to_axis_angle
from torch import nn

from endosfm3d.data.synthetic.renderer import SequenceConfig, render_sequence
from endosfm3d.geometry import make_intrinsics, relative_pose
from endosfm3d.lit_module import SfMLitModule
from endosfm3d.losses import Objective, PhotometricReprojection
from endosfm3d.models.pose.pose_intrinsics import PoseIntrinsicsOutput
from endosfm3d.recon import FrameSource, NetworkPredictor, ReconstructOptions, reconstruct
from endosfm3d.recon.refine import sample_pool


class GroundTruthDepthNet(nn.Module):
    """Disparity (one scale) whose disp_to_depth is the GT depth; misses map to MAX_DEPTH."""

    def __init__(self, sequence, lookup):
        super().__init__()
        self.sequence, self.lookup = sequence, lookup

    def forward(self, images):
        depth = self.sequence.depths[self.lookup(images)].to(images)
        depth = torch.where(
            depth > 0, depth.clamp(MIN_DEPTH, MAX_DEPTH), torch.full_like(depth, MAX_DEPTH)
        )
        return [as_disparity(depth)]


class GroundTruthMotionLearnableK(nn.Module):
    """GT ``T_b_from_a`` for the pair (a, b) and K from 4 learnable normalised parameters."""

    def __init__(self, sequence, lookup, K_init):
        super().__init__()
        self.sequence, self.lookup = sequence, lookup
        self.height, self.width = sequence.images.shape[-2:]
        self.normalised = nn.Parameter(
            torch.stack(
                [
                    K_init[0, 0] / self.width,
                    K_init[1, 1] / self.height,
                    K_init[0, 2] / self.width,
                    K_init[1, 2] / self.height,
                ]
            )
        )

    def forward(self, a, b):
        i, j = self.lookup(a), self.lookup(b)
        T = relative_pose(self.sequence.poses[j], self.sequence.poses[i]).to(a)
        fx, fy, cx, cy = self.normalised
        K = make_intrinsics(fx * self.width, fy * self.height, cx * self.width, cy * self.height)
        return PoseIntrinsicsOutput(
            rotation_matrix_to_axis_angle(T[:, :3, :3]), T[:, :3, 3], K.expand(len(i), 3, 3)
        )


@pytest.fixture(scope="module")
def plain_video(tmp_path_factory):
    # no specular highlights or vignetting: brightness constancy holds up to the light falloff
    sequence = render_sequence(
        SequenceConfig(
            scene="colon",
            num_frames=20,
            height=64,
            width=80,
            seed=1,
            specular=False,
            vignetting=False,
        )
    )
    return sequence, write_video(tmp_path_factory.mktemp("plain") / "plain.mp4", sequence.images)


def test_refinement_moves_K_towards_the_truth(plain_video, tmp_path):
    sequence, path = plain_video
    source = FrameSource(path)
    lookup = FrameLookup(source)
    K_true = sequence.intrinsics[0]
    K_init = make_intrinsics(
        *(
            K_true[r, c] * s
            for (r, c), s in zip([(0, 0), (1, 1), (0, 2), (1, 2)], [1.15, 1.15, 0.85, 1.15])
        )
    )
    model = SfMLitModule(
        GroundTruthDepthNet(sequence, lookup),
        GroundTruthMotionLearnableK(sequence, lookup, K_init),
        intrinsics="predicted",
        objective=Objective({"photometric": PhotometricReprojection()}),
    )
    options = ReconstructOptions(refine_steps=60, refine_lr=0.01, progress=False, device="cpu")
    summary = reconstruct(source, NetworkPredictor(model), tmp_path / "out", options)

    estimate = json.loads((tmp_path / "out" / "intrinsics.json").read_text())["sequence_estimate"]
    for name, (r, c) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
        before = abs(float(K_init[r, c] - K_true[r, c]))
        after = abs(estimate[name] - float(K_true[r, c]))
        assert after < 0.5 * before, f"{name}: error {before:.2f} -> {after:.2f} px"
    assert summary["refinement"]["loss_last"] < summary["refinement"]["loss_first"]


def test_refinement_without_predicted_K_keeps_the_given_K(plain_video, tmp_path):
    sequence, path = plain_video
    source = FrameSource(path)
    lookup = FrameLookup(source)
    K_true = sequence.intrinsics[0]
    model = SfMLitModule(
        GroundTruthDepthNet(sequence, lookup),
        GroundTruthMotionLearnableK(sequence, lookup, 1.15 * K_true),
        intrinsics="fixed",
    )
    given = [70.0, 66.0, 41.0, 31.0]
    options = ReconstructOptions(refine_steps=3, K=given, progress=False, device="cpu", mask="none")
    reconstruct(source, NetworkPredictor(model), tmp_path / "out", options)
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    assert intrinsics["source"] == "user"
    assert [intrinsics["K"][k] for k in ("fx", "fy", "cx", "cy")] == pytest.approx(given)
    # the K head is not used with fixed K, so its parameters get no gradient
    assert torch.allclose(model.pose.normalised[0] * 80, 1.15 * K_true[0, 0])


def test_sample_pool_spreads_targets_inside_the_valid_range():
    assert sample_pool(10, (0, -1, 1), 64) == list(range(1, 9))
    pool = sample_pool(1000, (0, -1, 1), 5)
    assert pool[0] == 1 and pool[-1] == 998 and len(pool) == 5
    with pytest.raises(ValueError, match="only 2 frames"):
        sample_pool(2, (0, -1, 1), 4)
