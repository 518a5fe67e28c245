"""Self-calibration: the learnable camera, the zoom warp, the identifiability report and the
test-time calibration of one video, on exact synthetic geometry."""

from __future__ import annotations

import math

import pytest
import torch
from calibration_oracles import GroundTruthDepth, ObservedMotion
from config_helpers import compose_train
from hydra.utils import instantiate

from endosfm3d.batch import Batch
from endosfm3d.calibration import calibrate_video, focal_identifiability, frame_zoom
from endosfm3d.data.synthetic import SequenceConfig, render_sequence
from endosfm3d.geometry import relative_pose, warp_image
from endosfm3d.lit_module import SfMLitModule
from endosfm3d.losses import Objective, PhotometricReprojection, masked_mean, photometric_error
from endosfm3d.models.camera import PinholeCamera, focal_from_fov

MIN_DEPTH, MAX_DEPTH = 0.1, 150.0


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def test_camera_is_square_centred_and_scales_with_the_image():
    camera = PinholeCamera(initial_focal=0.8, num_cameras=2)
    K = camera(64, 80, torch.tensor([0, 1, -1]))
    assert K.shape == (3, 3, 3)
    for k in K:
        torch.testing.assert_close(k, torch.tensor([[64.0, 0, 40], [0, 64, 32], [0, 0, 1]]))
    torch.testing.assert_close(
        camera(128, 160)[0], 2 * camera(64, 80)[0] - torch.diag(torch.tensor([0, 0, 1.0]))
    )
    assert focal_from_fov(90.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="outside the 2 cameras"):
        camera(64, 80, torch.tensor([2]))


def test_an_unseen_camera_gets_the_mean_of_the_learned_ones():
    camera = PinholeCamera(initial_focal=0.8, num_cameras=2)
    with torch.no_grad():
        camera.log_focal.copy_(torch.log(torch.tensor([0.5, 2.0])))
    # the geometric mean of 0.5 and 2.0 is 1.0
    assert float(camera(10, 10, torch.tensor([-1]))[0, 0, 0]) == pytest.approx(10.0)


def _global_model(tmp_path, *overrides):
    cfg = compose_train(["+experiment=quickstart", "model/intrinsics=global", *overrides], tmp_path)
    torch.manual_seed(0)
    datamodule = instantiate(cfg.data)
    datamodule.setup("fit")
    batch = Batch.from_dict(next(iter(datamodule.train_dataloader())))
    return instantiate(cfg.model, _convert_="partial"), batch


def test_the_camera_gets_its_gradient_only_through_the_warp(tmp_path):
    model, batch = _global_model(tmp_path)
    terms, _, _ = model.losses(batch)
    terms["photometric"].backward(retain_graph=True)
    assert float(model.camera.log_focal.grad.abs()) > 0
    model.zero_grad(set_to_none=True)
    terms["disparity_smoothness"].backward()
    assert model.camera.log_focal.grad is None


def test_the_camera_has_its_own_learning_rate(tmp_path):
    model, _ = _global_model(tmp_path, "model.camera.lr=0.005")
    (optimizer,), _ = model.configure_optimizers()
    camera_groups = [g for g in optimizer.param_groups if g.get("camera")]
    assert len(camera_groups) == 1 and camera_groups[0]["lr"] == pytest.approx(0.005)
    assert {id(p) for p in camera_groups[0]["params"]} == {id(model.camera.log_focal)}
    others = [g for g in optimizer.param_groups if not g.get("camera")]
    assert all(g["lr"] == pytest.approx(2e-4) for g in others)


def test_a_frozen_camera_is_bit_identical_for_its_frozen_steps_then_moves(tmp_path):
    import lightning as L

    cfg = compose_train(
        [
            "+experiment=quickstart",
            "model/intrinsics=global",
            # this test's own Trainer builds the loader once
            "data.fresh_train_sequences=false",
            "model.camera.freeze_steps=3",
            "model.camera.lr=0.05",
            "trainer.max_steps=5",
            "trainer.limit_val_batches=0",
            "~callbacks.images",
        ],
        tmp_path,
    )
    torch.manual_seed(0)
    model = instantiate(cfg.model, _convert_="partial")
    initial = model.camera.log_focal.detach().clone()
    seen = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            seen.append(pl_module.camera.log_focal.detach().clone())

    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=5,
        limit_val_batches=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        callbacks=[Record()],
    )
    trainer.fit(model, instantiate(cfg.data))
    assert len(seen) == 5
    for value in seen[:3]:
        assert torch.equal(value, initial)
    assert not torch.equal(seen[3], initial) and not torch.equal(seen[4], seen[3])


def test_the_zoom_warp_reproduces_a_zooming_pair_and_one_K_does_not():
    sequence = render_sequence(
        SequenceConfig(
            scene="colon",
            num_frames=24,
            height=64,
            width=80,
            intrinsics="zoom",
            specular=False,
            vignetting=False,
            supersampling=3,
            seed=3,
        )
    )
    focal = sequence.intrinsics[:, 0, 0]
    # the pair (t, t + 3) with the largest relative zoom
    change = (focal[3:] / focal[:-3]).log().abs()
    t = int(change.argmax())
    s = t + 3
    assert float(change[t]) > 0.01
    T = relative_pose(sequence.poses[s : s + 1], sequence.poses[t : t + 1])
    depth = sequence.depths[t : t + 1]
    K_t, K_s = sequence.intrinsics[t : t + 1], sequence.intrinsics[s : s + 1]
    target, source = sequence.images[t : t + 1], sequence.images[s : s + 1]

    def error(K_source):
        warped, inside = warp_image(source, depth, T, K_t, K_source)
        return float(masked_mean(photometric_error(warped, target), inside * (depth > 0)))

    zoom_aware, one_camera = error(K_s), error(K_t)
    assert zoom_aware < 0.03
    assert one_camera > 1.5 * zoom_aware, (zoom_aware, one_camera)


def _render(scene: str, motion: str, seed: int, frames: int = 16, size=(64, 80)):
    return render_sequence(
        SequenceConfig(
            scene=scene,
            motion=motion,
            num_frames=frames,
            height=size[0],
            width=size[1],
            specular=False,
            vignetting=False,
            seed=seed,
        )
    )


def _report(sequence, gap: int = 3):
    targets = range(0, len(sequence.images) - gap, 3)
    return focal_identifiability(
        [sequence.depths[t, 0] for t in targets],
        [
            relative_pose(sequence.poses[t + gap].double(), sequence.poses[t].double())
            for t in targets
        ],
        [sequence.intrinsics[t] for t in targets],
    )


def test_identifiability_is_larger_with_rotation_than_for_pure_forward_motion():
    rotating = _report(_render("colon", "rotating", seed=12))
    forward = _report(_render("colon", "forward", seed=12))
    assert rotating.rotation_deg > 5 and forward.rotation_deg < 1e-3
    assert rotating.residual_px > 0.01
    assert forward.residual_px < 1e-4 and rotating.residual_px > 100 * forward.residual_px
    assert not forward.determined and "NOT determined" in forward.message
    assert forward.focal_tolerance > rotating.focal_tolerance
    # a zero focal change costs nothing: the re-fit is exact
    zero = focal_identifiability(
        [rotating_sequence_depth := _render("colon", "rotating", seed=12).depths[0, 0]],
        [torch.eye(4, dtype=torch.float64)],
        [_render("colon", "rotating", seed=12).intrinsics[0]],
        relative_change=1e-9,
    )
    assert rotating_sequence_depth.shape == (64, 80)
    assert zero.residual_px < 1e-5


def test_frame_zoom_integrates_consecutive_pairs_about_a_zero_mean():
    pairs = [(0, 1), (1, 2), (2, 3), (0, 3)]
    profile = frame_zoom(4, pairs, torch.tensor([0.1, 0.1, -0.2, 5.0]))
    torch.testing.assert_close(profile, torch.tensor([0.0, 0.1, 0.2, 0.0]) - 0.075)


@pytest.mark.parametrize("factor", [0.7, 1.3])
def test_test_time_calibration_recovers_the_focal_with_exact_depth_and_observed_motion(factor):
    sequence = _render("colon", "rotating", seed=5, frames=16)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    model = SfMLitModule(
        GroundTruthDepth(sequence),
        ObservedMotion(sequence, true * factor),
        objective=Objective({"photometric": PhotometricReprojection()}),
    ).eval()
    fit = calibrate_video(model, sequence.images, true * factor, gaps=[1, 3], max_pairs=16)
    error = float(fit.K[0, 0]) / (true * 80) - 1
    assert abs(error) < 0.02, f"focal {float(fit.K[0, 0]):.2f} px, true {true * 80:.2f} px"
    assert fit.loss_last < fit.loss_first
    assert math.isfinite(fit.identifiability.residual_px)
