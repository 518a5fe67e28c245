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
* Ground-truth poses (``pose_gt``) are 4x4 camera-to-world matrices. A relative pose is
  named after what it maps: ``T_a_from_b`` takes points in camera b's frame into camera a's.
  The model predicts ``T_source_from_target``, the motion that
  ``geometry.warp_image(source, depth, T_source_from_target, K)`` needs to bring a source
  frame into the target view.
* Depth is z along the optical axis in millimetres; 0 marks invalid ground truth.

Sample keys (F = number of frame ids, S = number of scales):

============ ====================== =====================================================
key          shape                  meaning
============ ====================== =====================================================
frames       (F, 3, H, W)           frames in ``frame_ids`` order (target first), for losses
frames_aug   (F, 3, H, W)           the same with colour augmentation, network input
K            (S, 3, 3)              intrinsics at each scale (scale s = resolution / 2**s)
inv_K        (S, 3, 3)              their inverses
K_frames     (F, 3, 3)              optional: every frame's own K at scale 0, in
                                    ``frame_ids`` order (row 0 = ``K[0]``); it differs
                                    from ``K[0]`` only for a camera that zooms, where the
                                    dataset's K warps each source with its own K
depth_gt     (1, H, W)              optional: GT depth of the target frame (0 = invalid)
pose_gt      (F, 4, 4)              optional: GT camera-to-world pose of every frame
index        ()                     position of the sample in its split
camera       ()                     optional: which learnable camera (``model.camera``)
                                    filmed the sample; -1 or absent = an unseen camera
frame_number (F,)                   optional: every frame's number in its video, in
                                    ``frame_ids`` order (a zooming camera's per-frame
                                    zoom, ``model.camera.zoom_frames``, is looked up by it)
============ ====================== =====================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

FRAMES = "frames"
FRAMES_AUG = "frames_aug"
K = "K"
INV_K = "inv_K"
K_FRAMES = "K_frames"
DEPTH_GT = "depth_gt"
POSE_GT = "pose_gt"
INDEX = "index"
CAMERA = "camera"
FRAME_NUMBER = "frame_number"

REQUIRED_KEYS = (FRAMES, FRAMES_AUG, K, INV_K, INDEX)


@dataclass
class Batch:
    """A collated batch: the sample keys above with a leading batch dimension B."""

    frames: Tensor
    frames_aug: Tensor
    K: Tensor
    inv_K: Tensor
    index: Tensor
    K_frames: Tensor | None = None
    depth_gt: Tensor | None = None
    pose_gt: Tensor | None = None
    camera: Tensor | None = None
    frame_number: Tensor | None = None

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
            K_frames=sample.get(K_FRAMES),
            depth_gt=sample.get(DEPTH_GT),
            pose_gt=sample.get(POSE_GT),
            camera=sample.get(CAMERA),
            frame_number=sample.get(FRAME_NUMBER),
        )


@dataclass
class SfMOutput:
    """What one forward pass of the SfM model produces for a batch.

    Attributes:
        disparities: per scale s, the depth net's sigmoid disparity (B, 1, H / 2**s, W / 2**s).
        depths: per scale s, ``disp_to_depth`` of that disparity bilinearly upsampled to full
            resolution, (B, 1, H, W).
        poses: per source frame id (offset), ``T_source_from_target`` (B, 4, 4): maps points in
            the target camera's frame into the source camera's (see the module docstring).
        K: the target's intrinsics the warp used, at full resolution (B, 3, 3): the batch's
            scale-0 K unless the model estimates intrinsics.
        K_pred: the pose net's intrinsics-head K (B, 3, 3), averaged over the source pairs; set
            whether or not the warp uses it.
        warped: per (source frame id, scale s), the source image warped into the target view
            with ``depths[s]``, (B, 3, H, W); with ``model.photometric_pyramid`` scale s > 0 is
            warped at that scale's resolution instead (the source area-downsampled, the depth
            of ``disparities[s]``), (B, 3, H / 2**s, W / 2**s).
        extras: further per-pair tensors, keyed by tuples that start with their name. The model
            always writes ``("valid", source frame id, scale s)``: the warp-validity mask
            of ``warped[(source frame id, s)]``'s size, 1 where the sample fell inside the
            source image in front of the camera.
    """

    disparities: list[Tensor]
    depths: list[Tensor]
    poses: dict[int, Tensor] = field(default_factory=dict)
    K: Tensor | None = None
    K_pred: Tensor | None = None
    warped: dict[tuple[int, int], Tensor] = field(default_factory=dict)
    extras: dict = field(default_factory=dict)
