import math

import pytest
import torch

from endosfm3d.geometry import (
    backproject,
    disp_to_depth,
    intrinsics_from_normalized,
    intrinsics_pyramid,
    make_intrinsics,
    pixel_grid,
    project,
    scale_intrinsics,
)


def _K(batch=1, dtype=torch.float32):
    K = make_intrinsics(
        torch.tensor(100.0, dtype=dtype),
        torch.tensor(90.0, dtype=dtype),
        torch.tensor(31.0, dtype=dtype),
        torch.tensor(25.0, dtype=dtype),
    )
    return K.expand(batch, 3, 3).clone()


def test_backproject_then_project_returns_pixel_grid():
    depth = torch.rand(2, 1, 12, 16) * 50 + 1
    K = _K(2)
    pixels, z = project(backproject(depth, torch.linalg.inv(K)), K)
    grid = pixel_grid(12, 16)[:2]
    assert torch.allclose(pixels, grid.expand(2, -1, -1, -1), atol=1e-4)
    assert torch.allclose(z, depth, rtol=1e-6)


def test_backproject_known_pinhole_value():
    # pixel (row 2, col 5) has centre (u, v) = (5.5, 2.5); at depth 10:
    # X = (5.5 - 31) * 10 / 100, Y = (2.5 - 25) * 10 / 90, Z = 10
    depth = torch.full((1, 1, 4, 8), 10.0)
    points = backproject(depth, torch.linalg.inv(_K()))
    assert points[0, :, 2, 5].tolist() == pytest.approx([-2.55, -2.5, 10.0], rel=1e-5)


def test_project_known_value():
    points = torch.tensor([1.0, -2.0, 4.0]).view(1, 3, 1, 1)
    pixels, z = project(points, _K())
    assert pixels.flatten().tolist() == pytest.approx([100 * 0.25 + 31, 90 * -0.5 + 25])
    assert z.item() == 4.0


def test_results_independent_of_batch_size():
    depth = torch.rand(3, 1, 6, 7) + 1
    K = torch.stack([_K()[0] * torch.tensor([[1.0], [1.1], [1.0]]) ** i for i in range(3)])
    inv_K = torch.linalg.inv(K)
    full = backproject(depth, inv_K)
    single = torch.cat([backproject(depth[i : i + 1], inv_K[i : i + 1]) for i in range(3)])
    assert torch.equal(full, single)


def test_scale_intrinsics_and_pyramid():
    K = _K()
    half = scale_intrinsics(K, 0.5, 0.25)
    assert half[0, 0].tolist() == [50.0, 0.0, 15.5]
    assert half[0, 1].tolist() == [0.0, 22.5, 6.25]
    assert half[0, 2].tolist() == [0.0, 0.0, 1.0]
    Ks, inv_Ks = intrinsics_pyramid(K[0], 4)
    assert Ks.shape == (4, 3, 3)
    for s in range(4):
        assert torch.allclose(Ks[s, :2], K[0, :2] / 2**s)
        assert torch.allclose(inv_Ks[s] @ Ks[s], torch.eye(3), atol=1e-6)


def test_scaled_intrinsics_project_consistently_with_resized_image():
    # A point projecting to the centre of pixel (1, 1) of a 4x4 image lies at the shared
    # corner of pixels (2..3, 2..3) of the 8x8 image: continuous coordinates scale exactly.
    K4 = make_intrinsics(*[torch.tensor(v) for v in (4.0, 4.0, 2.0, 2.0)])[None]
    point = torch.tensor([-0.125, -0.125, 1.0]).view(1, 3, 1, 1)
    p4, _ = project(point, K4)
    p8, _ = project(point, scale_intrinsics(K4, 2, 2))
    assert p4.flatten().tolist() == [1.5, 1.5]
    assert p8.flatten().tolist() == [3.0, 3.0]


def test_normalized_intrinsics_scared_values():
    K_norm = torch.tensor([[0.82, 0, 0.5], [0, 1.02, 0.5], [0, 0, 1]])
    K = intrinsics_from_normalized(K_norm, 256, 320)
    assert K[0, 0].item() == pytest.approx(262.4)
    assert K[1, 1].item() == pytest.approx(261.12)
    assert (K[0, 2].item(), K[1, 2].item()) == (160.0, 128.0)


def test_disp_to_depth_range_and_formula():
    disp = torch.tensor([0.0, 1.0, 0.5])
    scaled, depth = disp_to_depth(disp, 0.1, 150)
    assert depth[0].item() == pytest.approx(150.0)
    assert depth[1].item() == pytest.approx(0.1)
    expected = 1 / (1 / 150 + (10 - 1 / 150) * 0.5)
    assert depth[2].item() == pytest.approx(expected)
    assert torch.allclose(scaled * depth, torch.ones(3))
    assert not math.isnan(depth.sum().item())
