"""Self-calibration: the learnable camera, the zoom warp, the identifiability report and the
test-time calibration of one video, on exact synthetic geometry."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
import torch
from calibration_oracles import (
    ConsecutiveOnlyMotion,
    DistortedDepth,
    GroundTruthDepth,
    NoMotion,
    ObservedMotion,
    ZoomAsForwardMotion,
    paste_sliding_patch,
    render_clean,
)
from config_helpers import CONF_DIR, compose_train
from hydra.utils import instantiate
from kornia.geometry.conversions import rotation_matrix_to_axis_angle

from endosfm3d.batch import Batch
from endosfm3d.calibration import (
    EVAL_CALIBRATION_METHOD,
    MOTION_REFINEMENT,
    TEST_TIME_UNEXPLAINED_FRACTION,
    IdentifiabilityReport,
    calibrate_video,
    chain_motions,
    explained_pixels,
    focal_identifiability,
    frame_zoom,
    parse_gaps,
    profile_minima,
    radial_depth,
    zoom_compensated_translation,
    zoom_profile_basis,
)
from endosfm3d.geometry import make_intrinsics, relative_pose, reproject, warp_image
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


def test_a_zooming_camera_scales_each_frame_s_focal_by_its_own_zoom():
    camera = PinholeCamera(initial_focal=0.5, num_cameras=2, lr=None, zoom_frames=6)
    assert camera.frame_log_zoom.shape == (2, 6) and bool((camera.frame_log_zoom == 0).all())
    with torch.no_grad():
        camera.frame_log_zoom[1, 4] = math.log(1.2)
    K = camera(64, 80, torch.tensor([1, 1, 0, -1]), torch.tensor([4, 3, 4, 4]))
    # camera 1's frame 4 zooms; its frame 3, camera 0's frame 4 and an unseen camera do not
    torch.testing.assert_close(K[:, 0, 0], torch.tensor([48.0, 40.0, 40.0, 40.0]))
    torch.testing.assert_close(K[:, 1, 1], K[:, 0, 0])
    torch.testing.assert_close(K[:, :2, 2], torch.tensor([[40.0, 32.0]]).expand(4, 2))
    # without frame numbers: the camera's focal
    torch.testing.assert_close(camera(64, 80, torch.tensor([1]))[:, 0, 0], torch.tensor([40.0]))
    with pytest.raises(ValueError, match="model.camera.zoom_frames"):
        camera(64, 80, torch.tensor([1]), torch.tensor([6]))
    # an unseen camera's longer video has no zoom either
    torch.testing.assert_close(
        camera(64, 80, torch.tensor([-1]), torch.tensor([60]))[:, 0, 0], torch.tensor([40.0])
    )
    # the table is a buffer, saved with the camera, and only a zooming camera has it, so
    # checkpoints of a camera that does not zoom keep their keys
    assert "frame_log_zoom" in camera.state_dict()
    assert "frame_log_zoom" not in PinholeCamera(lr=None).state_dict()
    assert not any(p is camera.frame_log_zoom for p in camera.parameters())
    with pytest.raises(ValueError, match="zoom_frames"):
        PinholeCamera(zoom_frames=-1)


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
    sequence = render_clean(
        "colon", "default", seed=3, frames=24, intrinsics="zoom", supersampling=3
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
    rotating = _report(render_clean("colon", "rotating", seed=12))
    forward = _report(render_clean("colon", "forward", seed=12))
    assert rotating.rotation_deg > 5 and forward.rotation_deg < 1e-3
    assert rotating.residual_px > 0.01
    assert forward.residual_px < 1e-4 and rotating.residual_px > 100 * forward.residual_px
    assert not forward.determined and "NOT determined" in forward.message
    assert forward.focal_tolerance > rotating.focal_tolerance
    # a zero focal change costs nothing: the re-fit is exact
    zero = focal_identifiability(
        [rotating_sequence_depth := render_clean("colon", "rotating", seed=12).depths[0, 0]],
        [torch.eye(4, dtype=torch.float64)],
        [render_clean("colon", "rotating", seed=12).intrinsics[0]],
        relative_change=1e-9,
    )
    assert rotating_sequence_depth.shape == (64, 80)
    assert zero.residual_px < 1e-5


def _zooming_pair():
    """A zooming abdomen video's frame pair (t, t + 3) of the largest zoom, as a batch with
    every frame's K (``K_frames``), camera 0 and the frames' numbers, and the video."""
    sequence = render_clean(
        "abdomen", "default", seed=3, frames=24, intrinsics="zoom", supersampling=3
    )
    focal = sequence.intrinsics[:, 0, 0]
    change = (focal[3:] / focal[:-3]).log().abs()
    t = int(change.argmax())
    assert float(change[t]) > 0.01
    frames = sequence.images[[t, t + 3]][None]
    K = sequence.intrinsics[t][None]
    batch = Batch(
        frames=frames,
        frames_aug=frames,
        K=K[:, None],
        inv_K=torch.linalg.inv(K)[:, None],
        index=torch.arange(1),
        K_frames=sequence.intrinsics[[t, t + 3]][None],
        depth_gt=sequence.depths[t][None],
        pose_gt=sequence.poses[[t, t + 3]][None],
        camera=torch.tensor([0]),
        frame_number=torch.tensor([[t, t + 3]]),
    )
    assert bool((batch.depth_gt > 0).all())  # the true unit of the oracle is exact
    return sequence, t, batch


def _true_geometry_warp_error(sequence, batch, **model_options) -> float:
    """The photometric error of the pair's warp at the true depth and motion."""
    model = SfMLitModule(
        GroundTruthDepth(sequence),
        NoMotion(),
        frame_ids=(0, 3),
        min_depth=MIN_DEPTH,
        max_depth=MAX_DEPTH,
        channels_last=False,
        ground_truth_motion=True,
        objective=Objective({"photometric": PhotometricReprojection()}),
        **model_options,
    )
    model.train()
    out = model(batch)
    valid = out.extras[("valid", 3, 0)]
    return float(masked_mean(photometric_error(out.warped[(3, 0)], batch.frames[:, 0]), valid))


def test_the_fixed_row_warps_a_zooming_pair_with_each_frame_s_own_K():
    """With the dataset's K, a batch that carries every frame's K (``K_frames``) warps the
    source with its own: at the true depth and motion the warped source matches the target
    at the renderer's floor; the same batch without ``K_frames`` (one K per pair, what the
    fixed row did before) warps measurably worse."""
    sequence, _, batch = _zooming_pair()
    own_K = _true_geometry_warp_error(sequence, batch)
    batch.K_frames = None
    one_K = _true_geometry_warp_error(sequence, batch)
    assert own_K < 0.03
    assert one_K > 1.5 * own_K, (own_K, one_K)


def test_a_zooming_learnable_camera_warps_each_frame_of_a_pair_with_its_own_focal():
    """The uncalibrated row's camera with a per-frame zoom (``zoom_frames``): a batch that
    carries its frames' numbers (``frame_number``) warps the source with the source frame's focal.
    With the true profile in the camera the warp at the true depth and motion matches the
    target at the renderer's floor; with the profile at zero (one focal for the video) it
    does measurably worse."""
    sequence, t, batch = _zooming_pair()
    log_focal = sequence.intrinsics[:, 0, 0].log()
    # the camera at the video's geometric-mean focal, so that the target's zoom counts too
    mean_focal = float(log_focal.mean().exp()) / 80
    camera = PinholeCamera(initial_focal=float(log_focal[t].exp()) / 80, lr=None, zoom_frames=24)
    options = dict(intrinsics="global", camera=camera)
    one_focal = _true_geometry_warp_error(sequence, batch, **options)
    camera = PinholeCamera(initial_focal=mean_focal, lr=None, zoom_frames=24)
    with torch.no_grad():
        camera.frame_log_zoom[0] = log_focal - log_focal.mean()
    own_focal = _true_geometry_warp_error(sequence, batch, intrinsics="global", camera=camera)
    with torch.no_grad():
        camera.frame_log_zoom[0, t] = 0.0  # the target's zoom left out
    no_target_zoom = _true_geometry_warp_error(sequence, batch, intrinsics="global", camera=camera)
    assert own_focal < 0.03
    assert one_focal > 1.5 * own_focal, (own_focal, one_focal)
    assert no_target_zoom > 1.5 * own_focal, (own_focal, no_target_zoom)


def test_frame_zoom_integrates_consecutive_pairs_about_a_zero_mean():
    pairs = [(0, 1), (1, 2), (2, 3), (0, 3)]
    profile = frame_zoom(4, pairs, torch.tensor([0.1, 0.1, -0.2, 5.0]))
    torch.testing.assert_close(profile, torch.tensor([0.0, 0.1, 0.2, 0.0]) - 0.075)


def _photometric_model(depth_net, pose_net) -> SfMLitModule:
    """Stand-in networks behind a model whose objective is the photometric term alone, in
    eval mode: what ``calibrate_video`` fits."""
    return SfMLitModule(
        depth_net, pose_net, objective=Objective({"photometric": PhotometricReprojection()})
    ).eval()


@pytest.mark.parametrize("factor", [0.7, 1.3])
def test_test_time_calibration_recovers_the_focal_with_exact_depth_and_observed_motion(factor):
    sequence = render_clean("colon", "rotating", seed=5, frames=16)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    model = _photometric_model(GroundTruthDepth(sequence), ObservedMotion(sequence, true * factor))
    fit = calibrate_video(model, sequence.images, true * factor, gaps=[1, 3], max_pairs=16)
    error = float(fit.K[0, 0]) / (true * 80) - 1
    assert abs(error) < 0.02, f"focal {float(fit.K[0, 0]):.2f} px, true {true * 80:.2f} px"
    assert fit.loss_last < fit.loss_first
    assert math.isfinite(fit.identifiability.residual_px)
    # exact depth: the pairs agree, and the result counts as a measurement
    report = fit.identifiability
    assert report.determined, report.message
    assert report.num_fitted_pairs == len(fit.pair_focals) == len(fit.pair_gaps) == 16
    assert report.pair_spread < 10 and report.pairs_at_edge <= 1
    # the report is computed on the narrowest pairs (gap 1): every one of them, and their
    # rotation is a gap-1 pair's, a third of a gap-3 pair's
    assert sorted(set(fit.pair_gaps)) == [1, 3]
    assert report.num_pairs == min(12, fit.pair_gaps.count(1))

    def mean_rotation(gap: int) -> float:
        angles = [
            float(
                torch.linalg.norm(
                    rotation_matrix_to_axis_angle(
                        relative_pose(sequence.poses[a + gap], sequence.poses[a])[:3, :3]
                    )
                )
            )
            for a in range(len(sequence.images) - gap)
        ]
        return math.degrees(sum(angles) / len(angles))

    assert report.rotation_deg == pytest.approx(mean_rotation(1), rel=0.2)
    assert mean_rotation(3) > 2.5 * mean_rotation(1)


def test_a_second_pass_is_the_fit_restarted_from_the_first_pass_s_focal():
    """``passes=2`` is two fits, the second from where the first ended, with every other option
    passed on; the result is the second's, its start and first loss the first's."""
    sequence = render_clean("colon", "rotating", seed=5, frames=6)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    model = _photometric_model(GroundTruthDepth(sequence), ObservedMotion(sequence, true * 0.8))
    options = dict(max_pairs=4, motion_steps=4, search_steps=2, steps=4, unexplained_fraction=0.3)
    first = calibrate_video(model, sequence.images, true * 0.8, **options)
    second = calibrate_video(model, sequence.images, float(first.K[0, 0]) / 80, **options)
    both = calibrate_video(model, sequence.images, true * 0.8, passes=2, **options)
    torch.testing.assert_close(both.K, second.K, rtol=0, atol=0)
    assert both.pass_focals == [float(first.K[0, 0]), float(second.K[0, 0])]
    assert first.pass_focals == [float(first.K[0, 0])]
    assert both.initial_focal == first.initial_focal == pytest.approx(true * 0.8 * 80)
    assert both.loss_first == first.loss_first and both.loss_last == second.loss_last
    assert both.steps == first.steps + second.steps
    assert both.unexplained_fraction == 0.3
    assert both.to_dict()["pass_focals"] == both.pass_focals
    for bad in (0, 1.5, True, "2"):
        with pytest.raises(ValueError, match=re.escape(f"passes={bad!r}")):
            calibrate_video(model, sequence.images, true, passes=bad)


@pytest.mark.parametrize("factor", [0.7, 1.3])
def test_direct_alignment_rescues_the_calibration_from_a_pose_net_that_learned_nothing(factor):
    """Exact depth, no motion from the pose net: the Adam steps alone cannot reach the pairs'
    motion (measured +71 / +58 %, pairs spread by 72 / 40 %, not determined); started by
    direct alignment they do (measured -1.3 / +5.2 %, spread 18 / 10 %)."""
    sequence = render_clean("colon", "rotating", seed=5, frames=16)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    model = _photometric_model(GroundTruthDepth(sequence), NoMotion())
    fits = {
        refinement is not None: calibrate_video(
            model, sequence.images, true * factor, gaps=[1], max_pairs=15, refinement=refinement
        )
        for refinement in (None, MOTION_REFINEMENT)
    }
    errors = {key: abs(float(fit.K[0, 0]) / (true * 80) - 1) for key, fit in fits.items()}
    assert errors[False] > 0.2 and not fits[False].identifiability.determined
    assert errors[True] < 0.06, errors
    # and the frame pairs agree far better about the focal
    spread = {key: fit.identifiability.pair_spread for key, fit in fits.items()}
    assert spread[True] < 0.5 * spread[False], spread


def test_chained_consecutive_motions_are_the_wide_pairs_motions():
    from endosfm3d.geometry import pose_from_axis_angle

    generator = torch.Generator().manual_seed(0)
    poses = pose_from_axis_angle(
        0.2 * torch.randn(8, 3, generator=generator, dtype=torch.float64),
        torch.randn(8, 3, generator=generator, dtype=torch.float64),
    )
    # steps[k]: frame k's camera into frame k + 1's (the pair (k, k + 1), target k)
    steps = torch.stack([relative_pose(poses[k + 1], poses[k]) for k in range(7)])
    pairs = [(0, 3), (2, 7), (4, 5), (0, 7)]
    expected = torch.stack([relative_pose(poses[b], poses[a]) for a, b in pairs])
    torch.testing.assert_close(chain_motions(steps, pairs), expected)
    for bad in [(3, 3), (5, 2), (0, 8)]:
        with pytest.raises(ValueError, match=re.escape(f"pair {bad}")):
            chain_motions(steps, [bad])


def test_chained_motion_rescues_a_wide_gap_that_the_pose_net_never_saw():
    # the pose net knows consecutive pairs only (no motion for gap 3): from its own guess the
    # gap-3 fit fails (measured +258 %); from the product of the consecutive motions it is
    # right (+0.9 %) and a measurement
    sequence = render_clean("colon", "rotating", seed=5, frames=16)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    model = _photometric_model(
        GroundTruthDepth(sequence), ConsecutiveOnlyMotion(sequence, true * 1.3)
    )
    errors = {}
    for compose in (False, True):
        fit = calibrate_video(
            model, sequence.images, true * 1.3, gaps=[3], max_pairs=16, compose_motion=compose
        )
        errors[compose] = float(fit.K[0, 0]) / (true * 80) - 1
    assert abs(errors[True]) < 0.02, f"chained: focal {100 * errors[True]:+.1f} % off"
    assert fit.identifiability.determined, fit.identifiability.message
    assert abs(errors[False]) > 0.2, f"the pose net's own guess: {100 * errors[False]:+.1f} %"


def test_zoom_profile_basis_interpolates_between_evenly_spaced_knots():
    basis = zoom_profile_basis(7, 3)
    assert basis.shape == (7, 3)
    torch.testing.assert_close(basis.sum(1), torch.ones(7))
    # knots at frames 0, 3 and 6: a linear profile is reproduced exactly, a knot is its frame
    torch.testing.assert_close(basis @ torch.tensor([0.0, 3.0, 6.0]), torch.arange(7.0))
    torch.testing.assert_close(basis[[0, 3, 6]], torch.eye(3))
    assert zoom_profile_basis(5, 0).shape == (5, 0)


def test_radial_depth_is_the_forward_translation_that_best_imitates_a_unit_zoom():
    torch.manual_seed(0)
    assert torch.allclose(radial_depth(torch.full((2, 1, 6, 8), 4.0)), torch.tensor([4.0, 4.0]))
    depth = 2 + 8 * torch.rand(1, 1, 6, 8, dtype=torch.float64)
    depth[..., 0, 0] = 0  # no depth: left out
    v = torch.arange(6, dtype=torch.float64)[:, None] + 0.5 - 3
    u = torch.arange(8, dtype=torch.float64)[None, :] + 0.5 - 4
    rho2, valid = (v**2 + u**2), depth[0, 0] > 0

    def misfit(t_z):  # the radial flow of a unit zoom, rho, against t_z's, rho * t_z / Z
        return float((rho2 * (1 - t_z / depth[0, 0]) ** 2)[valid].sum())

    best = float(radial_depth(depth))
    assert 2 < best < 10
    assert misfit(best) < min(misfit(best * 0.99), misfit(best * 1.01))


def test_a_zoom_with_its_compensating_forward_translation_moves_no_pixel_to_first_order():
    depth = torch.full((1, 1, 16, 20), 5.0)  # a frontal plane: radial_depth is exact
    K = make_intrinsics(*(torch.tensor([x]) for x in (18.0, 18.0, 10.0, 8.0)))
    T = torch.eye(4)[None]
    still, _ = reproject(depth, T, K, K)
    for zoom in (1e-3, 1e-2):
        K_source = K.clone()
        K_source[:, :2, :2] *= math.exp(zoom)
        zoomed, _ = reproject(depth, T, K, K_source)
        T_compensated = T.clone()
        T_compensated[:, :3, 3] = zoom_compensated_translation(
            T[:, :3, 3], torch.tensor([zoom]), radial_depth(depth)
        )
        compensated, _ = reproject(depth, T_compensated, K, K_source)
        moved = (zoomed - still).abs().max()
        left = (compensated - still).abs().max()
        assert moved > 0.5 * zoom * 10  # the zoom alone moves the corners by about zoom * rho
        assert left < 2 * zoom * float(moved), (zoom, float(left), float(moved))


def _zooming_fit(motion: str, zoom_knots: int, pose_net=ObservedMotion, **fit_options):
    """A zooming colon video, exact depth, ``pose_net``'s motion (the true one by default)
    and no zoom from the networks: its per-frame focal as calibrated with ``zoom_knots``
    (and ``fit_options``), and the truth."""
    sequence = render_clean("colon", motion, seed=3, intrinsics="zoom", supersampling=3)
    focal = sequence.intrinsics[:, 0, 0]
    start = 0.8 * float(focal.mean()) / 80
    model = _photometric_model(GroundTruthDepth(sequence), pose_net(sequence, start))
    fit = calibrate_video(
        model,
        sequence.images,
        start,
        gaps=[1, 3],
        max_pairs=16,
        zoom_knots=zoom_knots,
        **fit_options,
    )
    return fit.focal_per_frame, focal


@pytest.mark.parametrize("motion", ["default", "rotating"])
def test_a_fitted_zoom_profile_tracks_the_zoom_the_networks_do_not_give(motion):
    """Without a zoom head the calibrated focal is one number for every frame; with a
    4-knot profile fitted it follows the true per-frame focal (measured r 0.999 / 0.947,
    mean error 1.2 / 1.3 %)."""
    flat, true = _zooming_fit(motion, 0)
    assert bool((flat == flat[0]).all())
    tracked, _ = _zooming_fit(motion, 4)
    r = float(torch.corrcoef(torch.stack([tracked, true.float()]))[0, 1])
    assert r > 0.9, r
    assert float((tracked / true - 1).abs().mean()) < 0.03


def test_moving_t_z_with_the_zoom_profile_takes_the_zoom_out_of_a_forward_motion():
    """A pose net that explained each pair's zoom by forward motion, and the exact depth. The
    fit that moves t_z with the profile finds the zoom (measured r 0.998, relative profile
    error 0.05 %); the plain fit stays nearer the motion it started from (r -0.96, 0.67 %;
    on three more exact-geometry videos 0.99-2.6 % against 0.07-0.29 %, README)."""
    r, profile_error = {}, {}
    for compensation in (False, True):
        tracked, true = _zooming_fit(
            "rotating", 4, ZoomAsForwardMotion, zoom_flow_compensation=compensation
        )
        tracked, true = tracked.double(), true.double()
        r[compensation] = float(torch.corrcoef(torch.stack([tracked, true]))[0, 1])
        profile = (tracked / tracked.mean()) / (true / true.mean()) - 1
        profile_error[compensation] = float(profile.abs().mean())
    assert r[True] > 0.99, r
    assert profile_error[True] < 0.003, profile_error
    assert profile_error[False] > 3 * profile_error[True], profile_error


def test_a_zoom_profile_of_one_knot_a_gap_the_video_cannot_hold_or_nothing_to_move_is_refused():
    sequence = render_clean("colon", "rotating", seed=5, frames=4)
    model = _photometric_model(GroundTruthDepth(sequence), ObservedMotion(sequence, 0.8))
    with pytest.raises(ValueError, match="zoom_knots=1"):
        calibrate_video(model, sequence.images, 0.8, zoom_knots=1)
    with pytest.raises(
        ValueError, match=re.escape("4 frames: too few for frame pairs at gaps [1, 4]")
    ):
        calibrate_video(model, sequence.images, 0.8, gaps=[1, 4])
    # moving t_z with the zoom profile needs a profile to move with
    with pytest.raises(ValueError, match="zoom_flow_compensation=True needs a zoom profile"):
        calibrate_video(model, sequence.images, 0.8, zoom_flow_compensation=True)


def test_frame_gaps_are_integers_of_at_least_one_sorted_and_each_once():
    import numpy as np

    assert parse_gaps(None, "gaps") is None
    assert parse_gaps([3, 1, 3], "gaps") == [1, 3]
    assert parse_gaps((np.int64(2),), "gaps") == [2]
    for bad in (3, "13", [], [0], [1, -2], [1.5], [True]):
        with pytest.raises(ValueError, match=re.escape(f"eval.calibration.gaps={bad!r}")):
            parse_gaps(bad, "eval.calibration.gaps")


def test_a_wrong_depth_map_makes_the_calibration_not_determined():
    # depth^0.5 about its median: the loss still curves sharply in f (the geometry alone
    # would rate f determined to about +-7 %), but the fitted focal is off and the pairs
    # disagree, so the report must not present it as a measurement
    sequence = render_clean("colon", "rotating", seed=5, frames=16)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    model = SfMLitModule(
        DistortedDepth(sequence, exponent=0.5),
        ObservedMotion(sequence, true * 0.7),
        objective=Objective({"photometric": PhotometricReprojection()}),
    ).eval()
    fit = calibrate_video(model, sequence.images, true * 0.7, gaps=[1, 3], max_pairs=16)
    report = fit.identifiability
    assert report.focal_tolerance < report.max_tolerance
    assert not report.determined
    assert report.pair_spread > 20
    assert "pairs disagree" in report.message
    assert report.to_dict()["pair_spread"] == pytest.approx(report.pair_spread)
    assert fit.depth_contrast == 1.0  # not fitted unless asked


def test_explained_pixels_leave_out_the_highest_floor_fraction_of_each_pair_in_view():
    generator = torch.Generator().manual_seed(0)
    floor = torch.rand(3, 1, 20, 30, generator=generator)
    mask = torch.ones(3, 1, 20, 30)
    mask[1, :, :, :10] = 0  # a third of pair 1 out of view
    mask[2] = 0  # pair 2 entirely out of view
    keep = explained_pixels(floor, mask, 0.25)
    assert keep.dtype == mask.dtype and keep.shape == mask.shape
    assert not bool((keep * (1 - mask)).any())  # nothing out of view comes back
    for i, in_view in ((0, 600), (1, 400)):
        kept, dropped = floor[i][keep[i] > 0], floor[i][(mask[i] > 0) & (keep[i] == 0)]
        assert abs(len(kept) - 0.75 * in_view) <= 1
        assert float(kept.max()) <= float(dropped.min())
    assert not bool(keep[2].any())
    assert torch.equal(explained_pixels(floor, mask, 0.0), mask)


def test_leaving_unexplained_pixels_out_keeps_the_exact_geometry_s_focal():
    # an instrument-like patch slides across a quarter of every frame against the camera's
    # motion; with exact depth and motion otherwise, the fit without the 30 % of pixels no
    # focal explains still finds the true focal (its benefit, on a trained model's depth,
    # is measured in the README: "Pixels no focal explains")
    sequence = render_clean("colon", "rotating", seed=5, frames=16)
    paste_sliding_patch(sequence, side=32, speed=2.0)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    for factor in (0.7, 1.3):
        model = _photometric_model(
            GroundTruthDepth(sequence), ObservedMotion(sequence, true * factor)
        )
        fit = calibrate_video(
            model, sequence.images, true * factor, max_pairs=16, unexplained_fraction=0.3
        )
        error = float(fit.K[0, 0]) / (true * 80) - 1
        assert abs(error) < 0.03, f"from {factor}x: focal {100 * error:+.1f} % off"
        assert fit.identifiability.determined, fit.identifiability.message
        # the result says which pixels it was fitted on
        assert fit.to_dict()["unexplained_fraction"] == 0.3
    with pytest.raises(ValueError, match=re.escape("unexplained_fraction=1.0: expected")):
        calibrate_video(model, sequence.images, true, unexplained_fraction=1.0)


def test_a_fitted_depth_contrast_undoes_a_compressed_depth_and_leaves_an_exact_one():
    # depth^0.5 about its median biases the focal (+18.7 % from 1.3x without the contrast,
    # measured with experiments/calibration_wrong_depth.py); the fitted contrast should be the
    # inverse exponent, 2, and the focal right again. With exact depth it must stay at 1.
    sequence = render_clean("colon", "rotating", seed=5, frames=16)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    fits = {}
    for name, depth in (
        ("exact", GroundTruthDepth(sequence)),
        ("compressed", DistortedDepth(sequence, exponent=0.5)),
    ):
        model = SfMLitModule(
            depth,
            ObservedMotion(sequence, true * 1.3),
            objective=Objective({"photometric": PhotometricReprojection()}),
        ).eval()
        fits[name] = calibrate_video(
            model, sequence.images, true * 1.3, gaps=[1, 3], max_pairs=16, fit_depth_contrast=True
        )
    assert fits["exact"].depth_contrast == pytest.approx(1.0, abs=0.05)
    assert fits["compressed"].depth_contrast == pytest.approx(2.0, rel=0.15)
    for name, fit in fits.items():
        error = float(fit.K[0, 0]) / (true * 80) - 1
        assert abs(error) < 0.03, f"{name}: focal {100 * error:+.1f} % off"
    assert fits["compressed"].to_dict()["depth_contrast"] == fits["compressed"].depth_contrast


def _geometry_report(determined: bool = True) -> IdentifiabilityReport:
    return IdentifiabilityReport(
        relative_change=0.05,
        residual_px=0.04,
        residual_px_per_pair=[0.04],
        focal_tolerance=6.0,
        threshold_px=0.05,
        max_tolerance=25.0,
        determined=determined,
        num_pairs=1,
        num_points=500,
        rotation_deg=3.0,
        message="focal length determined",
    )


def test_pair_spread_is_the_robust_standard_deviation_of_the_pairs_focals():
    focals = [100.0, 102.0, 98.0, 101.0, 130.0]
    logs = [math.log(f) for f in focals]
    median = sorted(logs)[2]
    mad = sorted(abs(x - median) for x in logs)[2]
    report = _geometry_report().with_pair_fits(focals, pairs_at_edge=0)
    assert report.pair_spread == pytest.approx(100 * 1.4826 * mad)
    assert report.determined and report.num_fitted_pairs == 5
    # a spread over the limit, or too many minima at the search edge, is not a measurement
    assert not _geometry_report().with_pair_fits(focals, 0, max_spread=1.0).determined
    edge = _geometry_report().with_pair_fits(focals, pairs_at_edge=2)
    assert not edge.determined and "2 of 5 at the edge" in edge.message
    # agreement cannot make determined a video whose geometry does not determine f
    assert not _geometry_report(determined=False).with_pair_fits(focals, 0).determined


def test_profile_minima_finds_the_vertex_between_grid_points_and_flags_the_edges():
    grid = torch.linspace(-0.4, 0.4, 9, dtype=torch.float64)
    centres = torch.tensor([0.013, -0.21, 0.9, -0.9], dtype=torch.float64)
    losses = (grid[:, None] - centres[None]) ** 2 + 1.0
    vertex, at_edge = profile_minima(grid, losses)
    torch.testing.assert_close(vertex[:2], centres[:2])
    assert at_edge.tolist() == [False, False, True, True]
    torch.testing.assert_close(vertex[2:], torch.tensor([0.4, -0.4], dtype=torch.float64))


class _CameraVideos:
    """A datamodule stand-in: one camera filming one video (``clips`` times), with its true K
    and per-frame focal."""

    def __init__(self, sequence, clips: int = 1):
        self.sequence, self.clips = sequence, clips

    def camera_videos(self):
        return {0: [self.sequence.images] * self.clips}

    def camera_intrinsics(self):
        return {0: self.sequence.intrinsics[0]}

    def camera_frame_focals(self):
        return {0: self.sequence.intrinsics[:, 0, 0]}

    def camera_ids(self, split):
        return [0]


def _round_set_up(tmp_path, depth_net, sequence, start, zoom_frames: int = 0, clips: int = 1):
    """A model with one learnable camera and a trainer stand-in for a calibration round."""
    from types import SimpleNamespace

    model = SfMLitModule(
        depth_net,
        ObservedMotion(sequence, start),
        intrinsics="global",
        camera=PinholeCamera(initial_focal=start, lr=None, zoom_frames=zoom_frames),
        objective=Objective({"photometric": PhotometricReprojection()}),
    )
    trainer = SimpleNamespace(
        current_epoch=0,
        max_epochs=1,
        global_step=10,
        datamodule=_CameraVideos(sequence, clips),
        log_dir=str(tmp_path),
        default_root_dir=str(tmp_path),
    )
    return model, trainer


def _calibration_round(
    tmp_path, depth_net, sequence, start: float, zoom_frames: int = 0, clips: int = 1, **options
):
    from endosfm3d.callbacks.calibration import CameraCalibration

    model, trainer = _round_set_up(tmp_path, depth_net, sequence, start, zoom_frames, clips)
    callback = CameraCalibration(start=0.0, **options)
    callback.on_fit_start(trainer, model)
    callback.on_train_epoch_end(trainer, model)
    rounds = json.loads((tmp_path / "calibration.json").read_text())
    return model, rounds


def test_a_calibration_round_moves_the_camera_to_its_video_s_focal(tmp_path):
    sequence = render_clean("colon", "rotating", seed=5, frames=16)
    true = float(sequence.intrinsics[0, 0, 0]) / 80
    start = true * 0.85
    model, rounds = _calibration_round(tmp_path, GroundTruthDepth(sequence), sequence, start)
    entry = rounds[0]["cameras"]["0"]
    assert entry["before"] == pytest.approx(start, rel=1e-5)
    assert entry["determined"] == [True]
    assert float(model.camera.log_focal[0].exp()) == pytest.approx(entry["after"], rel=1e-6)
    assert entry["update"] == "measured"
    assert abs(entry["error_percent"]) < 3, entry
    assert entry["true"] == pytest.approx(true)


def test_a_calibration_round_keeps_a_camera_whose_fit_is_not_a_measurement(tmp_path):
    # a depth net that is still wrong: the pairs disagree, so the camera must not move
    sequence = render_clean("colon", "rotating", seed=5, frames=16)
    start = float(sequence.intrinsics[0, 0, 0]) / 80 * 0.85
    depth_net = DistortedDepth(sequence, exponent=0.5)
    model, rounds = _calibration_round(tmp_path, depth_net, sequence, start)
    entry = rounds[0]["cameras"]["0"]
    assert entry["determined"] == [False]
    # the pairs' own minima scatter, or pile at the edge of the search (0.7x-1.4x)
    spread, at_edge = entry["pair_spread_percent"][0], entry["pairs_at_edge"][0]
    assert spread > 15 or at_edge > 16 / 4, (spread, at_edge)
    assert entry["after"] == entry["before"] and entry["update"] == "kept"
    assert float(model.camera.log_focal[0].exp()) == pytest.approx(start, rel=1e-6)
    # told to use every fit whose geometry fixes f, the round moves it, held to max_change,
    # and still records the fit as not determined
    model, rounds = _calibration_round(
        tmp_path / "loose", depth_net, sequence, start, update="identifiable", max_change=1.1
    )
    entry = rounds[0]["cameras"]["0"]
    assert entry["determined"] == [False] and entry["update"] == "measured"
    ratio = entry["after"] / entry["before"]
    assert ratio != pytest.approx(1.0, abs=1e-4)
    assert 1 / 1.1 - 1e-6 <= ratio <= 1.1 + 1e-6
    assert ratio == pytest.approx(min(1.1, max(1 / 1.1, entry["fits"][0] / start)), rel=1e-5)


def test_a_round_with_zoom_knots_puts_the_video_s_zoom_profile_into_its_camera(tmp_path):
    """``zoom_knots``: a round also sets the camera's per-frame zoom to its video's fitted
    profile (exact depth and motion: the true relative focal to within 1.5 %), scored in
    ``calibration.json`` against the true profile."""
    sequence = render_clean("colon", "default", seed=3, intrinsics="zoom", supersampling=3)
    focal = sequence.intrinsics[:, 0, 0].double()
    start = 0.8 * float(focal.mean()) / 80
    model, rounds = _calibration_round(
        tmp_path, GroundTruthDepth(sequence), sequence, start, zoom_frames=20, zoom_knots=4
    )
    entry = rounds[0]["cameras"]["0"]
    table = model.camera.frame_log_zoom[0].double()
    true = focal.log() - focal.log().mean()
    assert float((table[:16] - true).abs().max()) < 0.015
    assert float(table[:16].mean()) == pytest.approx(0.0, abs=1e-6)
    assert bool((table[16:] == 0).all())
    assert entry["zoom_r"] > 0.99
    # its one focal is scored against the video's geometric-mean focal, not the first frame's
    geometric_mean = float(focal.log().mean().exp()) / 80
    assert entry["true"] == pytest.approx(geometric_mean)
    assert entry["error_percent"] == pytest.approx(100 * (entry["after"] / geometric_mean - 1))
    assert abs(entry["error_percent"]) < 1.5 < abs(100 * (entry["after"] * 80 / focal[0] - 1))
    manual = 100 * float((table[:16] - true).exp().sub(1).abs().mean())
    assert entry["zoom_error_percent"] == pytest.approx(manual, rel=1e-4)
    assert entry["zoom_percent"] == pytest.approx((100 * (table[:16].exp() - 1)).tolist(), abs=1e-4)


def test_zoom_knots_are_refused_at_fit_start_where_the_zoom_cannot_be_held_or_used(
    tmp_path, caplog
):
    """Refused before any training (``on_fit_start``): a camera without the table, a video
    longer than it or shorter than the knots, a camera of several videos, samples without
    camera ids or without frame numbers, and a zoom head (whose zoom the fitted profile
    already holds)."""
    from endosfm3d.callbacks.calibration import CameraCalibration

    sequence = render_clean("colon", "default", seed=3, frames=8, intrinsics="zoom")
    start = float(sequence.intrinsics[0, 0, 0]) / 80
    cases = [
        (dict(zoom_frames=0), 2, "set model.camera.zoom_frames"),
        (dict(zoom_frames=6), 2, "has 8 frames, more than model.camera.zoom_frames=6"),
        (dict(zoom_frames=12), 9, "model.calibration.zoom_knots=9"),
        (dict(zoom_frames=8, clips=2), 2, "camera 0 filmed 2 videos"),
    ]
    for case, knots, message in cases:
        model, trainer = _round_set_up(
            tmp_path, GroundTruthDepth(sequence), sequence, start, **case
        )
        with pytest.raises(ValueError, match=re.escape(message)):
            CameraCalibration(zoom_knots=knots).on_fit_start(trainer, model)
    model, trainer = _round_set_up(tmp_path, GroundTruthDepth(sequence), sequence, start, 8)
    trainer.datamodule.camera_ids = lambda split: None
    with pytest.raises(ValueError, match=re.escape("data.cameras=per_sequence")):
        CameraCalibration(zoom_knots=2).on_fit_start(trainer, model)
    # camera ids without frame numbers: the fitted zoom would never reach the warp
    model, trainer = _round_set_up(tmp_path, GroundTruthDepth(sequence), sequence, start, 8)
    sample = {"camera": torch.tensor(0)}
    trainer.datamodule.dataset = lambda split: [sample]
    with pytest.raises(ValueError, match=re.escape("no frame numbers")):
        CameraCalibration(zoom_knots=2).on_fit_start(trainer, model)
    sample["frame_number"] = torch.tensor([0, 1, 2])
    CameraCalibration(zoom_knots=2).on_fit_start(trainer, model)
    model, trainer = _round_set_up(tmp_path, GroundTruthDepth(sequence), sequence, start, 8)
    model.pose.predict_zoom = True
    with pytest.raises(ValueError, match=re.escape("model.pose.predict_zoom=true")):
        CameraCalibration(zoom_knots=2).on_fit_start(trainer, model)
    # the same set-up without either passes
    model, trainer = _round_set_up(tmp_path, GroundTruthDepth(sequence), sequence, start, 8)
    CameraCalibration(zoom_knots=2).on_fit_start(trainer, model)
    # a table that no round fills is said to be inert
    with caplog.at_level("WARNING", logger="endosfm3d.callbacks.calibration"):
        CameraCalibration(zoom_knots=0).on_fit_start(trainer, model)
    assert "model.camera.zoom_frames=8 but model.calibration.zoom_knots=0" in caplog.text
    # a datamodule that counts its videos' frames is asked for the counts, not the frames
    trainer.datamodule.camera_video_lengths = lambda: {0: [50]}
    trainer.datamodule.camera_videos = None  # not called
    with pytest.raises(ValueError, match=re.escape("has 50 frames, more than")):
        CameraCalibration(zoom_knots=2).on_fit_start(trainer, model)

    with pytest.raises(ValueError, match="zoom_knots=1"):
        CameraCalibration(zoom_knots=1)


def test_a_round_moves_only_determined_fits_unless_told_to_use_every_identifiable_one():
    from endosfm3d.callbacks.calibration import CameraCalibration

    agreeing = _geometry_report().with_pair_fits([0.7, 0.71, 0.69], pairs_at_edge=0)
    # the geometry fixes f, but the pairs disagree (a depth net early in training)
    disagreeing = _geometry_report().with_pair_fits([0.5, 0.7, 1.0], pairs_at_edge=0)
    assert agreeing.determined and not disagreeing.determined
    assert disagreeing.geometry_determines_focal
    current = {0: 0.6, 1: 0.6}
    fits = {0: [(0.7, agreeing)], 1: [(0.7, disagreeing)]}
    strict = CameraCalibration().decide(current, fits)
    assert strict[0] == (pytest.approx(0.7), "measured")
    assert strict[1] == (0.6, "kept")
    loose = CameraCalibration(update="identifiable").decide(current, fits)
    assert loose[1] == (pytest.approx(0.7), "measured")
    # a diverged fit moves nothing, however confident its report
    diverged = CameraCalibration(update="identifiable").decide(
        current, {0: [(math.nan, agreeing)], 1: [(math.inf, agreeing), (0.66, agreeing)]}
    )
    assert diverged[0] == (0.6, "kept") and diverged[1] == (pytest.approx(0.66), "measured")


def test_a_round_holds_every_move_to_max_change_and_takes_the_median_of_a_camera_s_fits():
    from endosfm3d.callbacks.calibration import CameraCalibration

    report = _geometry_report().with_pair_fits([1.0, 1.01], pairs_at_edge=0)
    fits = {
        0: [(2.0, report)],
        1: [(0.3, report)],
        2: [(0.7, report), (0.8, report), (5.0, report)],
    }
    decided = CameraCalibration(max_change=1.25).decide({0: 0.5, 1: 0.5, 2: 0.75}, fits)
    assert decided[0][0] == pytest.approx(0.5 * 1.25)
    assert decided[1][0] == pytest.approx(0.5 / 1.25)
    assert decided[2][0] == pytest.approx(0.8)


def test_pooling_gives_an_undetermined_camera_the_median_of_the_measured_ones():
    from endosfm3d.callbacks.calibration import CameraCalibration

    measured = _geometry_report().with_pair_fits([1.0, 1.01], pairs_at_edge=0)
    forward = IdentifiabilityReport.undetermined("no rotation")
    assert not forward.geometry_determines_focal
    current = {0: 0.6, 1: 0.6, 2: 0.6, 3: 0.6}
    fits = {0: [(0.64, measured)], 1: [(0.66, measured)], 2: [(0.7, measured)], 3: [(1.5, forward)]}
    kept = CameraCalibration().decide(current, fits)
    assert kept[3] == (0.6, "kept")
    pooled = CameraCalibration(undetermined="pool").decide(current, fits)
    assert pooled[3] == (pytest.approx(0.66), "pooled")
    assert [pooled[c][1] for c in range(3)] == ["measured"] * 3
    # the pooled move is held to max_change as well
    far = CameraCalibration(undetermined="pool", max_change=1.05).decide({**current, 3: 0.5}, fits)
    assert far[0][0] == pytest.approx(0.63)
    assert far[3] == (pytest.approx(0.525), "pooled")
    # nothing measured: nothing to pool from
    alone = CameraCalibration(undetermined="pool").decide({3: 0.6}, {3: fits[3]})
    assert alone[3] == (0.6, "kept")


def test_camera_calibration_refuses_unknown_update_rules():
    from endosfm3d.callbacks.calibration import CameraCalibration

    with pytest.raises(ValueError, match="update"):
        CameraCalibration(update="always")
    with pytest.raises(ValueError, match="undetermined"):
        CameraCalibration(undetermined="guess")
    with pytest.raises(ValueError, match="max_change"):
        CameraCalibration(max_change=0.9)
    with pytest.raises(ValueError, match="method"):
        CameraCalibration(method="guess")
    # before any training there is no depth or motion for the photometric fit
    with pytest.raises(ValueError, match="before_training needs method=tracks"):
        CameraCalibration(before_training=True)
    with pytest.raises(ValueError, match="no round would run at all"):
        CameraCalibration(method="tracks", start=None)
    assert not CameraCalibration(method="tracks", start=None, before_training=True).due(1, 1)
    with pytest.raises(ValueError, match=re.escape("unknown keys ['fit_aspekt']")):
        CameraCalibration(method="tracks", track_options={"fit_aspekt": False})
    CameraCalibration(method="tracks", track_options={"fit_aspect": False, "search_octaves": 1})
    with pytest.raises(ValueError, match="track_options is for method=tracks"):
        CameraCalibration(track_options={"fit_aspect": False})
    with pytest.raises(ValueError, match="model.calibration.zoom_knots"):
        CameraCalibration(method="tracks", track_options={"zoom_knots": 2})
    with pytest.raises(ValueError, match=re.escape("unexplained_fraction=1.5")):
        CameraCalibration(unexplained_fraction=1.5)


def test_a_pooling_round_writes_and_records_every_camera_s_decision(tmp_path, monkeypatch, caplog):
    from types import SimpleNamespace

    import endosfm3d.callbacks.calibration as rounds_module

    measured = _geometry_report().with_pair_fits([1.0, 1.01], pairs_at_edge=0)
    disagreeing = _geometry_report().with_pair_fits([0.5, 0.7, 1.0], pairs_at_edge=0)
    forward = IdentifiabilityReport.undetermined("no rotation")
    # camera id -> (the fit's f / W, its report); frames carry the camera id
    outcomes = {0: (0.7, measured), 1: (0.66, measured), 2: (1.5, forward), 3: (0.9, disagreeing)}

    seen_options = []

    def fake_calibration(model, frames, initial_focal, **options):
        seen_options.append(options)
        focal, report = outcomes[int(frames[0, 0, 0, 0])]
        K = torch.tensor([[focal * 80, 0.0, 40.0], [0.0, focal * 80, 32.0], [0.0, 0.0, 1.0]])
        return SimpleNamespace(K=K, identifiability=report)

    monkeypatch.setattr(rounds_module, "calibrate_video", fake_calibration)

    class Model(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.camera = PinholeCamera(initial_focal=0.6, num_cameras=4, lr=None)
            self.logged = {}
            self.device = torch.device("cpu")

        def log(self, name, value, **kwargs):
            self.logged[name] = value

    videos = {c: [torch.full((4, 3, 64, 80), float(c))] for c in outcomes}
    truths = {c: torch.tensor([[0.7 * 80, 0, 40], [0, 0.7 * 80, 32], [0, 0, 1.0]]) for c in videos}
    trainer = SimpleNamespace(
        current_epoch=0,
        max_epochs=1,
        global_step=3,
        datamodule=SimpleNamespace(camera_videos=lambda: videos, camera_intrinsics=lambda: truths),
        log_dir=str(tmp_path),
        default_root_dir=str(tmp_path),
    )
    model = Model()
    callback = rounds_module.CameraCalibration(
        start=0.0,
        undetermined="pool",
        max_change=1.25,
        fit_depth_contrast=True,
        unexplained_fraction=0.3,
    )
    with caplog.at_level("INFO", logger=rounds_module.__name__):
        callback.on_train_epoch_end(trainer, model)
    assert [options["fit_depth_contrast"] for options in seen_options] == [True] * 4
    assert [options["unexplained_fraction"] for options in seen_options] == [0.3] * 4
    cameras = json.loads((tmp_path / "calibration.json").read_text())[0]["cameras"]
    assert [cameras[str(c)]["update"] for c in range(4)] == [
        "measured",
        "measured",
        "pooled",
        "pooled",
    ]
    focals = model.camera.log_focal.detach().exp()
    # the median of two measured focals (0.7, 0.66) is the lower one
    torch.testing.assert_close(focals, torch.tensor([0.7, 0.66, 0.66, 0.66]))
    assert [cameras[str(c)]["after"] for c in range(4)] == pytest.approx(focals.tolist())
    assert cameras["2"]["error_percent"] == pytest.approx(100 * (0.66 / 0.7 - 1), rel=1e-4)
    assert "the median of the 2 measured cameras" in caplog.text
    assert "its video does not constrain f" in caplog.text
    assert "its frame pairs disagree on f" in caplog.text
    assert model.logged["train/camera_focal_err"] == pytest.approx(
        100 * 3 * (1 - 0.66 / 0.7) / 4, rel=1e-4
    )


def test_eval_and_reconstruct_pass_their_calibration_options_to_the_fit(monkeypatch):
    from omegaconf import OmegaConf

    import endosfm3d.calibration as calibration_module
    from endosfm3d.eval import calibrate_trajectory
    from endosfm3d.recon import ReconstructOptions
    from endosfm3d.recon.predictor import NetworkPredictor
    from endosfm3d.reconstruct import ReconstructConfig, options_from_config

    calls = []

    def recording_fit(model, frames, initial_focal, **options):
        calls.append((initial_focal, options))
        return "fit"

    monkeypatch.setattr(calibration_module, "calibrate_video", recording_fit)
    frames = torch.zeros(4, 3, 8, 10)
    predictor = NetworkPredictor.__new__(NetworkPredictor)
    predictor.model, predictor.device = None, torch.device("cpu")
    for contrast, gaps, compose, unexplained, refine, passes in (
        (False, None, False, 0.0, False, 1),
        (True, [1, 3], True, 0.3, True, 2),
    ):
        compensation = refine
        ev = OmegaConf.create(
            {
                "calibration": {
                    "method": "photometric",
                    "initial_focal": 0.7,
                    "zoom_knots": 0,
                    "fit_depth_contrast": contrast,
                    "gaps": gaps,
                    "compose_motion": compose,
                    "unexplained_fraction": unexplained,
                    "refine_motion": refine,
                    "zoom_flow_compensation": compensation,
                    "passes": passes,
                }
            }
        )
        assert calibrate_trajectory(None, frames, ev) == ("fit", 0.7)
        fit_options = {
            "fit_depth_contrast": contrast,
            "gaps": gaps,
            "compose_motion": compose,
            "unexplained_fraction": unexplained,
            "refinement": MOTION_REFINEMENT if refine else None,
        }
        assert predictor.calibrate(frames, 0.7, **fit_options) == "fit"
        for _, options in calls[-2:]:
            assert options["fit_depth_contrast"] is contrast
            assert options["gaps"] == gaps and options["compose_motion"] is compose
            assert options["unexplained_fraction"] == unexplained
            assert options["refinement"] is (MOTION_REFINEMENT if refine else None)
        assert calls[-2][1]["zoom_flow_compensation"] is compensation  # the eval's call
        assert calls[-2][1]["passes"] == passes
    assert len(calls) == 4
    # the eval config's defaults, and reconstruct's options by their names on the command line
    defaults = OmegaConf.load(Path(CONF_DIR) / "eval.yaml").eval.calibration
    assert defaults.fit_depth_contrast is False and defaults.compose_motion is False
    assert defaults.gaps is None
    # the feature tracks are the eval's test-time fit; reconstruct, for any video at any
    # size, keeps the frame pairs
    assert defaults.method == EVAL_CALIBRATION_METHOD == "tracks"
    assert ReconstructOptions().calibration_method == "photometric"
    # the measured test-time default, one value for eval, its fallback and reconstruct
    assert defaults.unexplained_fraction == TEST_TIME_UNEXPLAINED_FRACTION == 0.3
    assert ReconstructOptions().calibration_unexplained_fraction == TEST_TIME_UNEXPLAINED_FRACTION
    del ev.calibration.unexplained_fraction
    calibrate_trajectory(None, frames, ev)
    assert calls[-1][1]["unexplained_fraction"] == TEST_TIME_UNEXPLAINED_FRACTION
    assert defaults.refine_motion is False and defaults.zoom_flow_compensation is False
    assert defaults.passes == ReconstructOptions().calibration_passes == 1
    del ev.calibration.passes
    calibrate_trajectory(None, frames, ev)
    assert calls[-1][1]["passes"] == 1
    cfg = OmegaConf.merge(
        OmegaConf.structured(ReconstructConfig),
        OmegaConf.from_dotlist(
            [
                "input=v.mp4",
                "ckpt_path=m.ckpt",
                "out=o",
                "calibration_fit_depth_contrast=true",
                "calibration_gaps=[1,3]",
                "calibration_compose_motion=true",
                "calibration_unexplained_fraction=0.15",
                "calibration_refine_motion=true",
                "calibration_passes=3",
            ]
        ),
    )
    options = options_from_config(cfg, None)
    assert options.calibration_fit_depth_contrast is True
    assert list(options.calibration_gaps) == [1, 3] and options.calibration_compose_motion
    assert options.calibration_unexplained_fraction == 0.15
    assert options.calibration_refine_motion is True
    assert options.calibration_passes == 3
    # a gap below 1 is refused with the option named, before any fit
    ev.calibration.gaps = [0, 3]
    with pytest.raises(ValueError, match=re.escape("eval.calibration.gaps=[0, 3]")):
        calibrate_trajectory(None, frames, ev)
    # so is a fraction of pixels outside [0, 1)
    ev.calibration.gaps = None
    for bad in (1.0, -0.1, "0.3", True):
        ev.calibration.unexplained_fraction = bad
        with pytest.raises(
            ValueError, match=re.escape(f"eval.calibration.unexplained_fraction={bad!r}")
        ):
            calibrate_trajectory(None, frames, ev)
    # and a pass count that is not an integer of at least 1
    ev.calibration.unexplained_fraction = 0.0
    for bad in (0, 1.5):
        ev.calibration.passes = bad
        with pytest.raises(ValueError, match=re.escape(f"eval.calibration.passes={bad!r}")):
            calibrate_trajectory(None, frames, ev)
    del ev.calibration.passes
    # and a flag that is not true or false (the string "false" would be true)
    ev.calibration.unexplained_fraction = 0.0
    for key in ("fit_depth_contrast", "compose_motion", "refine_motion", "zoom_flow_compensation"):
        saved = ev.calibration[key]
        ev.calibration[key] = "false"
        with pytest.raises(ValueError, match=re.escape(f"eval.calibration.{key}='false'")):
            calibrate_trajectory(None, frames, ev)
        ev.calibration[key] = saved
    assert len(calls) == 6  # the refusals never reached the fit


def test_a_diverged_or_unmeasured_zoom_profile_leaves_the_camera_s_zoom_as_it_was(
    tmp_path, monkeypatch, caplog
):
    """Only a fit that moves its camera's focal as a measurement sets its zoom: camera 0's
    profile diverged, camera 2's fit is not a measurement (not determined), camera 1's is
    both finite and measured."""
    from types import SimpleNamespace

    import endosfm3d.callbacks.calibration as rounds_module

    agreeing = _geometry_report().with_pair_fits([1.0, 1.01], pairs_at_edge=0)
    undetermined = _geometry_report(determined=False)
    assert agreeing.determined and not undetermined.determined
    reports = {0: agreeing, 1: agreeing, 2: undetermined}
    K = torch.tensor([[56.0, 0.0, 40.0], [0.0, 56.0, 32.0], [0.0, 0.0, 1.0]])
    profiles = {
        0: torch.tensor([56.0, float("nan"), 56.0, 56.0]),
        1: 56.0 * torch.tensor([0.9, 1.0, 1.0, 1.1]),
        2: 56.0 * torch.tensor([0.8, 1.0, 1.0, 1.2]),
    }

    def fake_calibration(model, frames, initial_focal, **options):
        camera_id = int(frames[0, 0, 0, 0])
        return SimpleNamespace(
            K=K, identifiability=reports[camera_id], focal_per_frame=profiles[camera_id]
        )

    monkeypatch.setattr(rounds_module, "calibrate_video", fake_calibration)
    model = torch.nn.Module()
    model.camera = PinholeCamera(initial_focal=0.7, num_cameras=3, lr=None, zoom_frames=4)
    model.device = torch.device("cpu")
    model.log = lambda *args, **kwargs: None
    with torch.no_grad():
        model.camera.frame_log_zoom.fill_(0.05)
    videos = {c: [torch.full((4, 3, 64, 80), float(c))] for c in (0, 1, 2)}
    trainer = SimpleNamespace(
        current_epoch=0,
        max_epochs=1,
        global_step=3,
        datamodule=SimpleNamespace(camera_videos=lambda: videos),
        log_dir=str(tmp_path),
        default_root_dir=str(tmp_path),
    )
    callback = rounds_module.CameraCalibration(start=0.0, zoom_knots=2)
    with caplog.at_level("WARNING", logger=rounds_module.__name__):
        callback.on_train_epoch_end(trainer, model)
    torch.testing.assert_close(model.camera.frame_log_zoom[0], torch.full((4,), 0.05))
    expected = profiles[1].log() - profiles[1].log().mean()
    torch.testing.assert_close(model.camera.frame_log_zoom[1], expected)
    assert "camera 0: its zoom profile diverged" in caplog.text
    torch.testing.assert_close(model.camera.frame_log_zoom[2], torch.full((4,), 0.05))
    assert "camera 2: its zoom profile kept as it was, its fit not a measurement" in caplog.text


class _CountingDepth(GroundTruthDepth):
    """The renderer's depth, counting the frames it was asked for."""

    def __init__(self, sequence):
        super().__init__(sequence)
        self.frames_seen = 0

    def forward(self, images):
        self.frames_seen += len(images)
        return super().forward(images)


def test_a_tracks_round_fits_the_camera_before_training_from_one_depth_and_later_from_the_net(
    tmp_path,
):
    """``method="tracks"``: a round before the first step (``before_training``) fits each
    video's feature tracks with every point started at one depth, never asking the untrained
    depth net; a round after an epoch starts at the net's depth. Both move the camera from
    0.85x to the video's focal (16 rendered 128x160 frames of the colon: -1.9 % either way
    here, its tolerance 5 %), and set its aspect fy / fx to the fit's."""
    from endosfm3d.callbacks.calibration import CameraCalibration

    sequence = render_clean("colon", "default", seed=3, frames=16, size=(128, 160))
    true = float(sequence.intrinsics[0, 0, 0]) / 160
    start = 0.85 * true
    depth_net = _CountingDepth(sequence)
    model, trainer = _round_set_up(tmp_path, depth_net, sequence, start)
    callback = CameraCalibration(
        method="tracks", before_training=True, every_n_epochs=0, max_change=None
    )
    # a resumed training (its cameras in the checkpoint) runs no round before its first step
    callback.on_train_start(trainer, model)
    assert not (tmp_path / "calibration.json").exists()
    trainer.global_step = 0
    callback.on_train_start(trainer, model)
    assert depth_net.frames_seen == 0
    (entry,) = json.loads((tmp_path / "calibration.json").read_text())[0]["cameras"].values()
    assert entry["method"] == "tracks" and entry["update"] == "measured"
    assert entry["determined"] == [True] and entry["before"] == pytest.approx(start, rel=1e-5)
    assert abs(entry["error_percent"]) < 3 < 100 * (1 - start / true), entry
    # the camera holds the fit: fx = f exp(log_aspect / 2), fy / fx recorded
    log_focal, log_aspect = float(model.camera.log_focal[0]), float(model.camera.log_aspect[0])
    assert math.exp(log_focal) == pytest.approx(entry["after"], rel=1e-6)
    assert entry["aspect"] == pytest.approx(math.exp(-log_aspect), rel=1e-6)
    assert log_aspect != 0.0 and abs(log_aspect) < 0.05
    fx = math.exp(log_focal + 0.5 * log_aspect)
    assert entry["error_percent"] == pytest.approx(100 * (fx / true - 1), rel=1e-6)
    # after an epoch (the first, start=0.4 of 1): from the net's depth, of every frame
    model.camera.log_focal.data.fill_(math.log(start))
    model.camera.log_aspect.data.zero_()
    callback.on_train_epoch_end(trainer, model)
    assert depth_net.frames_seen == len(sequence.images)
    rounds = json.loads((tmp_path / "calibration.json").read_text())
    assert [r["epoch"] for r in rounds] == [0, 1]
    later = rounds[1]["cameras"]["0"]
    assert later["update"] == "measured" and abs(later["error_percent"]) < 3, later
    # every_n_epochs=0: no round after the first (of 4 epochs, after epoch ceil(0.4 * 4))
    assert [callback.due(e, 4) for e in (1, 2, 3, 4)] == [False, True, False, False]


def test_a_tracks_round_keeps_a_camera_whose_video_has_too_little_texture(tmp_path):
    """A video the tracker finds no features in is no measurement: its camera is kept, the
    round records why, and training goes on."""
    from endosfm3d.callbacks.calibration import CameraCalibration

    sequence = render_clean("colon", "default", seed=3, frames=8)
    sequence.images = torch.full_like(sequence.images, 0.5)
    model, trainer = _round_set_up(tmp_path, GroundTruthDepth(sequence), sequence, 0.7)
    CameraCalibration(method="tracks", start=0.0).on_train_epoch_end(trainer, model)
    (entry,) = json.loads((tmp_path / "calibration.json").read_text())[0]["cameras"].values()
    assert entry["update"] == "kept" and entry["determined"] == [False]
    assert entry["tolerance_percent"] == [None]
    assert float(model.camera.log_focal[0].exp()) == pytest.approx(0.7, rel=1e-6)


def test_the_eval_s_track_fit_falls_back_to_the_frame_pairs_on_a_textureless_trajectory(
    monkeypatch, caplog
):
    """``eval.calibration.method=tracks`` (the default) on frames with nothing to track: the
    trajectory is calibrated on its frame pairs instead, with a warning naming it."""
    import logging

    from omegaconf import OmegaConf

    import endosfm3d.calibration as calibration_module
    from endosfm3d.eval import calibrate_trajectory

    calls = []

    def recording_fit(model, frames, initial_focal, **options):
        calls.append(initial_focal)
        return "pairs' fit"

    monkeypatch.setattr(calibration_module, "calibrate_video", recording_fit)
    monkeypatch.setattr(
        calibration_module,
        "frame_depths",
        lambda model, frames, batch: torch.ones(len(frames), *frames.shape[-2:]),
    )
    frames = torch.full((6, 3, 32, 40), 0.5)
    ev = OmegaConf.create({"batch_size": 2, "calibration": {"initial_focal": 0.7}})
    with caplog.at_level(logging.WARNING, logger="endosfm3d.eval"):
        assert calibrate_trajectory(None, frames, ev, "test9_flat") == ("pairs' fit", 0.7)
    assert calls == [0.7]
    assert "test9_flat: only 0 feature tracks" in caplog.text
    assert "calibrated on its frame pairs instead" in caplog.text
