"""Fusing per-frame depth into one coloured point cloud (and optionally a TSDF mesh).

Filtering, in order:

1. depth range and endoscope mask (invalid pixels are 0 in the depth maps);
2. multi-view consistency (:func:`consistent_pixels`): a pixel is kept when its 3D point,
   projected into at least ``min_views`` neighbouring frames, lands inside their valid
   depth with a relative depth difference below ``tol`` (this also drops the "flying"
   pixels at depth edges, whose interpolated neighbour depth disagrees);
3. voxel downsampling while accumulating (:class:`VoxelCloud`): one point per voxel, the
   mean of the points that fell into it, so memory stays bounded by the scene volume;
   when the voxel count exceeds ``max_points`` the voxel size doubles;
4. statistical outlier removal on the final cloud (:func:`remove_statistical_outliers`).

Units are those of the depth (mm under the ``disp_to_depth`` convention, up to the
unknown scale of monocular SfM).
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import Tensor

from endosfm3d.geometry import (
    MAX_DEPTH,
    backproject,
    invert_pose,
    project,
    sample,
    transform_points,
)
from endosfm3d.metrics import intrinsics_parameters

log = logging.getLogger(__name__)

# voxel indices are packed in 21 bits per axis around the origin
_AXIS_BITS = 21
_AXIS_OFFSET = 2 ** (_AXIS_BITS - 1)

OPEN3D_HINT = "mesh=true needs Open3D: pip install 'endosfm3d[mesh]' (or pip install open3d)"


class VoxelCloud:
    """Running voxel-grid average of coloured points, bounded in size.

    Points are buffered and merged into the grid once ``merge_every`` are pending, so
    each merge costs one sort of at most ``max_points + merge_every`` keys.

    Args:
        voxel_size: voxel edge length in the points' units.
        max_points: most voxels kept; beyond, the voxel size doubles (logged).
        merge_every: pending points that trigger a merge.
    """

    def __init__(self, voxel_size: float, max_points: int = 1_000_000, merge_every: int = 1 << 20):
        if voxel_size <= 0 or max_points < 1:
            raise ValueError(
                f"voxel_size must be > 0 and max_points >= 1, got {voxel_size}, {max_points}"
            )
        self.voxel_size = float(voxel_size)
        self.max_points = max_points
        self.merge_every = merge_every
        self._sums = torch.zeros(0, 6, dtype=torch.float64)
        self._counts = torch.zeros(0, dtype=torch.float64)
        self._pending: list[Tensor] = []
        self._num_pending = 0

    def add(self, points: Tensor, colours: Tensor) -> None:
        """Add (N, 3) points with (N, 3) colours."""
        if points.shape != colours.shape or points.shape[-1:] != (3,):
            raise ValueError(
                f"points {tuple(points.shape)} and colours {tuple(colours.shape)} must be (N, 3)"
            )
        if not len(points):
            return
        self._pending.append(torch.cat([points, colours], 1).detach().cpu().double())
        self._num_pending += len(points)
        if self._num_pending >= self.merge_every:
            self._merge()

    def _keys(self, xyz: Tensor) -> Tensor:
        index = torch.floor(xyz / self.voxel_size).long() + _AXIS_OFFSET
        limit = 2**_AXIS_BITS - 1
        if (index < 0).any() or (index > limit).any():
            log.warning(
                "points beyond %g units from the origin are clamped to the grid edge",
                _AXIS_OFFSET * self.voxel_size,
            )
            index = index.clamp(0, limit)
        return (index[:, 0] << (2 * _AXIS_BITS)) | (index[:, 1] << _AXIS_BITS) | index[:, 2]

    def _reduce(self, sums: Tensor, counts: Tensor) -> tuple[Tensor, Tensor]:
        keys = self._keys(sums[:, :3] / counts[:, None])
        unique, inverse = torch.unique(keys, return_inverse=True)
        new_sums = sums.new_zeros(len(unique), 6).index_add_(0, inverse, sums)
        new_counts = counts.new_zeros(len(unique)).index_add_(0, inverse, counts)
        return new_sums, new_counts

    def _merge(self) -> None:
        if self._pending:
            pending = torch.cat(self._pending)
            self._pending, self._num_pending = [], 0
            sums = torch.cat([self._sums, pending])
            counts = torch.cat([self._counts, pending.new_ones(len(pending))])
            self._sums, self._counts = self._reduce(sums, counts)
        while len(self._counts) > self.max_points:
            self.voxel_size *= 2.0
            log.info(
                "point cloud over %d voxels: voxel size doubled to %g",
                self.max_points,
                self.voxel_size,
            )
            self._sums, self._counts = self._reduce(self._sums, self._counts)

    def __len__(self) -> int:
        self._merge()
        return len(self._counts)

    def result(self) -> tuple[Tensor, Tensor, Tensor]:
        """Points (M, 3) float64, colours (M, 3) and counts (M,) of the voxels."""
        self._merge()
        mean = self._sums / self._counts[:, None]
        return mean[:, :3], mean[:, 3:], self._counts.clone()


def consistent_pixels(
    depth: Tensor,
    c2w: Tensor,
    K: Tensor,
    neighbour_depths: list[Tensor],
    neighbour_c2ws: list[Tensor],
    tol: float = 0.05,
    min_views: int = 1,
) -> Tensor:
    """Pixels of one frame whose depth agrees with neighbouring frames.

    Args:
        depth: (1, H, W) depth of the frame, 0 = invalid.
        c2w: (4, 4) its camera-to-world pose.
        K: (3, 3) intrinsics (shared by the frames).
        neighbour_depths, neighbour_c2ws: the neighbours' (1, H, W) depths and (4, 4) poses.
        tol: largest relative depth difference ``|z - z_n| / z_n``.
        min_views: neighbours that must agree (capped at their number; with no neighbour
            every valid pixel is kept).

    Returns:
        (H, W) bool.
    """
    valid = depth[0] > 0
    if not neighbour_depths:
        return valid
    _, h, w = depth.shape
    K = K.to(depth)
    points = backproject(depth[None], torch.linalg.inv(K)[None])
    agree = torch.zeros(h, w, dtype=torch.long, device=depth.device)
    for depth_n, c2w_n in zip(neighbour_depths, neighbour_c2ws):
        T = (invert_pose(c2w_n.double()) @ c2w.double()).to(depth)
        pixels, z = project(transform_points(T[None], points), K[None])
        # bilinear samples of depth and of validity: a sample that touches an invalid pixel
        # has validity < 1 and is rejected
        depth_at = sample(depth_n[None], pixels, padding_mode="zeros")[0, 0]
        valid_at = sample((depth_n > 0).to(depth)[None], pixels, padding_mode="zeros")[0, 0]
        ok = (valid_at > 0.999) & (z[0, 0] > 0) & ((z[0, 0] - depth_at).abs() <= tol * depth_at)
        agree += ok.long()
    return valid & (agree >= min(min_views, len(neighbour_depths)))


def frame_points(
    depth: Tensor, image: Tensor, c2w: Tensor, K: Tensor, keep: Tensor
) -> tuple[Tensor, Tensor]:
    """World points (N, 3) and colours (N, 3) of the pixels ``keep`` (H, W) of one frame."""
    points = backproject(depth[None].double(), torch.linalg.inv(K.double())[None])
    world = transform_points(c2w.double()[None], points)[0]
    return world[:, keep].T, image[:, keep].T.double()


def remove_statistical_outliers(
    points: Tensor, neighbours: int = 16, std_ratio: float = 2.0
) -> Tensor:
    """Keep mask (N,) of points whose mean distance to their ``neighbours`` nearest points
    is at most the mean of that distance plus ``std_ratio`` standard deviations."""
    from scipy.spatial import cKDTree

    n = len(points)
    if n <= neighbours:
        return torch.ones(n, dtype=torch.bool)
    xyz = points.detach().cpu().double().numpy()
    distances, _ = cKDTree(xyz).query(xyz, k=neighbours + 1, workers=-1)
    mean_distance = distances[:, 1:].mean(1)
    limit = mean_distance.mean() + std_ratio * mean_distance.std()
    return torch.from_numpy(mean_distance <= limit)


def require_open3d():
    """Import Open3D or fail with the install hint."""
    try:
        import open3d
    except ImportError as error:
        raise ImportError(f"{OPEN3D_HINT} ({error})") from None
    return open3d


class TSDFMesh:
    """Open3D scalable TSDF integration of the depth maps into a coloured triangle mesh.

    Args:
        voxel_length: TSDF voxel size in depth units.
        sdf_trunc: truncation distance (default 4 voxels).
        max_depth: depths beyond are ignored.
    """

    def __init__(
        self, voxel_length: float, sdf_trunc: float | None = None, max_depth: float = MAX_DEPTH
    ):
        o3d = require_open3d()
        self.o3d = o3d
        self.max_depth = max_depth
        self.volume = o3d.pipelines.integration.ScalableTSDFVolume(
            voxel_length=voxel_length,
            sdf_trunc=sdf_trunc or 4.0 * voxel_length,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
        )

    def integrate(self, image: Tensor, depth: Tensor, c2w: Tensor, K: Tensor) -> None:
        """Add a frame: image (3, H, W) in [0, 1], depth (1, H, W) (0 = invalid), pose, K."""
        o3d = self.o3d
        _, h, w = image.shape
        colour = (image.permute(1, 2, 0).cpu().numpy() * 255.0).round().astype(np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(colour)),
            o3d.geometry.Image(np.ascontiguousarray(depth[0].cpu().numpy().astype(np.float32))),
            depth_scale=1.0,
            depth_trunc=self.max_depth,
            convert_rgb_to_intensity=False,
        )
        fx, fy, cx, cy = intrinsics_parameters(K).tolist()
        # Open3D puts pixel centres at integer coordinates, endosfm3d at j + 0.5
        intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx - 0.5, cy - 0.5)
        extrinsic = invert_pose(c2w.double()).cpu().numpy()
        self.volume.integrate(rgbd, intrinsic, extrinsic)

    def write(self, path) -> int:
        """Extract the mesh, write it (PLY by the file suffix) and return its vertex count."""
        mesh = self.volume.extract_triangle_mesh()
        mesh.compute_vertex_normals()
        if not self.o3d.io.write_triangle_mesh(str(path), mesh):
            raise OSError(f"cannot write mesh {path}")
        return len(mesh.vertices)
