"""Scaramuzza's omnidirectional (fisheye) camera: projection, unprojection, undistortion maps.

The model (Scaramuzza et al., "A Toolbox for Easily Calibrating Omnidirectional Cameras", IROS
2006; the MATLAB OCamCalib toolbox): a sensor point ``(x', y')`` at radius
``rho = |(x', y')|`` from the distortion centre sees the ray ``(x', y', f(rho))`` with
``f(rho) = a0 + a2 rho^2 + a3 rho^3 + a4 rho^4``, and lands at the pixel
``[u; v] = [[c, d], [e, 1]] [x'; y'] + [cx; cy]``.

Pixel coordinates are continuous, as everywhere in endosfm3d (pixel centre of column j at
u = j + 0.5, see :mod:`endosfm3d.batch`). A MATLAB calibration puts the first pixel centre at
(1, 1), so its distortion centre converts as ``cx = cx_matlab - 0.5``, ``cy = cy_matlab - 0.5``.

These functions run on NumPy arrays: they build ``cv2.remap`` tables once per dataset, outside
any autograd graph.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class ScaramuzzaCamera:
    """Scaramuzza omnidirectional camera in continuous pixel coordinates.

    Attributes:
        width, height: image size the calibration belongs to.
        cx, cy: distortion centre (continuous pixel coordinates).
        coefficients: (a0, a2, a3, a4) of ``f(rho) = a0 + a2 rho^2 + a3 rho^3 + a4 rho^4``.
        stretch: (c, d, e) of the sensor matrix ``[[c, d], [e, 1]]``.
    """

    width: int
    height: int
    cx: float
    cy: float
    coefficients: tuple[float, float, float, float]
    stretch: tuple[float, float, float]

    def scaled(self, s: float) -> ScaramuzzaCamera:
        """The same camera for the image resized by ``s``: f(s rho) = s f(rho)."""
        a0, a2, a3, a4 = self.coefficients
        return replace(
            self,
            width=round(self.width * s),
            height=round(self.height * s),
            cx=self.cx * s,
            cy=self.cy * s,
            coefficients=(a0 * s, a2 / s, a3 / s**2, a4 / s**3),
        )

    def polynomial(self, rho: np.ndarray) -> np.ndarray:
        """``f(rho)``, elementwise over an array of sensor radii (any shape)."""
        a0, a2, a3, a4 = self.coefficients
        return a0 + rho**2 * (a2 + rho * (a3 + rho * a4))

    def polynomial_derivative(self, rho: np.ndarray) -> np.ndarray:
        """``f'(rho)``, elementwise over an array of sensor radii (any shape)."""
        _, a2, a3, a4 = self.coefficients
        return rho * (2 * a2 + rho * (3 * a3 + rho * 4 * a4))


def scaramuzza_unproject(pixels: np.ndarray, camera: ScaramuzzaCamera) -> np.ndarray:
    """Rays of pixels (not normalised).

    Args:
        pixels: (..., 2) continuous (u, v).
        camera: the calibration.

    Returns:
        (..., 3) rays ``(x', y', f(rho))``.
    """
    c, d, e = camera.stretch
    du, dv = pixels[..., 0] - camera.cx, pixels[..., 1] - camera.cy
    det = c - d * e
    x = (du - d * dv) / det
    y = (c * dv - e * du) / det
    return np.stack([x, y, camera.polynomial(np.hypot(x, y))], -1)


def scaramuzza_project(
    points: np.ndarray, camera: ScaramuzzaCamera, newton_steps: int = 3
) -> np.ndarray:
    """Pixels of camera-frame points.

    Solves ``rho = m f(rho)`` with ``m = |(X, Y)| / Z`` by inverting a dense table of
    ``rho / f(rho)`` over its monotonic range, then refining with Newton steps.

    Args:
        points: (..., 3) points or rays in the camera frame.
        camera: the calibration.
        newton_steps: refinement iterations after the table lookup.

    Returns:
        (..., 2) continuous (u, v); NaN for rays outside the calibrated field of view.
    """
    radius_limit = 2.0 * math.hypot(camera.width, camera.height)
    rho_table = np.linspace(0.0, radius_limit, 20001)
    f_table = camera.polynomial(rho_table)
    non_positive = np.flatnonzero(f_table <= 0)
    end = non_positive[0] if non_positive.size else rho_table.size
    rho_table, m_table = rho_table[:end], rho_table[:end] / f_table[:end]
    decreasing = np.flatnonzero(np.diff(m_table) <= 0)
    end = decreasing[0] + 1 if decreasing.size else m_table.size
    rho_table, m_table = rho_table[:end], m_table[:end]

    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    r = np.hypot(x, y)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.where(z > 0, r / z, np.nan)
    rho = np.interp(m, m_table, rho_table, right=np.nan)
    for _ in range(newton_steps):
        rho = rho - (rho - m * camera.polynomial(rho)) / (
            1.0 - m * camera.polynomial_derivative(rho)
        )
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(r > 0, rho / r, 0.0)
    xs, ys = x * scale, y * scale
    c, d, e = camera.stretch
    return np.stack([c * xs + d * ys + camera.cx, e * xs + ys + camera.cy], -1)


@functools.lru_cache(maxsize=4)
def undistortion_maps(
    camera: ScaramuzzaCamera, focal: float, cx: float, cy: float, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps from a pinhole view to the fisheye image (computed once, cached).

    Args:
        camera: fisheye calibration of the source frames.
        focal: focal length of the output pinhole view, in pixels.
        cx: its principal point, horizontal (continuous pixel coordinates).
        cy: its principal point, vertical (continuous pixel coordinates).
        height: output height.
        width: output width.

    Returns:
        (map_x, map_y), each (height, width) float32 in OpenCV's pixel-index coordinates
        (continuous minus 0.5); -1 where the ray leaves the calibrated field of view.
    """
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    rays = np.stack([(u - cx) / focal, (v - cy) / focal, np.ones_like(u)], -1)
    source = scaramuzza_project(rays, camera) - 0.5
    source[~np.isfinite(source)] = -1.0
    map_x, map_y = (np.ascontiguousarray(source[..., i], dtype=np.float32) for i in range(2))
    map_x.flags.writeable = map_y.flags.writeable = False
    return map_x, map_y
