"""Scaramuzza omnidirectional camera: the forward model by hand, round trips, undistortion maps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from endosfm3d.data.c3vd import C3VD_CAMERA
from endosfm3d.geometry import scaramuzza_project, scaramuzza_unproject, undistortion_maps

SCALE = 0.1  # a uniform resize of the C3VD frames


def _forward(camera, sensor_xy):
    """Scaramuzza forward model by hand: sensor point -> (ray, pixel)."""
    x, y = sensor_xy
    a0, a2, a3, a4 = camera.coefficients
    rho = np.hypot(x, y)
    ray = np.array([x, y, a0 + a2 * rho**2 + a3 * rho**3 + a4 * rho**4])
    c, d, e = camera.stretch
    return ray, np.array([c * x + d * y + camera.cx, e * x + y + camera.cy])


def test_projection_inverts_unprojection_and_matches_the_forward_model():
    pixels = np.random.default_rng(0).uniform([100, 80], [1250, 1000], (500, 2))
    back = scaramuzza_project(scaramuzza_unproject(pixels, C3VD_CAMERA), C3VD_CAMERA)
    np.testing.assert_allclose(back, pixels, atol=1e-6)
    ray, pixel = _forward(C3VD_CAMERA, (300.0, -200.0))
    np.testing.assert_allclose(scaramuzza_project(ray, C3VD_CAMERA), pixel, atol=1e-6)
    np.testing.assert_allclose(
        scaramuzza_project(np.array([0.0, 0, 1]), C3VD_CAMERA), [679.0448, 543.4759]
    )
    # The distortion is strong: a ray at ~41 degrees lands 500 px off-centre, where a pinhole
    # with f = a0 would put it at 675 px.
    ray, _ = _forward(C3VD_CAMERA, (500.0, 0.0))
    assert np.degrees(np.arctan2(500.0, ray[2])) == pytest.approx(41.3, abs=0.1)


def test_scaled_calibration_describes_the_resized_image():
    small = C3VD_CAMERA.scaled(SCALE)
    pixels = np.random.default_rng(1).uniform([100, 80], [1250, 1000], (50, 2))
    rays_full = scaramuzza_unproject(pixels, C3VD_CAMERA)
    rays_small = scaramuzza_unproject(pixels * SCALE, small)
    np.testing.assert_allclose(
        rays_small / rays_small[:, 2:], rays_full / rays_full[:, 2:], atol=1e-9
    )


def test_undistortion_maps_centre_to_distortion_centre_and_a_ray_to_its_pinhole_projection():
    focal, height, width = 769.2436, 1079, 1349  # odd: the centre is a pixel centre
    map_x, map_y = undistortion_maps(C3VD_CAMERA, focal, width / 2, height / 2, height, width)
    centre = (height // 2, width // 2)
    np.testing.assert_allclose(
        [map_x[centre] + 0.5, map_y[centre] + 0.5], [679.0448, 543.4759], atol=1e-3
    )
    ray, raw_pixel = _forward(C3VD_CAMERA, (300.0, -200.0))
    u, v = focal * ray[0] / ray[2] + width / 2, focal * ray[1] / ray[2] + height / 2
    at = np.array([[v - 0.5], [u - 0.5]])
    mapped = [map_coordinates(m.astype(np.float64), at, order=1)[0] + 0.5 for m in (map_x, map_y)]
    np.testing.assert_allclose(mapped, raw_pixel, atol=0.02)
