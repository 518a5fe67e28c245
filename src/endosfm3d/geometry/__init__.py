"""Pure geometry: pinhole and omnidirectional cameras, rigid motion and image warping."""

from endosfm3d.geometry.camera import (
    MAX_DEPTH,
    MIN_DEPTH,
    backproject,
    disp_to_depth,
    intrinsics_from_normalized,
    intrinsics_pyramid,
    make_intrinsics,
    pixel_grid,
    project,
    scale_intrinsics,
)
from endosfm3d.geometry.direct_alignment import MotionRefinement
from endosfm3d.geometry.omnidirectional import (
    ScaramuzzaCamera,
    scaramuzza_project,
    scaramuzza_unproject,
    undistortion_maps,
)
from endosfm3d.geometry.pose import (
    compose,
    invert_pose,
    pose_from_axis_angle,
    relative_pose,
    transform_points,
)
from endosfm3d.geometry.warp import (
    pyramid_level,
    reproject,
    sample,
    warp_by_flow,
    warp_image,
)

__all__ = [
    "MAX_DEPTH",
    "MIN_DEPTH",
    "MotionRefinement",
    "ScaramuzzaCamera",
    "backproject",
    "compose",
    "disp_to_depth",
    "intrinsics_from_normalized",
    "intrinsics_pyramid",
    "invert_pose",
    "make_intrinsics",
    "pixel_grid",
    "pose_from_axis_angle",
    "project",
    "pyramid_level",
    "relative_pose",
    "reproject",
    "sample",
    "scale_intrinsics",
    "scaramuzza_project",
    "scaramuzza_unproject",
    "transform_points",
    "undistortion_maps",
    "warp_by_flow",
    "warp_image",
]
