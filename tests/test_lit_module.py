"""SfMLitModule wiring: learning-rate groups, batched pair calls equal per-pair calls, and
which K projects each source."""

import pytest
import torch
from config_helpers import compose_train
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from endosfm3d.batch import Batch
from endosfm3d.geometry import disp_to_depth, pose_from_axis_angle
from endosfm3d.lit_module import SfMLitModule, zoom_intrinsics
from endosfm3d.models.camera import PinholeCamera
from endosfm3d.models.pose import PoseIntrinsicsOutput


def _model(tmp_path, *overrides):
    cfg = compose_train(
        [
            "+experiment=af_sfmlearner",
            "model/pose=mha_resnet",
            "model/intrinsics=predicted",
            "data=synthetic",
            *overrides,
        ],
        tmp_path,
    )
    torch.manual_seed(0)
    return instantiate(cfg.model, _convert_="partial"), cfg


def test_lr_multipliers_scale_the_matching_parameters_only(tmp_path):
    model, cfg = _model(tmp_path, "+model.lr_multipliers={pose.intrinsics_head: 10, pose: 2}")
    optimizers, schedulers = model.configure_optimizers()
    base = cfg.model.optimizer.lr
    head = {id(p) for p in model.pose.intrinsics_head.parameters()}
    pose = {id(p) for p in model.pose.parameters()} - head
    for group in optimizers[0].param_groups:
        ids = {id(p) for p in group["params"]}
        expected = 10 * base if ids <= head else 2 * base if ids <= pose else base
        assert group["lr"] == pytest.approx(expected)
        assert ids <= head or ids <= pose or not ids & (head | pose)
    assert sum(len(g["params"]) for g in optimizers[0].param_groups) == len(
        [
            p
            for n, p in model.named_parameters()
            if p.requires_grad and not n.startswith("flow.position")
        ]
    )
    # the scheduler decays every group by the same factor
    for _ in range(cfg.model.scheduler.step_size):
        optimizers[0].step()
        schedulers[0].step()
    lrs = sorted(g["lr"] for g in optimizers[0].param_groups)
    assert lrs == pytest.approx(sorted(f * base * cfg.model.scheduler.gamma for f in (1, 2, 10)))


def test_lr_multipliers_reject_an_unknown_or_partial_module_path(tmp_path):
    with pytest.raises(InstantiationException, match="pose.no_such_head"):
        _model(tmp_path, "+model.lr_multipliers={pose.no_such_head: 10}")
    # a path names whole modules: "pose.intrinsics_he" is not a prefix of anything's path
    with pytest.raises(InstantiationException, match="pose.intrinsics_he"):
        _model(tmp_path, "+model.lr_multipliers={pose.intrinsics_he: 10}")


def _batch(cfg, seed=0):
    torch.manual_seed(seed)
    frames = torch.rand(2, 3, 3, cfg.data.height, cfg.data.width)
    K = torch.tensor([[40.0, 0, 32], [0, 40, 24], [0, 0, 1]]).expand(2, 3, 3, 3)
    return frames, Batch.from_dict(
        {
            "frames": frames,
            "frames_aug": frames,
            "K": K,
            "inv_K": torch.linalg.inv(K),
            "index": torch.arange(2),
        }
    )


def test_batched_pose_and_flow_calls_equal_per_pair_calls(tmp_path):
    model, cfg = _model(tmp_path)
    model.eval()  # batch-norm statistics then do not depend on the batch composition
    for block in model.pose.attention.values():
        torch.nn.init.normal_(block.out.weight, 0.0, 0.1)
    frames, batch = _batch(cfg)
    with torch.no_grad():
        pairs = model.predict_motions(frames[:, 0], [frames[:, 1], frames[:, 2]], [-1, 1])
        flows = model.run_flow(batch)
        # the earlier frame goes first; the motion of a frame before the target is inverted
        for index, (first, second, invert) in enumerate(((1, 0, True), (0, 2, False))):
            direct = model.pose(frames[:, first], frames[:, second])
            T = pose_from_axis_angle(direct.axis_angle, direct.translation, invert=invert)
            torch.testing.assert_close(pairs[index].T_source_from_target, T, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(pairs[index].K_target, direct.K, rtol=1e-4, atol=1e-3)
        for i, offset in ((1, -1), (2, 1)):
            single = model.flow(frames[:, 0], frames[:, i])
            for name in ("flows", "registrations", "transforms", "refined"):
                for batched, alone in zip(getattr(flows[offset], name), getattr(single, name)):
                    torch.testing.assert_close(batched, alone, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(flows[offset].visibility, single.visibility)


@pytest.mark.parametrize("switch", ["loss.recompute_photometric", "model.channels_last"])
def test_execution_switches_keep_loss_and_gradients(tmp_path, switch):
    results = []
    for value in (True, False):
        model, cfg = _model(tmp_path, f"{switch}={value}")
        model.eval()
        _, batch = _batch(cfg)
        loss = model.losses(batch)[0]["loss"]
        loss.backward()
        results.append(
            (
                loss.detach(),
                {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None},
            )
        )
    (loss_on, grads_on), (loss_off, grads_off) = results
    torch.testing.assert_close(loss_on, loss_off, rtol=1e-5, atol=1e-6)
    assert grads_on.keys() == grads_off.keys() and grads_on
    for name, grad in grads_on.items():
        torch.testing.assert_close(grad, grads_off[name], rtol=1e-3, atol=1e-5, msg=name)


def test_normalize_depth_makes_the_loss_blind_to_the_network_s_depth_scale(tmp_path):
    """Scaling model.min_depth and model.max_depth together by 10 scales disp_to_depth's
    depth by exactly 10. Normalised (by the mean depth or the mean disparity), the loss and
    every gradient stay the same (the scale has no gradient to drift along); unnormalised,
    the same pose then moves the camera a tenth as far relative to the scene, and the loss
    changes."""
    results = {}
    for normalize in (True, "disparity", False):
        for factor in (1.0, 10.0):
            cfg = compose_train(
                [
                    "+experiment=quickstart",
                    "data.height=48",
                    "data.width=64",
                    f"model.normalize_depth={normalize}",
                    f"model.min_depth={0.1 * factor}",
                    f"model.max_depth={150 * factor}",
                ],
                tmp_path,
            )
            torch.manual_seed(0)
            model = instantiate(cfg.model, _convert_="partial").eval()
            _, batch = _batch(cfg)
            if normalize and factor == 1.0:
                depths = model.predict_depth(batch.frames[:, 0])[1]
                for depth in depths:
                    held = depth if normalize is True else depth.reciprocal()
                    torch.testing.assert_close(held.mean((2, 3)), torch.ones(2, 1))
            loss = model.losses(batch)[0]["loss"]
            loss.backward()
            grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
            results[normalize, factor] = loss.detach(), grads
    for normalize in (True, "disparity"):
        loss_1, grads_1 = results[normalize, 1.0]
        loss_10, grads_10 = results[normalize, 10.0]
        torch.testing.assert_close(loss_1, loss_10, rtol=1e-5, atol=1e-6)
        for name, grad in grads_1.items():
            torch.testing.assert_close(grad, grads_10[name], rtol=1e-3, atol=1e-6, msg=name)
    assert abs(results[False, 1.0][0] - results[False, 10.0][0]) > 1e-4


def test_disparity_normalisation_is_not_moved_by_a_far_region():
    """A tenth of the image (a dark lumen, say) pushed from depth 10 to 1000: divided by the
    mean depth, every other pixel's depth shrinks about elevenfold; multiplied by the mean
    inverse depth it moves by a tenth, since a far pixel's inverse depth is near 0."""
    min_depth, max_depth = 0.1, 1e4
    model = SfMLitModule(
        depth=None, pose=None, min_depth=min_depth, max_depth=max_depth, normalize_depth=True
    )

    def sigmoid_of(depth: float) -> float:  # disp_to_depth inverted
        return (1 / depth - 1 / max_depth) / (1 / min_depth - 1 / max_depth)

    near = torch.full((1, 1, 10, 10), sigmoid_of(10.0))
    far = near.clone()
    far[..., :1, :] = sigmoid_of(1000.0)
    for normalizer, bound in (("depth", (0.05, 0.2)), ("disparity", (0.85, 1.0))):
        model.normalize_depth = normalizer
        ratio = model.depth_of(far)[..., 1:, :] / model.depth_of(near)[..., 1:, :]
        assert bound[0] < float(ratio.mean()) < bound[1], (normalizer, float(ratio.mean()))
        # the unit a motion's translation is counted in is the scale the normaliser holds
        torch.testing.assert_close(model.depth_unit(model.depth_of(far)), torch.ones(1))
    model.normalize_depth = True  # an assignment means what the option means
    assert model.normalize_depth == "depth"
    with pytest.raises(ValueError, match="normalize_depth must be"):
        SfMLitModule(depth=None, pose=None, normalize_depth="median")


@pytest.mark.parametrize("normalizer", ["depth", "disparity"])
def test_detach_depth_scale_keeps_the_forward_and_drops_the_gradient_through_the_scale(
    normalizer,
):
    """model.detach_depth_scale: the same normalised depth, and the gradient of a weighted sum
    of it is the hand-computed one with the scale s held constant (w * s per pixel), where the
    attached scale adds each pixel's share of ds / d(depth) times sum(w * depth)."""
    torch.manual_seed(0)
    model = SfMLitModule(depth=None, pose=None, normalize_depth=normalizer)
    disparity = torch.rand(1, 1, 4, 5).mul(0.8).add(0.1).requires_grad_(True)
    weights = torch.randn(1, 1, 4, 5)
    raw = disp_to_depth(disparity, model.min_depth, model.max_depth)[1]
    (raw_per_disparity,) = torch.autograd.grad(raw.sum(), disparity)
    raw = raw.detach()
    n = raw.numel()
    if normalizer == "depth":
        scale = 1 / raw.mean()
        scale_per_raw = torch.full_like(raw, -1 / (n * raw.mean() ** 2))
    else:
        scale = raw.reciprocal().mean()
        scale_per_raw = -1 / (n * raw**2)
    expected = {
        True: weights * scale,
        False: weights * scale + scale_per_raw * (weights * raw).sum(),
    }
    depths = {}
    for detach in (True, False):
        model.detach_depth_scale = detach
        depths[detach] = model.depth_of(disparity)
        (grad,) = torch.autograd.grad((weights * depths[detach]).sum(), disparity)
        torch.testing.assert_close(grad, expected[detach] * raw_per_disparity)
    torch.testing.assert_close(depths[True], depths[False])
    assert not torch.allclose(expected[True], expected[False], atol=1e-4)


class _ZoomingPose(torch.nn.Module):
    """A pose 'net' with a zoom head: no motion, a known K and log zoom for every pair
    (None: no zoom head)."""

    def __init__(self, K, log_zoom):
        super().__init__()
        self.K, self.log_zoom = K, log_zoom

    def forward(self, a, b):
        zeros = a.new_zeros(a.shape[0], 3)
        log_zoom = None if self.log_zoom is None else torch.full((a.shape[0],), self.log_zoom)
        return PoseIntrinsicsOutput(zeros, zeros, self.K.expand(a.shape[0], 3, 3), log_zoom)


@pytest.mark.parametrize("intrinsics", ["fixed", "predicted", "global"])
def test_the_dataset_s_source_K_is_used_with_fixed_intrinsics_only(intrinsics):
    """With the dataset's K a source is projected with its own K (``K_sources``), the zoom
    head's zoom a residual on top; a model that estimates K ignores the dataset's and zooms
    its own target K. The head gives log(f_second / f_first), so a source before the target
    gets the inverse zoom."""
    head_K = torch.tensor([[50.0, 0, 40], [0, 50, 32], [0, 0, 1]])
    target_K = torch.tensor([[60.0, 0, 40], [0, 60, 32], [0, 0, 1]])[None]
    source_Ks = [target_K * torch.tensor([[1.1], [1.1], [1.0]]), target_K * 0.9 + 0.1]
    source_Ks[1][:, 2] = torch.tensor([0.0, 0, 1])
    camera = PinholeCamera(initial_focal=0.7) if intrinsics == "global" else None
    model = SfMLitModule(
        torch.nn.Identity(),
        _ZoomingPose(head_K, 0.2),
        intrinsics=intrinsics,
        camera=camera,
        channels_last=False,
    )
    images = torch.rand(3, 1, 3, 16, 20)
    pairs = model.predict_motions(
        images[0], [images[1], images[2]], [-1, 1], target_K, K_sources=source_Ks
    )
    target = {"fixed": target_K, "predicted": head_K[None]}.get(intrinsics)
    if camera is not None:
        target = camera(16, 20).detach()
    for pair, base, sign in zip(pairs, source_Ks, (-1, 1)):
        torch.testing.assert_close(pair.log_zoom, torch.tensor([0.2 * sign]))
        own = base if intrinsics == "fixed" else target
        torch.testing.assert_close(pair.K_target.detach(), target.expand(1, 3, 3))
        torch.testing.assert_close(pair.K_source, zoom_intrinsics(own, pair.log_zoom))


def test_a_zooming_camera_gives_every_frame_of_every_pair_its_own_focal():
    """A batch of two samples (cameras 2 and 0) with two sources each: in the one batched
    pose-net call, every pair's target and source K are the camera's at that frame's own
    number."""
    head_K = torch.tensor([[50.0, 0, 40], [0, 50, 32], [0, 0, 1]])
    camera = PinholeCamera(initial_focal=0.7, num_cameras=3, lr=None, zoom_frames=10)
    with torch.no_grad():
        camera.log_focal.copy_(torch.tensor([0.6, 0.7, 0.8]).log())
        camera.frame_log_zoom.copy_(0.01 * torch.arange(30.0).reshape(3, 10))
    model = SfMLitModule(
        torch.nn.Identity(),
        _ZoomingPose(head_K, None),
        intrinsics="global",
        camera=camera,
        channels_last=False,
    )
    images = torch.rand(3, 2, 3, 16, 20)
    cameras = torch.tensor([2, 0])
    numbers = torch.tensor([[5, 4, 6], [1, 0, 2]])  # (B, target and sources)
    pairs = model.predict_motions(
        images[0], [images[1], images[2]], [-1, 1], camera=cameras, frame_numbers=numbers
    )
    for i, pair in enumerate(pairs, start=1):
        torch.testing.assert_close(pair.K_target, camera(16, 20, cameras, numbers[:, 0]))
        torch.testing.assert_close(pair.K_source, camera(16, 20, cameras, numbers[:, i]))
    # camera 2's frame 4 (the first pair's source) is zoomed 0.01 less than its frame 5
    ratio = pairs[0].K_source[0, 0, 0] / pairs[0].K_target[0, 0, 0]
    torch.testing.assert_close(ratio, torch.tensor(-0.01).exp())
