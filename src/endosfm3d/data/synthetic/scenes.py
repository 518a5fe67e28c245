"""Procedural scenes: a colon-like lumen and an abdominal-cavity-like surface.

A scene is an implicit surface ``field(p) = 0`` in world coordinates (mm), with the field
positive in the free space where the camera moves and Lipschitz with constant
``lipschitz`` (so sphere tracing with steps ``field / lipschitz`` never crosses the
surface), a texture attached to the surface, and a smooth random camera path.

Camera frames follow OpenCV: x right, y down, z forward; poses are camera-to-world.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import Tensor

from endosfm3d.data.synthetic.texture import TissueTexture
from endosfm3d.geometry.pose import compose

CAMERA_MOTIONS = ("default", "rotating", "forward")


def _uniform(generator: torch.Generator, low: float, high: float) -> float:
    return low + (high - low) * torch.rand((), generator=generator, dtype=torch.float64).item()


class SumOfSines:
    """A smooth random signal ``sum_i a_i sin(w_i x + phi_i)`` with ``sum_i |a_i| = amplitude``.

    Args:
        generator: source of the random weights, periods (log-uniform) and phases.
        amplitude: bound on ``|signal|``.
        min_period, max_period: range of the periods, in units of x.
        terms: number of sines.
    """

    def __init__(
        self,
        generator: torch.Generator,
        amplitude: float,
        min_period: float,
        max_period: float,
        terms: int = 3,
    ):
        weights = [_uniform(generator, 0.5, 1.5) for _ in range(terms)]
        self.amplitudes = [amplitude * w / sum(weights) for w in weights]
        self.omegas = [
            2.0 * math.pi / (min_period * (max_period / min_period) ** _uniform(generator, 0, 1))
            for _ in range(terms)
        ]
        self.phases = [_uniform(generator, 0.0, 2.0 * math.pi) for _ in range(terms)]

    def __call__(self, x: Tensor) -> Tensor:
        out = torch.zeros_like(x)
        for a, w, phi in zip(self.amplitudes, self.omegas, self.phases):
            out.add_((x * w).add_(phi).sin_(), alpha=a)
        return out

    def derivative(self, x: Tensor) -> Tensor:
        terms = zip(self.amplitudes, self.omegas, self.phases)
        return sum((a * w) * torch.cos(w * x + phi) for a, w, phi in terms)

    @property
    def slope_bound(self) -> float:
        """Upper bound on ``|d signal / dx|``."""
        return sum(abs(a) * w for a, w in zip(self.amplitudes, self.omegas))

    def scale(self, factor: float) -> None:
        self.amplitudes = [a * factor for a in self.amplitudes]


def _rotations(axis: int, angles: Tensor) -> Tensor:
    """(N, 3, 3) rotations by ``angles`` (N,) radians about a coordinate axis."""
    axis_angle = torch.zeros(angles.shape[0], 3, dtype=angles.dtype)
    axis_angle[:, axis] = angles
    return axis_angle_to_rotation_matrix(axis_angle)


def _look_rotation(forward: Tensor, down_hint: Tensor) -> Tensor:
    """Camera-to-world rotations (N, 3, 3) whose z axis is ``forward`` (N, 3).

    The image y axis points as close to ``down_hint`` (3,) as the forward axis allows.
    """
    z = forward / forward.norm(dim=-1, keepdim=True)
    x = torch.linalg.cross(down_hint.expand_as(z), z)
    x = x / x.norm(dim=-1, keepdim=True)
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], -1)


class Scene(ABC):
    """An implicit surface with a texture and a camera path.

    Points are passed as three coordinate tensors (N,) each (contiguous, which keeps the
    elementwise arithmetic fast).

    Attributes:
        lipschitz: bound on ``|grad field|`` in the free space.
        reference_distance: typical camera-to-tissue distance in mm (sets the exposure).
    """

    lipschitz: float
    reference_distance: float

    @abstractmethod
    def field(self, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
        """Implicit function (N,) at world points: > 0 in free space, 0 on the surface."""

    @abstractmethod
    def albedo(self, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
        """RGB albedo (N, 3) of surface points."""

    @abstractmethod
    def camera_path(
        self, num_frames: int, generator: torch.Generator, motion: str = "default"
    ) -> Tensor:
        """Smooth camera-to-world poses (num_frames, 4, 4), float64, mm.

        Args:
            num_frames: frames of the path.
            generator: source of its random shape.
            motion: one of :data:`CAMERA_MOTIONS`: "default" (the scene's usual path, a few
                degrees of rotation per frame), "rotating" (the same translation with 3-5
                degrees of pitch and yaw per frame, where the focal length is well determined)
                or "forward" (the same translation at a fixed orientation: no rotation, where
                the focal length is not determined at all).
        """


class ColonScene(Scene):
    """A lumen around a smoothly bending centreline, with varying radius and haustral folds.

    The centreline is ``c(z) = (cx(z), cy(z), z)``; the cross-section at height z is the
    curve ``rho = r(z, theta)`` in the plane of constant z, where rho and theta are polar
    coordinates around ``c(z)``. The field is ``r(z, theta) - rho`` (positive inside the
    lumen). Texture coordinates are (theta * mean radius, z), periodic in theta. The mean
    radius is 12-20 mm. The camera advances 1.5-3 mm per frame up to a quarter radius off the
    centreline, looking along its tangent turned by smooth yaw and pitch (up to 24 degrees)
    and roll (up to 40 degrees), a few degrees per frame.
    """

    def __init__(self, generator: torch.Generator):
        g = generator
        self.radius = _uniform(g, 12.0, 20.0)
        self.centre_x = SumOfSines(g, _uniform(g, 12.0, 24.0), 180.0, 360.0, terms=2)
        self.centre_y = SumOfSines(g, _uniform(g, 12.0, 24.0), 180.0, 360.0, terms=2)
        for centre in (self.centre_x, self.centre_y):
            # a steeper centreline would flatten the horizontal cross-sections too much
            centre.scale(min(1.0, 0.55 / centre.slope_bound))
        self.radius_profile = SumOfSines(g, _uniform(g, 0.08, 0.16), 50.0, 150.0, terms=2)
        self.lobe2 = _uniform(g, 0.0, 0.04), _uniform(g, 0, 2 * math.pi)
        self.lobe3 = _uniform(g, 0.04, 0.09), _uniform(g, 0, 2 * math.pi)
        self.fold_spacing = _uniform(g, 18.0, 30.0)
        self.fold_depth = _uniform(g, 0.12, 0.24)
        self.fold_phase = _uniform(g, 0.0, 2 * math.pi)
        self.fold_wobble = _uniform(g, 1.0, 3.5)
        self.texture = TissueTexture(g, "colon", period_u=2.0 * math.pi * self.radius)
        self.reference_distance = 1.8 * self.radius
        self.lipschitz = self._estimate_lipschitz(g)

    def _polar(self, x: Tensor, y: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """rho, cos(theta), sin(theta) around the centreline at height z."""
        dx = self.centre_x(z).neg_().add_(x)
        dy = self.centre_y(z).neg_().add_(y)
        rho = torch.hypot(dx, dy)
        inv_rho = rho.clamp(min=1e-9).reciprocal_()
        return rho, dx.mul_(inv_rho), dy.mul_(inv_rho)

    def wall_radius(self, z: Tensor, cos_theta: Tensor, sin_theta: Tensor) -> Tensor:
        """Radius of the wall (N,) in mm at heights z and angles given by cos / sin (N,).

        Harmonics of theta are expanded in cos and sin so that no atan2 is needed, and the
        arithmetic runs in place on temporaries: on full frames, allocating a fresh buffer
        per operation costs more than the operation itself.
        """
        c, s = cos_theta, sin_theta
        (a2, p2), (a3, p3) = self.lobe2, self.lobe3
        c2, s2 = c * c, s * s
        cos2, sin2 = c2 - s2, (c * s).mul_(2.0)
        cos3, sin3 = c2.mul_(4.0).sub_(3.0).mul_(c), s2.mul_(-4.0).add_(3.0).mul_(s)
        lobe3 = cos3.mul_(math.cos(p3)).sub_(sin3.mul_(math.sin(p3)))
        shape = cos2.mul_(a2 * math.cos(p2)).sub_(sin2.mul_(a2 * math.sin(p2)))
        shape.add_(lobe3, alpha=a3).add_(1.0)
        wobble = s * (self.fold_wobble * math.cos(self.fold_phase))
        wobble.add_(c, alpha=self.fold_wobble * math.sin(self.fold_phase))
        half = wobble.add_(z).mul_(2.0 * math.pi / self.fold_spacing).cos_().mul_(0.5).add_(0.5)
        ridge = (half * half).mul_(half).square_()
        # folds are ridges across the lumen, deepest between the three taeniae-like lobes
        fold = lobe3.mul_(-0.35 * self.fold_depth).add_(0.65 * self.fold_depth).mul_(ridge)
        radius = self.radius_profile(z).add_(1.0).mul_(self.radius)
        return radius.mul_(shape).mul_(fold.neg_().add_(1.0))

    def field(self, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
        rho, c, s = self._polar(x, y, z)
        return self.wall_radius(z, c, s).sub_(rho)

    def albedo(self, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
        theta = torch.atan2(y - self.centre_y(z), x - self.centre_x(z))
        return self.texture(theta * self.radius, z)

    def _estimate_lipschitz(self, generator: torch.Generator, samples: int = 20000) -> float:
        """Bound |grad field| from samples around the wall, with a safety margin.

        Near the centreline the angular derivative of the field blows up, but there a step
        is safe as long as ``lipschitz >= r_max / r_min``, which the second term ensures.
        """
        g = generator
        z = (_uniform(g, -100.0, 0.0) + 1200.0 * torch.rand(samples, generator=g)).double()
        theta = 2.0 * math.pi * torch.rand(samples, generator=g, dtype=torch.float64)
        radius = self.wall_radius(z, torch.cos(theta), torch.sin(theta))
        rho = radius * (0.3 + 1.0 * torch.rand(samples, generator=g, dtype=torch.float64))
        point = [
            self.centre_x(z) + rho * torch.cos(theta),
            self.centre_y(z) + rho * torch.sin(theta),
            z,
        ]
        step = 1e-4
        grad2 = torch.zeros_like(z)
        for axis in range(3):
            plus = [p + step if i == axis else p for i, p in enumerate(point)]
            minus = [p - step if i == axis else p for i, p in enumerate(point)]
            grad2 = grad2 + ((self.field(*plus) - self.field(*minus)) / (2 * step)).square()
        return max(1.15 * grad2.sqrt().max().item(), (radius.max() / radius.min()).item())

    def camera_path(
        self, num_frames: int, generator: torch.Generator, motion: str = "default"
    ) -> Tensor:
        g = generator
        frames = torch.arange(num_frames, dtype=torch.float64)
        speed = _uniform(g, 1.5, 3.0)
        speed_profile = SumOfSines(g, 0.3, 15.0, 50.0)
        z = torch.cumsum(speed * (1.0 + speed_profile(frames)), 0) + _uniform(g, 0.0, 200.0)
        offset_x = SumOfSines(g, 0.25 * self.radius, 30.0, 90.0)
        offset_y = SumOfSines(g, 0.25 * self.radius, 30.0, 90.0)
        centre = torch.stack(
            [self.centre_x(z) + offset_x(frames), self.centre_y(z) + offset_y(frames), z], -1
        )
        tangent = torch.stack(
            [self.centre_x.derivative(z), self.centre_y.derivative(z), torch.ones_like(z)], -1
        )
        base = _look_rotation(tangent, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
        yaw = SumOfSines(g, math.radians(_uniform(g, 12.0, 24.0)), 20.0, 60.0)
        pitch = SumOfSines(g, math.radians(_uniform(g, 12.0, 24.0)), 20.0, 60.0)
        roll = SumOfSines(g, math.radians(_uniform(g, 15.0, 40.0)), 40.0, 120.0)
        if motion == "forward":
            # on the centreline, looking along its first tangent: translation only
            centre = torch.stack([self.centre_x(z), self.centre_y(z), z], -1)
            return compose(base[:1].expand(num_frames, 3, 3), centre)
        if motion == "rotating":
            # drawn after every default draw, so the default path stays bit for bit the same
            yaw = SumOfSines(g, math.radians(_uniform(g, 22.0, 30.0)), 14.0, 30.0)
            pitch = SumOfSines(g, math.radians(_uniform(g, 22.0, 30.0)), 14.0, 30.0)
        R = (
            base
            @ _rotations(1, yaw(frames))
            @ _rotations(0, pitch(frames))
            @ _rotations(2, roll(frames))
        )
        return compose(R, centre)


class AbdomenScene(Scene):
    """A smooth bumpy tissue surface ``z = h(x, y)`` seen from above.

    ``h`` is a sum of plane waves in random directions (14-22 mm of total amplitude); the
    field is ``z - h(x, y)``, whose gradient norm is at most ``sqrt(1 + (sum_i a_i |k_i|)^2)``.
    The camera flies 38-52 mm (+-6 mm) above the mean level, looking down with a few degrees
    of tilt. Texture coordinates are (x, y).
    """

    def __init__(self, generator: torch.Generator, waves: int = 8):
        g = generator
        wavelengths = [_uniform(g, 20.0, 120.0) for _ in range(waves)]
        heights = [math.sqrt(lam) * _uniform(g, 0.5, 1.5) for lam in wavelengths]
        total = _uniform(g, 14.0, 22.0)
        self.waves = []
        for lam, height in zip(wavelengths, heights):
            direction = _uniform(g, 0.0, 2.0 * math.pi)
            k = 2.0 * math.pi / lam
            self.waves.append(
                (
                    total * height / sum(heights),
                    k * math.cos(direction),
                    k * math.sin(direction),
                    _uniform(g, 0.0, 2.0 * math.pi),
                )
            )
        slope = sum(abs(a) * math.hypot(kx, ky) for a, kx, ky, _ in self.waves)
        if slope > 0.9:
            self.waves = [(a * 0.9 / slope, kx, ky, p) for a, kx, ky, p in self.waves]
            slope = 0.9
        self.lipschitz = math.sqrt(1.0 + slope * slope)
        self.camera_height = _uniform(g, 38.0, 52.0)
        self.reference_distance = self.camera_height
        self.texture = TissueTexture(g, "abdomen")

    def surface_height(self, x: Tensor, y: Tensor) -> Tensor:
        """h(x, y) in mm (N,)."""
        out = torch.zeros_like(x)
        for a, kx, ky, phase in self.waves:
            out.add_((x * kx).add_(y, alpha=ky).add_(phase).sin_(), alpha=a)
        return out

    def field(self, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
        return self.surface_height(x, y).neg_().add_(z)

    def albedo(self, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
        return self.texture(x, y)

    def camera_path(
        self, num_frames: int, generator: torch.Generator, motion: str = "default"
    ) -> Tensor:
        g = generator
        frames = torch.arange(num_frames, dtype=torch.float64)
        speed = _uniform(g, 1.5, 3.0)
        turning = SumOfSines(g, math.radians(60.0), 40.0, 150.0)
        heading = _uniform(g, 0.0, 2.0 * math.pi) + turning(frames)
        step = torch.stack([speed * torch.cos(heading), speed * torch.sin(heading)], -1)
        start = 1000.0 * (torch.rand(2, generator=g, dtype=torch.float64) - 0.5)
        height = self.camera_height + SumOfSines(g, 6.0, 40.0, 120.0)(frames)
        centre = torch.cat([torch.cumsum(step, 0) + start, height[:, None]], -1)
        # image x along world x, image y along -y, optical axis straight down
        looking_down = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
        yaw = SumOfSines(g, math.radians(_uniform(g, 8.0, 14.0)), 15.0, 50.0)
        pitch = SumOfSines(g, math.radians(_uniform(g, 8.0, 14.0)), 15.0, 50.0)
        roll = SumOfSines(g, math.radians(30.0), 40.0, 120.0)
        heading_angle = _uniform(g, 0.0, 2.0 * math.pi)
        if motion == "forward":
            # straight down onto the tissue from the path's first height, no rotation
            descent = torch.linspace(
                0.0, 0.45 * self.camera_height, num_frames, dtype=torch.float64
            )
            centre = centre[:1].repeat(num_frames, 1)
            centre[:, 2] -= descent
            R = looking_down @ _rotations(2, torch.full((1,), heading_angle, dtype=torch.float64))
            return compose(R.expand(num_frames, 3, 3), centre)
        if motion == "rotating":
            yaw = SumOfSines(g, math.radians(_uniform(g, 18.0, 24.0)), 14.0, 30.0)
            pitch = SumOfSines(g, math.radians(_uniform(g, 18.0, 24.0)), 14.0, 30.0)
        R = (
            looking_down
            @ _rotations(2, heading_angle + roll(frames))
            @ _rotations(1, yaw(frames))
            @ _rotations(0, pitch(frames))
        )
        return compose(R, centre)


SCENES = {"colon": ColonScene, "abdomen": AbdomenScene}


def make_scene(name: str, generator: torch.Generator) -> Scene:
    """Build the scene called ``name`` ("colon" or "abdomen") from ``generator``."""
    if name not in SCENES:
        raise ValueError(f"unknown synthetic scene {name!r}; expected one of {sorted(SCENES)}")
    return SCENES[name](generator)
