import torch
from torch.autograd import gradcheck

from endosfm3d.geometry import (
    make_intrinsics,
    pose_from_axis_angle,
    sample,
    warp_by_flow,
    warp_image,
)


def _K(dtype=torch.float32):
    vals = [torch.tensor(v, dtype=dtype) for v in (20.0, 20.0, 8.0, 6.0)]
    return make_intrinsics(*vals)[None]


def test_identity_warp_returns_image_exactly():
    # align_corners=False with centres at j + 0.5 maps every pixel onto itself
    image = torch.rand(1, 3, 12, 16)
    depth = torch.rand(1, 1, 12, 16) * 5 + 1
    warped, valid = warp_image(image, depth, torch.eye(4)[None], _K())
    assert torch.allclose(warped, image, atol=1e-5)
    assert valid.all()


def test_sampling_convention_integer_shift():
    image = torch.arange(20.0).view(1, 1, 4, 5)
    flow = torch.zeros(1, 2, 4, 5)
    flow[:, 0] = 1.0
    shifted = warp_by_flow(image, flow)
    assert torch.equal(shifted[..., :4], image[..., 1:])
    # at pixel (row 2, col 3), continuous position (3.5, 2.5) is the pixel centre itself
    point = torch.tensor([3.5, 2.5]).view(1, 2, 1, 1)
    assert sample(image, point).item() == image[0, 0, 2, 3].item()


def test_lateral_translation_shifts_by_f_t_over_z():
    # a fronto-parallel plane at z = 10 and a camera moved by +1 along x: the source pixel
    # of each target pixel is f * t / z = 2 px to the left
    image = torch.rand(1, 1, 12, 16)
    depth = torch.full((1, 1, 12, 16), 10.0)
    T = pose_from_axis_angle(torch.zeros(1, 3), torch.tensor([[-1.0, 0.0, 0.0]]))
    warped, valid = warp_image(image, depth, T, _K())
    assert torch.allclose(warped[..., 2:], image[..., :-2], atol=1e-5)
    assert valid[..., 2:].all() and not valid[..., :1].any()


def test_warp_gradcheck_float64():
    image = torch.rand(1, 2, 5, 6, dtype=torch.float64)
    depth = (torch.rand(1, 1, 5, 6, dtype=torch.float64) + 2).requires_grad_()
    aa = (torch.randn(1, 3, dtype=torch.float64) * 0.05).requires_grad_()
    t = (torch.randn(1, 3, dtype=torch.float64) * 0.1).requires_grad_()
    K = _K(torch.float64).requires_grad_()

    def fn(depth, aa, t, K):
        return warp_image(image, depth, pose_from_axis_angle(aa, t), K)[0]

    assert gradcheck(fn, (depth, aa, t, K), eps=1e-6, atol=1e-5)


def test_warp_independent_of_batch_size():
    image = torch.rand(3, 3, 8, 10)
    depth = torch.rand(3, 1, 8, 10) + 1
    T = pose_from_axis_angle(torch.randn(3, 3) * 0.05, torch.randn(3, 3) * 0.1)
    K = _K().expand(3, 3, 3)
    batched = warp_image(image, depth, T, K)[0]
    single = torch.cat(
        [
            warp_image(image[i : i + 1], depth[i : i + 1], T[i : i + 1], K[i : i + 1])[0]
            for i in range(3)
        ]
    )
    assert torch.allclose(batched, single, atol=1e-6)
