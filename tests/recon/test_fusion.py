"""Voxel accumulation, multi-view consistency and outlier removal."""

import pytest
import torch

from endosfm3d.geometry import make_intrinsics
from endosfm3d.recon.fusion import (
    OPEN3D_HINT,
    TSDFMesh,
    VoxelCloud,
    consistent_pixels,
    frame_points,
    remove_statistical_outliers,
    require_open3d,
)


def test_voxel_cloud_averages_points_and_colours_per_voxel():
    cloud = VoxelCloud(voxel_size=1.0, merge_every=2)
    cloud.add(
        torch.tensor([[0.2, 0.2, 0.2], [0.6, 0.8, 0.4]]), torch.tensor([[1.0, 0, 0], [0, 1.0, 0]])
    )
    cloud.add(torch.tensor([[-0.5, 3.5, 2.0]]), torch.tensor([[0, 0, 1.0]]))
    cloud.add(torch.tensor([[0.7, 0.5, 0.9]]), torch.tensor([[0, 0, 1.0]]))
    points, colours, counts = cloud.result()
    order = torch.argsort(counts)
    assert counts[order].tolist() == [1.0, 3.0]
    assert torch.allclose(points[order[1]], torch.tensor([0.5, 0.5, 0.5], dtype=torch.float64))
    assert torch.allclose(colours[order[1]], torch.tensor([1, 1, 1], dtype=torch.float64) / 3)
    assert torch.allclose(points[order[0]], torch.tensor([-0.5, 3.5, 2.0], dtype=torch.float64))


def test_voxel_cloud_stays_under_max_points_by_coarsening():
    g = torch.Generator().manual_seed(0)
    cloud = VoxelCloud(voxel_size=0.01, max_points=500, merge_every=1000)
    for _ in range(5):
        points = torch.rand(2000, 3, generator=g)
        cloud.add(points, points)
        assert len(cloud) <= 500
    points, colours, counts = cloud.result()
    # points fill the unit cube: 0.08 gives 13^3 voxels (too many), 0.16 gives at most 7^3
    assert cloud.voxel_size == pytest.approx(0.16)
    assert 300 < len(points) <= 7**3
    assert counts.sum() == 10_000
    # colours equal positions here, so the averaged colour must equal the averaged point
    assert torch.allclose(points, colours)


def _plane_depth(z: float, h: int = 16, w: int = 20) -> torch.Tensor:
    return torch.full((1, h, w), z)


def test_consistent_pixels_keep_agreeing_and_drop_wrong_depth():
    K = make_intrinsics(*torch.tensor([20.0, 20.0, 10.0, 8.0]))
    c2w = torch.eye(4)
    neighbour = torch.eye(4)
    neighbour[0, 3] = 1.0  # one unit to the right, plane at z = 10 stays at z = 10
    depth = _plane_depth(10.0)
    depth[0, 5:8, 5:8] = 7.0  # a blob off the plane: no neighbour sees it there
    keep = consistent_pixels(depth, c2w, K, [_plane_depth(10.0)], [neighbour], tol=0.05)
    assert not keep[5:8, 5:8].any()
    # the neighbour moved right, so the scene shifts 2 px left in it: the first two columns
    # project outside and cannot agree
    assert not keep[:, :2].any()
    assert keep[10:, 2:].all()
    assert consistent_pixels(depth, c2w, K, [], []).all()


def test_frame_points_back_project_with_the_pose():
    K = make_intrinsics(*torch.tensor([20.0, 20.0, 10.0, 8.0]))
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    keep = torch.zeros(16, 20, dtype=torch.bool)
    keep[8, 10] = True  # pixel centre (10.5, 8.5): ray (0.025, 0.025, 1)
    points, colours = frame_points(_plane_depth(4.0), torch.ones(3, 16, 20), c2w, K, keep)
    assert torch.allclose(points, torch.tensor([[1.1, 2.1, 7.0]], dtype=torch.float64))
    assert colours.shape == (1, 3)


def test_statistical_outliers_are_removed():
    g = torch.Generator().manual_seed(0)
    points = torch.cat([torch.rand(500, 3, generator=g), torch.tensor([[10.0, 10.0, 10.0]])])
    keep = remove_statistical_outliers(points, neighbours=8, std_ratio=2.0)
    assert not keep[-1] and keep[:-1].float().mean() > 0.95


def test_mesh_needs_open3d_with_a_clear_message():
    try:
        import open3d  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="endosfm3d\\[mesh\\]"):
            require_open3d()
        with pytest.raises(ImportError, match="pip install"):
            TSDFMesh(0.5)
        assert "open3d" in OPEN3D_HINT
    else:
        pytest.skip("Open3D is installed; the missing-package error cannot be observed")
