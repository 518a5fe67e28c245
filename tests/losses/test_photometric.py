import pytest
import torch

from endosfm3d.losses import (
    edge_aware_smoothness,
    masked_mean,
    min_reprojection,
    photometric_error,
    ssim_dissimilarity,
)


def test_photometric_zero_for_identical_images():
    x = torch.rand(2, 3, 8, 8)
    assert photometric_error(x, x).abs().max() < 1e-6


def test_photometric_l1_only_is_mean_absolute_difference():
    x = torch.zeros(1, 3, 4, 4)
    y = torch.full((1, 3, 4, 4), 0.5)
    assert torch.allclose(photometric_error(x, y, alpha=0.0), torch.full((1, 1, 4, 4), 0.5))


def test_ssim_known_value_constant_images():
    # constant images: sigmas are 0, SSIM = (2 a b + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.2, 0.6, 0.01**2
    ssim = (2 * a * b + c1) / (a * a + b * b + c1)
    f64 = {"dtype": torch.float64}
    d = ssim_dissimilarity(torch.full((1, 1, 5, 5), a, **f64), torch.full((1, 1, 5, 5), b, **f64))
    assert torch.allclose(d, torch.full_like(d, (1 - ssim) / 2), atol=1e-9)


def test_ssim_matches_hand_computed_window_statistics():
    torch.manual_seed(0)
    x, y = torch.rand(1, 2, 5, 6, dtype=torch.float64), torch.rand(1, 2, 5, 6, dtype=torch.float64)
    c1, c2 = 0.01**2, 0.03**2
    d = ssim_dissimilarity(x, y)
    # an interior pixel and a corner, whose window is mirrored (reflection: -1 -> 1)
    for ch, i, j in ((1, 2, 3), (0, 0, 0)):
        rows = [abs(r) for r in (i - 1, i, i + 1)]
        cols = [abs(c) for c in (j - 1, j, j + 1)]
        wx = torch.stack([x[0, ch, r, c] for r in rows for c in cols])
        wy = torch.stack([y[0, ch, r, c] for r in rows for c in cols])
        mx, my = wx.mean(), wy.mean()
        vx, vy = (wx * wx).mean() - mx**2, (wy * wy).mean() - my**2
        cov = (wx * wy).mean() - mx * my
        ssim = (2 * mx * my + c1) * (2 * cov + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
        assert d[0, ch, i, j].item() == pytest.approx(((1 - ssim) / 2).item(), abs=1e-12)


def test_ssim_under_bf16_autocast_matches_float32():
    torch.manual_seed(0)
    x, y = torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = ssim_dissimilarity(x, y)
    assert mixed.dtype == torch.float32
    torch.testing.assert_close(mixed, ssim_dissimilarity(x, y), rtol=0, atol=1e-6)


def test_photometric_alpha_mixes_terms():
    x, y = torch.rand(1, 3, 6, 6), torch.rand(1, 3, 6, 6)
    l1 = (x - y).abs().mean(1, keepdim=True)
    ssim = ssim_dissimilarity(x, y).mean(1, keepdim=True)
    assert torch.allclose(photometric_error(x, y, 0.85), 0.85 * ssim + 0.15 * l1)


def test_min_reprojection_and_automask():
    e1 = torch.tensor([1.0, 0.2]).view(1, 1, 1, 2)
    e2 = torch.tensor([0.5, 0.9]).view(1, 1, 1, 2)
    value, mask = min_reprojection([e1, e2])
    assert value.flatten().tolist() == pytest.approx([0.5, 0.2]) and mask.all()
    identity = [torch.tensor([0.1, 5.0]).view(1, 1, 1, 2)] * 2
    value, mask = min_reprojection([e1, e2], identity)
    assert mask.flatten().tolist() == [0.0, 1.0]


def test_masked_mean():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 1, 2, 2)
    m = torch.tensor([1.0, 0.0, 0.0, 1.0]).view(1, 1, 2, 2)
    assert masked_mean(x, m).item() == pytest.approx(2.5)


def test_masked_mean_per_sample_gives_each_sample_its_own_mean_and_an_empty_mask_zero():
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], [1.0, 1.0, 1.0, 1.0]])
    m = torch.tensor([[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    x, m = x.view(3, 1, 2, 2), m.view(3, 1, 2, 2)
    means = masked_mean(x, m, dim=(1, 2, 3))
    torch.testing.assert_close(means, torch.tensor([2.5, 7.0, 0.0]))
    # a mask broadcast over channels, and no mask: the plain per-sample mean
    two = torch.cat([x, 2 * x], 1)
    torch.testing.assert_close(masked_mean(two, m, dim=(1, 2, 3)), torch.tensor([3.75, 10.5, 0.0]))
    torch.testing.assert_close(masked_mean(x, None, dim=(1, 2, 3)), x.mean((1, 2, 3)))


def test_smoothness_zero_for_constant_disparity_and_hand_value():
    image = torch.rand(1, 3, 6, 6)
    assert edge_aware_smoothness(torch.full((1, 1, 6, 6), 0.3), image) == 0
    # a disparity ramp 1, 2, 3 along x over a flat image: normalised by its mean 2, each
    # x-difference is 0.5 with weight 1; y-differences are 0
    disp = torch.tensor([1.0, 2.0, 3.0]).repeat(3, 1).view(1, 1, 3, 3)
    flat = torch.zeros(1, 3, 3, 3)
    assert torch.isclose(edge_aware_smoothness(disp, flat), torch.tensor(0.5))
