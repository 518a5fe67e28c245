"""The one documented place for batch keys and model outputs.

Every dataset returns a ``dict`` per sample with the keys below (default collation stacks
them); :class:`Batch` is the typed view the LightningModule works with.

Image and camera conventions used everywhere in endosfm3d:

* Images are float RGB in [0, 1], shape (3, H, W); no mean/std normalisation in the data
  (networks that want ImageNet statistics normalise internally).
* Pixel coordinates are *continuous*: the centre of pixel (row i, column j) is at
  (u, v) = (j + 0.5, i + 0.5), so the image spans [0, W] x [0, H]. K maps camera rays to
  these coordinates. With this convention resizing an image by s scales K's first two rows
  by exactly s, and sampling uses ``grid_sample(..., align_corners=False)``.
* K is a 3x3 pinhole matrix in pixels of the image it accompanies.
* Poses are 4x4 camera-to-world matrices; relative poses ``T_target_from_source`` map
  points in the source camera frame into the target camera frame.
* Depth is z along the optical axis in millimetres; 0 marks invalid ground truth.

Sample keys (F = number of frame ids, S = number of scales):

========== ====================== =====================================================
key        shape                  meaning
========== ====================== =====================================================
frames     (F, 3, H, W)           frames in ``frame_ids`` order (target first), for losses
frames_aug (F, 3, H, W)           the same with colour augmentation, network input
K          (S, 3, 3)              intrinsics at each scale (scale s = resolution / 2**s)
inv_K      (S, 3, 3)              their inverses
depth_gt   (1, H, W)              optional: GT depth of the target frame (0 = invalid)
pose_gt    (F, 4, 4)              optional: GT camera-to-world pose of every frame
index      ()                     position of the sample in its split
========== ====================== =====================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

FRAMES = "frames"
FRAMES_AUG = "frames_aug"
K = "K"
INV_K = "inv_K"
DEPTH_GT = "depth_gt"
POSE_GT = "pose_gt"
INDEX = "index"

REQUIRED_KEYS = (FRAMES, FRAMES_AUG, K, INV_K, INDEX)


@dataclass
class Batch:
    """A collated batch: the sample keys above with a leading batch dimension B."""

    frames: Tensor
    frames_aug: Tensor
    K: Tensor
    inv_K: Tensor
    index: Tensor
    depth_gt: Tensor | None = None
    pose_gt: Tensor | None = None

    @classmethod
    def from_dict(cls, sample: dict) -> Batch:
        missing = [k for k in REQUIRED_KEYS if k not in sample]
        if missing:
            raise KeyError(f"batch is missing keys {missing}; see endosfm3d.batch for the layout")
        return cls(
            frames=sample[FRAMES],
            frames_aug=sample[FRAMES_AUG],
            K=sample[K],
            inv_K=sample[INV_K],
            index=sample[INDEX],
            depth_gt=sample.get(DEPTH_GT),
            pose_gt=sample.get(POSE_GT),
        )

    @property
    def target(self) -> Tensor:
        """Target frame (B, 3, H, W)."""
        return self.frames[:, 0]

    @property
    def num_scales(self) -> int:
        return self.K.shape[1]


@dataclass
class SfMOutput:
    """What one forward pass of the SfM model produces for a batch.

    Attributes:
        disparities: per scale, sigmoid disparity (B, 1, H / 2**s, W / 2**s).
        depths: per scale, depth from ``disp_to_depth`` upsampled to full resolution.
        poses: per source frame id, ``T_target_from_source`` (B, 4, 4).
        K: intrinsics used for warping at full resolution (B, 3, 3).
        K_pred: intrinsics predicted by the pose-intrinsics head (B, 3, 3), if any.
        warped: per (source frame id, scale), the source image warped into the target (B, 3, H, W).
        extras: everything the optional flow networks add (flows, masks, refined images).
    """

    disparities: list[Tensor]
    depths: list[Tensor]
    poses: dict[int, Tensor] = field(default_factory=dict)
    K: Tensor | None = None
    K_pred: Tensor | None = None
    warped: dict[tuple[int, int], Tensor] = field(default_factory=dict)
    extras: dict = field(default_factory=dict)
