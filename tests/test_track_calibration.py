"""The focal length from feature tracks (endosfm3d.track_calibration).

Exact tracks (random points seen by a known camera path) test the bundle adjustment and the
profile; rendered videos test the tracker and the whole fit.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from calibration_oracles import render_clean

from endosfm3d.track_calibration import (
    FeatureTracks,
    TrackGeometry,
    bundle_adjust,
    calibrate_from_tracks,
    focal_profile,
    initial_geometry,
    normalise_illumination,
    observation_residuals,
    track_features,
)

WIDTH, HEIGHT, FOCAL = 160, 128, 131.0
CENTRE = (WIDTH / 2 - 0.5, HEIGHT / 2 - 0.5)


def _rotation(axis_angle) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis_angle, dtype=np.float64))[0]


def exact_tracks(
    motion: str,
    frames: int = 12,
    points: int = 150,
    seed: int = 0,
    log_zoom_end: float = 0.0,
    principal_point: tuple[float, float] = CENTRE,
    aspect: float = 1.0,
):
    """Points on a bumpy surface 3-6 units ahead, seen by a camera that rotates and moves
    sideways (``"rotating"``) or only moves forward (``"forward"``); every point is tracked
    in the frames where it stays in view. With ``log_zoom_end``, frame k's focal is
    ``FOCAL * exp(log_zoom_end * k / (frames - 1))`` (a zoom; frame 0 at FOCAL); the camera's
    principal point is ``principal_point`` (OpenCV pixels), its vertical focal ``aspect`` times
    its horizontal one. Returns the tracks and the true geometry."""
    rng = np.random.default_rng(seed)
    # at whole pixels, so that a depth map holds each point's depth exactly there
    pixels = rng.choice((WIDTH - 20) * (HEIGHT - 20), points, replace=False)
    uv0 = np.c_[pixels % (WIDTH - 20) + 10, pixels // (WIDTH - 20) + 10].astype(np.float64)
    depth = 4 + np.sin(uv0[:, 0] / 20) + 0.5 * rng.standard_normal(points).clip(-2, 2)
    axes = np.array([FOCAL, FOCAL * aspect])
    rays = np.c_[(uv0 - principal_point) / axes, np.ones(points)]
    world = rays * depth[:, None]
    R, t = [], []
    for k in range(frames):
        if motion == "rotating":
            R.append(_rotation([0.03 * k, -0.04 * k, 0.01 * k]))
            t.append(np.array([0.05 * k, 0.02 * k, 0.03 * k]))
        else:
            R.append(np.eye(3))
            t.append(np.array([0.0, 0.0, -0.12 * k]))
    track, frame, uv = [], [], []
    for k in range(frames):
        seen = world @ R[k].T + t[k]
        focal = FOCAL * np.exp(log_zoom_end * k / (frames - 1))
        pixels = seen[:, :2] / seen[:, 2:] * focal * axes / FOCAL + principal_point
        inside = (pixels >= 0).all(1) & (pixels[:, 0] < WIDTH) & (pixels[:, 1] < HEIGHT)
        inside &= seen[:, 2] > 0.5
        for j in np.flatnonzero(inside):
            track.append(j)
            frame.append(k)
            uv.append(pixels[j])
    tracks = FeatureTracks(np.array(track), np.array(frame), np.array(uv), frames)
    # every point is first seen in frame 0, at uv0
    geometry = TrackGeometry(
        torch.from_numpy(np.stack(R)),
        torch.from_numpy(np.stack(t)),
        torch.from_numpy(-np.log(depth)),
    )
    return tracks, geometry


def _perturbed(geometry: TrackGeometry, seed: int = 1) -> TrackGeometry:
    g = torch.Generator().manual_seed(seed)
    R = geometry.R.clone()
    for k in range(1, len(R)):
        small = torch.randn(3, generator=g, dtype=torch.float64) * 0.01
        R[k] = torch.from_numpy(_rotation(small.numpy())) @ R[k]
    t = geometry.t + torch.randn(geometry.t.shape, generator=g, dtype=torch.float64) * 0.02
    t[0] = 0
    rho = (
        geometry.log_inverse_depth
        + torch.randn(len(geometry.log_inverse_depth), generator=g, dtype=torch.float64) * 0.05
    )
    return TrackGeometry(R, t, rho)


def _exact_depths(tracks: FeatureTracks, truth: TrackGeometry, scale: float = 1.0) -> torch.Tensor:
    """Depth maps whose frame 0 (every track's reference) holds each point's true depth times
    ``scale`` at its whole pixel; the other frames a constant (no track starts there)."""
    depth = np.exp(-truth.log_inverse_depth.numpy())
    depths = torch.full((tracks.num_frames, HEIGHT, WIDTH), 4.0, dtype=torch.float64)
    for j, (u, v) in enumerate(np.rint(tracks.uv[tracks.references()]).astype(int)):
        depths[0, v, u] = scale * depth[j]
    return depths


def _pnp_start(tracks: FeatureTracks, truth: TrackGeometry):
    """What calibrate_from_tracks starts every focal of the profile from, with exact depth."""
    depths = _exact_depths(tracks, truth)
    return lambda focal: initial_geometry(tracks, depths, focal, CENTRE)


def test_the_analytic_jacobians_match_central_differences():
    tracks, truth = exact_tracks("rotating", frames=6, points=20)
    geometry = _perturbed(truth)
    reference = tracks.references()
    others = np.setdiff1d(np.arange(len(tracks.track)), reference)[:15]
    frame, track = tracks.frame[others], tracks.track[others]
    ref_frame = tracks.frame[reference][track]
    uv = torch.from_numpy(tracks.uv)
    inputs = (
        geometry.R[frame],
        geometry.t[frame],
        geometry.R[ref_frame],
        geometry.t[ref_frame],
        geometry.log_inverse_depth[track],
        uv[reference][track],
        uv[others],
    )

    def perturbed(delta: torch.Tensor) -> torch.Tensor:
        R_obs, t_obs, R_ref, t_ref, rho, uv_ref, uv_obs = inputs
        m = len(rho)
        R_obs = torch.from_numpy(_rotation(delta[0:3].numpy())).expand(m, 3, 3) @ R_obs
        R_ref = torch.from_numpy(_rotation(delta[6:9].numpy())).expand(m, 3, 3) @ R_ref
        return observation_residuals(
            R_obs,
            t_obs + delta[3:6],
            R_ref,
            t_ref + delta[9:12],
            rho + delta[12],
            uv_ref,
            uv_obs,
            FOCAL,
            CENTRE,
        )

    _, analytic = observation_residuals(*inputs, FOCAL, CENTRE, jacobian=True)
    eps = 1e-6
    for i in range(13):
        delta = torch.zeros(13, dtype=torch.float64)
        delta[i] = eps
        numeric = (perturbed(delta) - perturbed(-delta)) / (2 * eps)
        assert torch.allclose(analytic[..., i], numeric, atol=1e-5, rtol=1e-5), i
    # a zoom: each camera its own focal; two more columns, the first 13 as before at zero zoom
    g = torch.Generator().manual_seed(3)
    log_zoom_obs = 0.1 * torch.randn(len(others), generator=g, dtype=torch.float64)
    log_zoom_ref = 0.1 * torch.randn(len(others), generator=g, dtype=torch.float64)

    def zoomed(delta: torch.Tensor, obs: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        return observation_residuals(
            *inputs, FOCAL, CENTRE, log_zoom_obs=obs + delta[0], log_zoom_ref=ref + delta[1]
        )

    zero = torch.zeros(len(others), dtype=torch.float64)
    _, at_zero = observation_residuals(
        *inputs, FOCAL, CENTRE, True, log_zoom_obs=zero, log_zoom_ref=zero
    )
    assert at_zero.shape[-1] == 15 and torch.allclose(at_zero[..., :13], analytic)
    _, analytic_zoom = observation_residuals(
        *inputs, FOCAL, CENTRE, True, log_zoom_obs=log_zoom_obs, log_zoom_ref=log_zoom_ref
    )
    for i in range(2):
        delta = torch.zeros(2, dtype=torch.float64)
        delta[i] = eps
        numeric = (
            zoomed(delta, log_zoom_obs, log_zoom_ref) - zoomed(-delta, log_zoom_obs, log_zoom_ref)
        ) / (2 * eps)
        assert torch.allclose(analytic_zoom[..., 13 + i], numeric, atol=1e-5, rtol=1e-5), i
    # the principal point's two columns (after the zoom's)
    _, with_centre = observation_residuals(
        *inputs, FOCAL, CENTRE, True, log_zoom_obs, log_zoom_ref, centre_columns=True
    )
    assert with_centre.shape[-1] == 17
    _, centre_only = observation_residuals(*inputs, FOCAL, CENTRE, True, centre_columns=True)
    assert centre_only.shape[-1] == 15 and torch.allclose(centre_only[..., :13], analytic)

    def centre_derivative(axis: int, **options) -> torch.Tensor:
        """The residuals' central difference in the principal point's ``axis``."""
        plus, minus = (list(CENTRE), list(CENTRE))
        plus[axis] += eps
        minus[axis] -= eps
        return (
            observation_residuals(*inputs, FOCAL, tuple(plus), **options)
            - observation_residuals(*inputs, FOCAL, tuple(minus), **options)
        ) / (2 * eps)

    for i in range(2):
        numeric = centre_derivative(i, log_zoom_obs=log_zoom_obs, log_zoom_ref=log_zoom_ref)
        assert torch.allclose(with_centre[..., 15 + i], numeric, atol=1e-5, rtol=1e-5), i
        numeric = centre_derivative(i)
        assert torch.allclose(centre_only[..., 13 + i], numeric, atol=1e-5, rtol=1e-5), i
    # a non-square camera (vertical focal 3 % longer): the aspect's column comes last, after
    # the zoom's and the principal point's, and every other column holds at that aspect
    log_aspect = math.log(1.03)

    def aspect_residuals(b: float, columns: bool = False):
        return observation_residuals(
            *inputs,
            FOCAL,
            CENTRE,
            columns,
            log_zoom_obs,
            log_zoom_ref,
            centre_columns=columns,
            log_aspect=b,
            aspect_column=columns,
        )

    _, with_aspect = aspect_residuals(log_aspect, True)
    assert with_aspect.shape[-1] == 18
    numeric = (aspect_residuals(log_aspect + eps) - aspect_residuals(log_aspect - eps)) / (2 * eps)
    assert torch.allclose(with_aspect[..., 17], numeric, atol=1e-5, rtol=1e-5)
    for i in range(3):  # the observing pose's rotation: the projection's rows scale by axis
        delta = torch.zeros(13, dtype=torch.float64)
        delta[i] = eps
        R_obs = inputs[0]
        m = len(R_obs)
        turned = [
            torch.from_numpy(_rotation(d[0:3].numpy())).expand(m, 3, 3) @ R_obs
            for d in (delta, -delta)
        ]
        plus, minus = (
            observation_residuals(
                r,
                *inputs[1:],
                FOCAL,
                CENTRE,
                log_zoom_obs=log_zoom_obs,
                log_zoom_ref=log_zoom_ref,
                log_aspect=log_aspect,
            )
            for r in turned
        )
        assert torch.allclose(with_aspect[..., i], (plus - minus) / (2 * eps), atol=1e-5, rtol=1e-5)
    # the principal point's columns at that aspect: its y moves the reference ray by 1 / fy
    for i in range(2):
        numeric = centre_derivative(
            i, log_zoom_obs=log_zoom_obs, log_zoom_ref=log_zoom_ref, log_aspect=log_aspect
        )
        assert torch.allclose(with_aspect[..., 15 + i], numeric, atol=1e-5, rtol=1e-5), i
    # the zoom's columns at that aspect
    for i in range(2):
        delta = torch.zeros(2, dtype=torch.float64)
        delta[i] = eps
        plus, minus = (
            observation_residuals(
                *inputs,
                FOCAL,
                CENTRE,
                log_zoom_obs=log_zoom_obs + d[0],
                log_zoom_ref=log_zoom_ref + d[1],
                log_aspect=log_aspect,
            )
            for d in (delta, -delta)
        )
        assert torch.allclose(
            with_aspect[..., 13 + i], (plus - minus) / (2 * eps), atol=1e-5, rtol=1e-5
        ), i


def test_bundle_adjustment_at_the_true_focal_returns_to_zero_reprojection_error():
    tracks, truth = exact_tracks("rotating")
    start = _perturbed(truth)
    before = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=0)
    fit = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=30)
    assert float(before.errors.mean()) > 1.0
    assert float(fit.errors.max()) < 1e-4
    assert fit.cost < 1e-6
    # frame 0 is the world: held
    assert torch.equal(fit.geometry.R[0], start.R[0]) and torch.equal(fit.geometry.t[0], start.t[0])


def test_a_point_run_off_to_infinity_does_not_stall_the_bundle_adjustment():
    """A warm start can carry a point to a depth where its views no longer move it (no
    curvature left); the damping must still bound its step, and the rest still converge."""
    tracks, truth = exact_tracks("rotating")
    start = _perturbed(truth)
    start.log_inverse_depth[0] = -15.0  # 3 million times farther than the scene
    fit = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=30)
    assert math.isfinite(fit.cost) and fit.iterations > 1
    others = tracks.track[tracks.non_references()] != 0
    assert float(fit.errors[torch.from_numpy(others)].median()) < 1e-3


def test_a_zoom_profile_is_fitted_with_the_geometry():
    """Exact tracks of a camera zooming in by 20 % over 12 frames: with a two-knot zoom the
    bundle adjustment returns to zero error at the true zoom; holding one focal, it cannot."""
    tracks, truth = exact_tracks("rotating", log_zoom_end=math.log(1.2))
    basis = torch.linspace(0, 1, tracks.num_frames, dtype=torch.float64)[:, None]
    start = _perturbed(truth)
    fit = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=50, zoom_basis=basis)
    assert float(fit.errors.max()) < 1e-3
    assert float(fit.geometry.log_zoom_knots[0]) == pytest.approx(math.log(1.2), abs=1e-4)
    held = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=50)
    assert float(held.errors.median()) > 0.1
    with pytest.raises(ValueError, match="row per frame"):
        bundle_adjust(tracks, start, FOCAL, CENTRE, zoom_basis=basis[:-1])


def test_an_off_centre_principal_point_is_fitted_with_the_geometry():
    """Exact tracks of a camera whose principal point is 6 px right and 4 px up of the image
    centre: fitted from the centre, the bundle adjustment returns to zero error at the true
    point (also with a zoom beside it); held at the centre it barely cannot (the point is
    weakly determined); the profile finds the focal and the point."""
    true_point = (CENTRE[0] + 6.0, CENTRE[1] - 4.0)
    tracks, truth = exact_tracks("rotating", principal_point=true_point)
    start = _perturbed(truth)
    fit = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=50, fit_centre=True)
    assert float(fit.errors.max()) < 1e-3
    assert fit.geometry.principal_point == pytest.approx(true_point, abs=1e-3)
    held = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=50)
    assert float(held.errors.max()) > 100 * float(fit.errors.max())
    zooming, zoom_truth = exact_tracks(
        "rotating", principal_point=true_point, log_zoom_end=math.log(1.2)
    )
    basis = torch.linspace(0, 1, zooming.num_frames, dtype=torch.float64)[:, None]
    both = bundle_adjust(
        zooming, _perturbed(zoom_truth), FOCAL, CENTRE, 50, zoom_basis=basis, fit_centre=True
    )
    assert float(both.errors.max()) < 1e-3
    assert both.geometry.principal_point == pytest.approx(true_point, abs=1e-3)
    assert float(both.geometry.log_zoom_knots[0]) == pytest.approx(math.log(1.2), abs=1e-4)
    profile = focal_profile(
        tracks,
        lambda focal: initial_geometry(tracks, _exact_depths(tracks, truth), focal, CENTRE),
        0.8 * FOCAL,
        CENTRE,
        fit_centre=True,
    )
    assert profile.focal == pytest.approx(FOCAL, rel=0.01)
    assert profile.principal_point == pytest.approx(true_point, abs=0.5)
    # K in continuous pixels (the centre of pixel j at j + 0.5): 6 px right, 4 px up of W/2, H/2
    assert float(profile.K[0, 2]) == pytest.approx(WIDTH / 2 + 6, abs=0.5)
    assert float(profile.K[1, 2]) == pytest.approx(HEIGHT / 2 - 4, abs=0.5)


def test_a_non_square_camera_s_aspect_is_fitted_with_the_geometry():
    """Exact tracks of a camera whose vertical focal is 2 % shorter than its horizontal one:
    fitted from square pixels, the bundle adjustment returns to zero error at the true aspect
    and the profile finds both focals; held square, it cannot, and the profile's focal moves
    off the horizontal one."""
    aspect = 0.98
    tracks, truth = exact_tracks("rotating", aspect=aspect)
    start = _perturbed(truth)
    fit = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=50, fit_aspect=True)
    assert float(fit.errors.max()) < 1e-3
    assert fit.geometry.log_aspect == pytest.approx(math.log(aspect), abs=1e-5)
    held = bundle_adjust(tracks, start, FOCAL, CENTRE, iterations=50)
    assert held.geometry.log_aspect is None
    assert float(held.errors.max()) > 100 * float(fit.errors.max())
    # with a zoom and the principal point beside it (all four camera blocks at once)
    zooming, zoom_truth = exact_tracks("rotating", aspect=aspect, log_zoom_end=math.log(1.2))
    basis = torch.linspace(0, 1, zooming.num_frames, dtype=torch.float64)[:, None]
    every = bundle_adjust(
        zooming,
        _perturbed(zoom_truth),
        FOCAL,
        CENTRE,
        50,
        zoom_basis=basis,
        fit_centre=True,
        fit_aspect=True,
    )
    assert float(every.errors.max()) < 1e-3
    assert every.geometry.log_aspect == pytest.approx(math.log(aspect), abs=1e-4)
    assert float(every.geometry.log_zoom_knots[0]) == pytest.approx(math.log(1.2), abs=1e-4)
    profiles = {
        fitted: focal_profile(
            tracks, _pnp_start(tracks, truth), 0.8 * FOCAL, CENTRE, fit_aspect=fitted
        )
        for fitted in (False, True)
    }
    assert profiles[True].focal == pytest.approx(FOCAL, rel=0.002)
    assert float(profiles[True].K[1, 1]) == pytest.approx(aspect * FOCAL, rel=0.002)
    assert profiles[True].to_dict()["aspect_fitted"]
    assert abs(profiles[False].focal / FOCAL - 1) > 0.005
    assert float(profiles[False].K[1, 1]) == pytest.approx(profiles[False].focal)


def test_the_profile_with_a_zoom_finds_every_frame_s_focal():
    tracks, truth = exact_tracks("rotating", log_zoom_end=math.log(1.2))
    basis = torch.linspace(0, 1, tracks.num_frames, dtype=torch.float64)[:, None]
    profile = focal_profile(
        tracks, _pnp_start(tracks, truth), 0.8 * FOCAL, CENTRE, zoom_basis=basis
    )
    true = FOCAL * torch.exp(math.log(1.2) * torch.linspace(0, 1, tracks.num_frames))
    assert profile.focal == pytest.approx(FOCAL, rel=0.01)
    assert torch.allclose(profile.focal_per_frame, true.double(), rtol=0.01)
    assert profile.to_dict()["focal_per_frame"][-1] == pytest.approx(1.2 * FOCAL, rel=0.01)


def test_the_profile_finds_the_true_focal_of_a_rotating_camera_from_either_side():
    tracks, truth = exact_tracks("rotating")
    for scale in (0.7, 1.3):
        profile = focal_profile(tracks, _pnp_start(tracks, truth), scale * FOCAL, CENTRE)
        assert profile.focal == pytest.approx(FOCAL, rel=0.005), scale
        assert profile.determined and profile.focal_tolerance < 5


def test_pure_forward_motion_does_not_determine_the_focal():
    """Flow of a translation along the optical axis does not depend on f: any focal fits."""
    tracks, truth = exact_tracks("forward")
    profile = focal_profile(tracks, _pnp_start(tracks, truth), 0.8 * FOCAL, CENTRE)
    assert not profile.determined
    assert profile.focal_tolerance > 25 or profile.at_edge
    assert "NOT determined" in profile.message
    rotating_tracks, rotating_truth = exact_tracks("rotating")
    rotating = focal_profile(
        rotating_tracks, _pnp_start(rotating_tracks, rotating_truth), 0.8 * FOCAL, CENTRE
    )
    assert rotating.focal_tolerance < profile.focal_tolerance


def test_initial_geometry_recovers_the_poses_from_a_depth_map_of_another_scale():
    """PnP on points from a depth map 4/3 too far gives the true rotations and the
    translations 4/3 too long: the same tracks, exactly (monocular scale is free)."""
    tracks, truth = exact_tracks("rotating", frames=8)
    depth = np.exp(-truth.log_inverse_depth.numpy())
    geometry = initial_geometry(tracks, _exact_depths(tracks, truth, 4 / 3), FOCAL, CENTRE)
    assert torch.allclose(
        geometry.log_inverse_depth, torch.from_numpy(-np.log(4 / 3 * depth)), atol=1e-9
    )
    assert torch.allclose(geometry.R, truth.R, atol=1e-6)
    assert torch.allclose(geometry.t, 4 / 3 * truth.t, atol=1e-5)
    assert float(bundle_adjust(tracks, geometry, FOCAL, CENTRE, iterations=0).errors.max()) < 1e-3


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (HEIGHT * 2, WIDTH * 2)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 2.0)


def test_tracks_follow_a_known_subpixel_shift_and_end_at_max_length():
    texture = _texture()
    shift = np.array([0.7, -0.4])
    frames = []
    for k in range(8):
        move = np.float32([[1, 0, -40 + shift[0] * k], [0, 1, -30 + shift[1] * k]])
        warped = cv2.warpAffine(texture, move, (WIDTH, HEIGHT), flags=cv2.INTER_CUBIC)
        frames.append(normalise_illumination(np.clip(warped, 0, 255).astype(np.uint8)))
    tracks = track_features(frames)
    assert tracks.num_tracks > 100
    reference = tracks.references()
    moved = tracks.uv - tracks.uv[reference][tracks.track]
    age = (tracks.frame - tracks.frame[reference][tracks.track])[:, None]
    error = np.linalg.norm(moved - age * shift, axis=1)
    assert np.median(error) < 0.05 and np.percentile(error, 95) < 0.2
    # every track has at least min_length frames, and with max_length at most that
    assert np.bincount(tracks.track).min() >= 3
    short = track_features(frames, max_length=4)
    assert np.bincount(short.track).max() == 4
    assert short.num_tracks > tracks.num_tracks  # ended tracks make room for new corners


def test_affine_refinement_follows_a_stretching_patch_without_drift():
    """A texture that grows by 4 % a frame and turns by 1 degree (what a wall seen while
    approaching does to its patches): translation steps drift, the affine refinement against
    each track's first patch does not."""
    texture = _texture(2)
    centre = np.array([WIDTH / 2 - 0.5, HEIGHT / 2 - 0.5])
    maps = []
    frames = []
    for k in range(10):
        # frame k's pixel = A_k (texture pixel - texture centre) + image centre
        scale, angle = 1.04**k, np.deg2rad(1.0 * k)
        linear = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        offset = centre - linear @ np.array([WIDTH - 0.5, HEIGHT - 0.5])
        maps.append((linear, offset))
        warp = np.c_[linear, offset].astype(np.float32)
        image = cv2.warpAffine(texture, warp, (WIDTH, HEIGHT), flags=cv2.INTER_CUBIC)
        frames.append(normalise_illumination(np.clip(image, 0, 255).astype(np.uint8)))

    def errors(tracks: FeatureTracks) -> tuple[np.ndarray, np.ndarray]:
        reference = tracks.references()
        first_uv = tracks.uv[reference][tracks.track]
        first_frame = tracks.frame[reference][tracks.track]
        true = np.empty_like(tracks.uv)
        for m, (k0, k) in enumerate(zip(first_frame, tracks.frame)):
            (L0, o0), (L, o) = maps[k0], maps[k]
            true[m] = L @ np.linalg.solve(L0, first_uv[m] - o0) + o
        age = tracks.frame - first_frame
        return np.linalg.norm(tracks.uv - true, axis=1), age

    plain_error, plain_age = errors(track_features(frames))
    affine_error, affine_age = errors(track_features(frames, affine_template_px=15))
    old = affine_age >= 5
    assert old.sum() > 100 and (plain_age >= 5).sum() > 100
    assert np.median(affine_error[old]) < 0.15  # measured 0.075 px (translation: 0.53)
    assert np.median(affine_error[old]) < 0.5 * np.median(plain_error[plain_age >= 5])


def test_homography_refinement_follows_a_plane_s_perspective_that_affine_cannot():
    """A textured plane that grows by 3 % a frame and turns away about the vertical axis (its
    homography's perspective term grows by 0.004 / px a frame): the affine refinement is off
    by its second-order term, the homography's is the plane's exact motion."""
    texture = _texture(2)
    centre = np.array([WIDTH / 2 - 0.5, HEIGHT / 2 - 0.5])
    to_texture_centre = np.array([[1, 0, -(WIDTH - 0.5)], [0, 1, -(HEIGHT - 0.5)], [0, 0, 1.0]])
    to_image_centre = np.array([[1, 0, centre[0]], [0, 1, centre[1]], [0, 0, 1.0]])
    maps, frames = [], []
    for k in range(10):
        perspective = np.array([[1.03**k, 0, 0], [0, 1.03**k, 0], [0.004 * k, 0, 1.0]])
        homography = to_image_centre @ perspective @ to_texture_centre
        maps.append(homography)
        image = cv2.warpPerspective(texture, homography, (WIDTH, HEIGHT), flags=cv2.INTER_CUBIC)
        frames.append(normalise_illumination(np.clip(image, 0, 255).astype(np.uint8)))

    def old_errors(tracks: FeatureTracks) -> np.ndarray:
        reference = tracks.references()
        first_uv = tracks.uv[reference][tracks.track]
        first_frame = tracks.frame[reference][tracks.track]
        error = np.empty(len(tracks.uv))
        for m, (k0, k) in enumerate(zip(first_frame, tracks.frame)):
            seen = maps[k] @ np.linalg.solve(maps[k0], np.r_[first_uv[m], 1.0])
            error[m] = np.linalg.norm(tracks.uv[m] - seen[:2] / seen[2])
        old = tracks.frame - first_frame >= 5
        assert old.sum() > 100
        return error[old]

    affine = old_errors(track_features(frames, affine_template_px=15))
    homography = old_errors(
        track_features(frames, affine_template_px=15, template_motion="homography")
    )
    assert np.median(homography) < 0.3  # measured 0.19 px (affine: 0.51)
    assert np.median(homography) < 0.5 * np.median(affine)
    with pytest.raises(ValueError, match="template_motion"):
        track_features(frames, affine_template_px=15, template_motion="projective")


def test_a_shading_that_moves_with_the_camera_is_normalised_away():
    """A light fixed to the camera brightens the image centre in every frame; the tracks of a
    shifted texture under it must still follow the texture."""
    texture = _texture(1)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    light = 0.3 + 0.7 * np.exp(-((xx - WIDTH / 2) ** 2 + (yy - HEIGHT / 2) ** 2) / (2 * 40.0**2))
    shift = np.array([1.1, 0.6])
    raw, normalised = [], []
    for k in range(6):
        move = np.float32([[1, 0, -40 + shift[0] * k], [0, 1, -30 + shift[1] * k]])
        lit = cv2.warpAffine(texture, move, (WIDTH, HEIGHT), flags=cv2.INTER_CUBIC) * light
        image = np.clip(lit, 0, 255).astype(np.uint8)
        raw.append(image)
        normalised.append(normalise_illumination(image))

    def median_error(tracks: FeatureTracks) -> float:
        reference = tracks.references()
        moved = tracks.uv - tracks.uv[reference][tracks.track]
        age = (tracks.frame - tracks.frame[reference][tracks.track])[:, None]
        return float(np.median(np.linalg.norm(moved - age * shift, axis=1)))

    assert median_error(track_features(normalised)) < 0.6 * median_error(track_features(raw))


@pytest.mark.slow
def test_calibrate_from_tracks_follows_a_rendered_zoom():
    """24 rendered 128x160 frames of a rotating colon zooming by 17 %, the renderer's depth as
    the start, from 0.8x frame 0's focal, a 4-knot zoom: per frame within 3 % on average and
    r >= 0.9 with the truth (the issue's zoom target); one focal for every frame is off by
    more than twice as much."""
    from torchmetrics.functional import pearson_corrcoef

    sequence = render_clean(
        "colon", "rotating", seed=11, frames=24, size=(128, 160), intrinsics="zoom"
    )
    true = sequence.intrinsics[:, 0, 0].double()
    assert float(true.max() / true.min()) > 1.15  # it zooms
    fit = calibrate_from_tracks(
        sequence.images, sequence.depths, 0.8 * float(true[0]), zoom_knots=4
    )
    error = 100 * (fit.focal_per_frame / true - 1).abs()
    assert float(error.mean()) < 3.0 and float(error.max()) < 5.0, error
    assert float(pearson_corrcoef(fit.focal_per_frame, true)) >= 0.9
    # the same fit with one focal for every frame
    held = calibrate_from_tracks(sequence.images, sequence.depths, 0.8 * float(true[0]))
    held_error = 100 * (held.focal_per_frame / true - 1).abs()
    assert float(error.mean()) < 0.5 * float(held_error.mean())


@pytest.mark.slow
def test_calibrate_from_tracks_finds_a_rendered_off_centre_principal_point():
    """40 rendered 128x160 frames of a rotating colon whose principal point is 5 % of W and H
    off centre, the renderer's depth as the start, fitted from the image centre and 0.8x the
    focal (measured: the point -0.31 / -0.14 % of W / H off, the focal +0.58 %)."""
    sequence = render_clean(
        "colon", "rotating", seed=3, frames=40, size=(128, 160), intrinsics="offcentre"
    )
    K = sequence.intrinsics[0].double()
    assert abs(float(K[0, 2]) - 80) > 0.05 * 160  # off centre
    fit = calibrate_from_tracks(
        sequence.images, sequence.depths, 0.8 * float(K[0, 0]), fit_principal_point=True
    )
    assert abs(float(fit.K[0, 2] - K[0, 2])) < 0.01 * 160
    assert abs(float(fit.K[1, 2] - K[1, 2])) < 0.01 * 128
    assert fit.focal == pytest.approx(float(K[0, 0]), rel=0.02)


@pytest.mark.slow
def test_calibrate_from_tracks_finds_a_rendered_rotating_video_s_focal():
    """40 rendered 128x160 frames of the rotating colon, the renderer's depth as the start,
    from 0.75x the true focal (measured: +0.92 %, tolerance 2.0 %)."""
    sequence = render_clean("colon", "rotating", seed=12, frames=40, size=(128, 160))
    true = float(sequence.intrinsics[0, 0, 0])
    fit = calibrate_from_tracks(sequence.images, sequence.depths, 0.75 * true)
    assert fit.focal == pytest.approx(true, rel=0.02)
    assert fit.determined and fit.focal_tolerance < 5
    assert fit.num_frames == 40 and fit.focal_per_frame.shape == (40,)
    assert float(fit.K[0, 0]) == pytest.approx(fit.focal, rel=1e-6)
    assert float(fit.K[0, 2]) == 80 and float(fit.K[1, 2]) == 64


def test_calibrate_from_tracks_refuses_bad_input_with_what_is_wrong():
    frames = torch.rand(5, 3, 32, 40)
    depths = torch.ones(5, 32, 40)
    with pytest.raises(ValueError, match="frames must be"):
        calibrate_from_tracks(frames[:, 0], depths, 30.0)
    with pytest.raises(ValueError, match="depths must be"):
        calibrate_from_tracks(frames, depths[:, :16], 30.0)
    with pytest.raises(ValueError, match=r"frames \[0, 1, 2, 3, 4\] have no valid"):
        calibrate_from_tracks(frames, depths * 0, 30.0)
    with pytest.raises(ValueError, match="initial_focal"):
        calibrate_from_tracks(frames, depths, -1.0)
    with pytest.raises(ValueError, match="too little texture"):
        calibrate_from_tracks(torch.full((5, 3, 32, 40), 0.5), depths, 30.0)
