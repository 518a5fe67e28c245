"""Pose-Intrinsics Net (ResNet or MHA-ResNet) and per-sequence intrinsics aggregation."""

from endosfm3d.models.pose.attention import SpatialMultiHeadAttention
from endosfm3d.models.pose.intrinsics_estimate import aggregate_intrinsics
from endosfm3d.models.pose.pose_intrinsics import (
    PoseIntrinsicsNet,
    PoseIntrinsicsOutput,
    image_unit_factors,
)

__all__ = [
    "PoseIntrinsicsNet",
    "PoseIntrinsicsOutput",
    "SpatialMultiHeadAttention",
    "aggregate_intrinsics",
    "image_unit_factors",
]
