"""Evaluation metrics: depth (per-image aligned errors), pose (snippet ATE, Sim(3) APE,
rotation error) and intrinsics (percentage errors), as pure functions and torchmetrics Metrics."""

from endosfm3d.metrics.depth import (
    ALIGNMENT_MODES,
    DEPTH_COLUMNS,
    DepthMetrics,
    align_depth,
    depth_errors,
    pred_disp_to_gt_depth,
)
from endosfm3d.metrics.intrinsics import (
    FOCAL_COLUMNS,
    INTRINSICS_COLUMNS,
    IntrinsicsMetrics,
    focal_tracking,
    intrinsics_error,
    intrinsics_parameters,
)
from endosfm3d.metrics.pose import (
    PoseMetrics,
    accumulate_trajectory,
    ape_sim3_rmse,
    chain_snippets,
    rotation_angles,
    rotation_error,
    snippet_ate,
    snippet_ate_stats,
    snippet_rotation_error_stats,
    umeyama_sim3,
)

__all__ = [
    "ALIGNMENT_MODES",
    "DEPTH_COLUMNS",
    "FOCAL_COLUMNS",
    "INTRINSICS_COLUMNS",
    "DepthMetrics",
    "IntrinsicsMetrics",
    "PoseMetrics",
    "accumulate_trajectory",
    "align_depth",
    "ape_sim3_rmse",
    "chain_snippets",
    "depth_errors",
    "focal_tracking",
    "intrinsics_error",
    "intrinsics_parameters",
    "pred_disp_to_gt_depth",
    "rotation_angles",
    "rotation_error",
    "snippet_ate",
    "snippet_ate_stats",
    "snippet_rotation_error_stats",
    "umeyama_sim3",
]
