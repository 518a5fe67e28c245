"""Ray casting, shading and whole-sequence rendering of the procedural scenes.

Rays leave the camera centre through the continuous pixel centres (u, v) = (j + 0.5, i + 0.5),
exactly the rays :func:`endosfm3d.geometry.backproject` produces, and are sphere-traced
against the scene's implicit surface. Depth is z in the camera frame in mm; pixels whose ray
travels past ``MAX_DEPTH`` have depth 0 (invalid) and colour black.

Shading models an endoscope: a point light at the camera centre, irradiance falling as
``cos / d^2`` (optionally with radial vignetting), mapped by a fixed per-sequence exposure,
``1 - exp(-x)`` compression and gamma 2.2 to a shading factor in [0, 1] that multiplies the
albedo (the camera response acts on brightness, which keeps the tissue colour saturated);
an optional Blinn-Phong specular lobe (light and eye coincide, so the half vector is the
light direction) is added on top and clipped at 1.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from endosfm3d.data.synthetic.scenes import CAMERA_MOTIONS, SCENES, Scene, SumOfSines, make_scene
from endosfm3d.geometry.camera import (
    backproject,
    intrinsics_from_normalized,
    make_intrinsics,
    scale_intrinsics,
)

MAX_DEPTH = 150.0
TRACE_TOLERANCE = 1e-3
MAX_TRACE_STEPS = 24
MARCH_STEP = 0.5
ACCELERATION_REACH = 1.0
CONE_BLOCK = 4
CONE_STOP = 0.25
# frames are rendered in batches of about this many rays
RAYS_PER_BATCH = 2**18
SPECULAR_STRENGTH = 0.35
SHININESS = 30.0
VIGNETTING_STRENGTH = 0.35
EXPOSURE = 1.6
GAMMA = 2.2
# normalised (fx, fy, cx, cy): the SCARED average camera (the normalised K that AF-SfMLearner
# and its successors use for all of SCARED: fx = 0.82 W, fy = 1.02 H, centred). At SCARED's
# 5:4 frames its pixels are nearly square, not exactly: fy / fx = 1.02 H / (0.82 W) = 0.9951
# (131.2 and 130.56 px at 128x160), which a square-pixel fit cannot reproduce (README, "The
# aspect")
BASE_INTRINSICS = (0.82, 1.02, 0.5, 0.5)
INTRINSICS_MODES = ("fixed", "offcentre", "zoom")


@dataclass
class RenderedFrames:
    """Buffers of F frames.

    Attributes:
        image: (F, 3, H, W) RGB in [0, 1].
        depth: (F, 1, H, W) z-depth in mm, 0 where no surface was hit.
        albedo: (F, 3, H, W) surface albedo (0 where no hit).
        normal: (F, 3, H, W) unit world-space surface normals facing the free space.
    """

    image: Tensor
    depth: Tensor
    albedo: Tensor
    normal: Tensor


def camera_rays(K: Tensor, height: int, width: int) -> Tensor:
    """Camera-frame rays (F, 3, H * W) with z = 1 through every pixel centre, for K (F, 3, 3)."""
    ones = torch.ones(K.shape[0], 1, height, width, dtype=K.dtype)
    return backproject(ones, torch.linalg.inv(K)).flatten(2)


Field = Callable[[Tensor, Tensor, Tensor], Tensor]


def _along(origins: Tensor, directions: Tensor, t: Tensor) -> list[Tensor]:
    """Coordinates x, y, z (N,) of ``origins + t * directions`` for (3, N), (3, N), (N,)."""
    return [torch.addcmul(origins[i], t, directions[i]) for i in range(3)]


def cone_start(
    field: Field,
    origins: Tensor,
    directions: Tensor,
    lipschitz: float,
    block: int = CONE_BLOCK,
    max_depth: float = MAX_DEPTH,
    max_steps: int = 24,
) -> Tensor:
    """A depth before which every ray is in free space, from one cone per pixel block.

    The rays of a ``block`` x ``block`` tile stay within ``t * spread`` of the tile's mean
    ray at depth t (the rays have unit z in the camera frame), so a ball of radius
    ``field / lipschitz`` around the mean ray at t_k clears them all up to
    ``t_{k+1} = (radius + t_k |d|) / (spread + |d|)``. Marching these few cones first lets
    the per-pixel tracing start next to the surface.

    Args:
        field: implicit function of x, y, z, positive at the camera centres.
        origins: (F, 3) camera centres.
        directions: (F, 3, H, W) ray directions with unit camera-frame z.
        lipschitz: bound on the gradient norm of ``field``.

    Returns:
        (F, H * W) safe starting t per ray.
    """
    frames, _, height, width = directions.shape
    centre = F.avg_pool2d(directions, block, ceil_mode=True)
    tiled = centre.repeat_interleave(block, 2).repeat_interleave(block, 3)[..., :height, :width]
    offset = (directions - tiled).square().sum(1, keepdim=True).sqrt()
    spread = F.max_pool2d(offset, block, ceil_mode=True).reshape(-1)
    tiles_shape = centre.shape[-2:]
    cone_origins = (
        origins[:, :, None].expand(-1, -1, tiles_shape.numel()).transpose(0, 1).reshape(3, -1)
    )
    centre = centre.transpose(0, 1).reshape(3, -1)
    length = centre.square().sum(0).sqrt()
    t = torch.zeros_like(length)
    for _ in range(max_steps):
        radius = field(*_along(cone_origins, centre, t)) / lipschitz
        t_next = torch.minimum((radius + t * length) / (spread + length), t.new_tensor(max_depth))
        progress = t_next - t
        t = torch.maximum(t, t_next)
        if bool((progress * length < CONE_STOP).all()):
            break
    tiles = t.reshape(frames, *tiles_shape).repeat_interleave(block, 1).repeat_interleave(block, 2)
    return tiles[:, :height, :width].reshape(frames, -1)


def sphere_trace(
    field: Field,
    origins: Tensor,
    directions: Tensor,
    lipschitz: float,
    max_depth: float = MAX_DEPTH,
    tolerance: float = TRACE_TOLERANCE,
    max_steps: int = MAX_TRACE_STEPS,
    t_start: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """First intersection of rays ``origin + t * direction`` with ``field = 0``.

    A step of ``field / (lipschitz * |direction|)`` never passes the surface but crawls on
    rays that graze the wall, so each step may go up to ``ACCELERATION_REACH`` mm further
    (less than the thinnest wall feature): towards the secant estimate of the root while the
    field decreases, the full reach otherwise. Rays still unresolved after ``max_steps``
    (the few grazing ones) are searched in fixed steps of ``MARCH_STEP`` mm in one batch.
    A ray that lands behind the wall is finished by regula falsi on its bracket.

    Args:
        field: implicit function of x, y, z (N,) each, positive at the origins.
        origins: (3, N) ray origins.
        directions: (3, N) ray directions (not necessarily unit).
        lipschitz: bound on the gradient norm of ``field``.
        max_depth: rays whose t exceeds this miss.
        tolerance: |field| at which a ray counts as converged.
        max_steps: sphere-tracing steps before the fixed-step search takes over.
        t_start: (N,) where to start each ray (known free space before it), or zeros.

    Returns:
        t (N,) at the hit (0 for misses) and a hit mask (N,).
    """
    n = directions.shape[1]
    t_hit = directions.new_zeros(n)
    hit = torch.zeros(n, dtype=torch.bool)
    brackets = []
    # state of the rays being traced; finished rays are frozen and dropped in batches,
    # because gathering every buffer at every step costs more than tracing a few idle rays
    index = torch.arange(n)
    o, d = origins, directions
    length = d.square().sum(0).sqrt()
    safe_scale = 1.0 / (lipschitz * length)
    reach = ACCELERATION_REACH / length
    t = d.new_zeros(n) if t_start is None else t_start.clone()
    t_prev = t.clone()
    value_prev = torch.full_like(t, float("inf"))
    value_now = torch.zeros_like(t)
    running = torch.ones(n, dtype=torch.bool)
    converged = torch.zeros_like(running)
    behind = torch.zeros_like(running)
    for step_count in range(max_steps):
        value = field(*_along(o, d, t))
        converged |= running & (value.abs() < tolerance)
        behind |= running & (value <= -tolerance)
        moving = running & ~converged & ~behind
        safe = value * safe_scale
        approach = (value_prev - value) / (t - t_prev)
        secant = torch.where(approach > 0, value / approach, torch.full_like(value, float("inf")))
        step = torch.maximum(safe, torch.minimum(secant, safe + reach))
        value_now = torch.where(running, value, value_now)
        t_prev = torch.where(moving, t, t_prev)
        value_prev = torch.where(moving, value, value_prev)
        t = torch.where(moving, t + step, t)
        running = moving & (t <= max_depth)
        alive = int(running.sum())
        if alive > 0.75 * running.numel() and step_count + 1 < max_steps:
            continue
        done = converged.nonzero().squeeze(1)
        t_hit[index[done]] = t[done]
        hit[index[done]] = True
        crossed = behind.nonzero().squeeze(1)
        brackets.append(tuple(x[crossed] for x in (index, t_prev, t, value_prev, value_now)))
        keep = running.nonzero().squeeze(1)
        index, t, t_prev, value_prev = (x[keep] for x in (index, t, t_prev, value_prev))
        o, d = o[:, keep], d[:, keep]
        if alive == 0:
            break
        value_now, safe_scale, reach = (x[keep] for x in (value_now, safe_scale, reach))
        running = torch.ones_like(index, dtype=torch.bool)
        converged = torch.zeros_like(running)
        behind = torch.zeros_like(running)
    if index.numel():
        # from the last evaluated point, where the field is known to be positive
        found, low, high, value_low, value_high = _march(
            field, o, d, t_prev, value_prev, max_depth, tolerance
        )
        close = found & (value_high.abs() < tolerance)
        t_hit[index[close]] = high[close]
        hit[index[close]] = True
        cross = found & ~close
        brackets.append(
            (index[cross], low[cross], high[cross], value_low[cross], value_high[cross])
        )
    index, low, high, value_low, value_high = (torch.cat(b) for b in zip(*brackets))
    if index.numel():
        t_hit[index] = _regula_falsi(
            field,
            origins[:, index],
            directions[:, index],
            low,
            high,
            value_low,
            value_high,
            tolerance,
        )
        hit[index] = True
    hit &= t_hit <= max_depth
    return torch.where(hit, t_hit, torch.zeros_like(t_hit)), hit


def _march(
    field: Field,
    origins: Tensor,
    directions: Tensor,
    t: Tensor,
    value: Tensor,
    max_depth: float,
    tolerance: float,
    max_samples: int = 2**20,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """First sign change of ``field`` on rays sampled every ``MARCH_STEP`` mm from t (N,).

    Args:
        value: (N,) field at t (positive).

    Returns:
        found (N,) bool, and the bracket low, high, value_low, value_high (N,) of the first
        sample with field < tolerance.
    """
    length = directions.square().sum(0).sqrt()
    dt = MARCH_STEP / length
    steps = max(1, int(((max_depth - t) / dt).max().ceil()))
    offsets = torch.arange(1, steps + 1, dtype=t.dtype)
    chunk = max(1, max_samples // steps)
    results = []
    for start in range(0, t.numel(), chunk):
        part = slice(start, start + chunk)
        samples = t[part, None] + offsets * dt[part, None]
        points = [origins[i, part, None] + samples * directions[i, part, None] for i in range(3)]
        values = field(*(p.reshape(-1) for p in points)).reshape(samples.shape)
        below = (values < tolerance) & (samples <= max_depth)
        first = below.to(torch.uint8).argmax(1, keepdim=True)
        previous = (first - 1).clamp(min=0)
        at_start = first[:, 0] == 0
        results.append(
            (
                below.any(1),
                torch.where(at_start, t[part], samples.gather(1, previous)[:, 0]),
                samples.gather(1, first)[:, 0],
                torch.where(at_start, value[part], values.gather(1, previous)[:, 0]),
                values.gather(1, first)[:, 0],
            )
        )
    return tuple(torch.cat(r) for r in zip(*results))


def _regula_falsi(
    field: Field,
    origins: Tensor,
    directions: Tensor,
    low: Tensor,
    high: Tensor,
    value_low: Tensor,
    value_high: Tensor,
    tolerance: float,
    max_iterations: int = 30,
) -> Tensor:
    """Roots t (N,) of ``field`` on rays with brackets [low, high], value_low > 0 > value_high.

    Illinois variant: the value at an end that stays put twice in a row is halved, which
    keeps convergence superlinear; rays leave once |field| < tolerance or the bracket
    cannot shrink.
    """
    root = high.clone()
    active = torch.arange(low.shape[0])
    side = torch.zeros_like(low)
    for _ in range(max_iterations):
        middle = high - value_high * (high - low) / (value_high - value_low)
        value = field(*_along(origins[:, active], directions[:, active], middle))
        root[active] = middle
        inside = value < 0
        value_low = torch.where(inside & (side < 0), 0.5 * value_low, value_low)
        value_high = torch.where(~inside & (side > 0), 0.5 * value_high, value_high)
        high, value_high = torch.where(inside, middle, high), torch.where(inside, value, value_high)
        low, value_low = torch.where(inside, low, middle), torch.where(inside, value_low, value)
        side = torch.where(inside, -1.0, 1.0)
        # a bracket at the float resolution of t cannot shrink further
        keep = (value.abs() >= tolerance) & (high - low > 1e-6 * high)
        if not keep.any():
            break
        active, low, high, value_low, value_high, side = (
            x[keep] for x in (active, low, high, value_low, value_high, side)
        )
    return root


def surface_normals(field: Field, x: Tensor, y: Tensor, z: Tensor, step: float = 1e-2) -> Tensor:
    """Unit normals (3, N) of ``field`` at points x, y, z (N,) by tetrahedral differences."""
    grad = x.new_zeros(3, x.shape[0])
    for signs in ((1, -1, -1), (-1, -1, 1), (-1, 1, -1), (1, 1, 1)):
        value = field(*(c + sign * step for c, sign in zip((x, y, z), signs)))
        for axis, sign in enumerate(signs):
            grad[axis].add_(value, alpha=sign)
    return grad / grad.square().sum(0, keepdim=True).sqrt().clamp(min=1e-12)


def render_frames(
    scene: Scene,
    c2w: Tensor,
    K: Tensor,
    height: int,
    width: int,
    specular: bool = True,
    vignetting: bool = True,
) -> RenderedFrames:
    """Ray-cast and shade F frames in one batch (which amortises the per-step overhead).

    Args:
        scene: the scene.
        c2w: (F, 4, 4) camera-to-world poses (mm).
        K: (F, 3, 3) intrinsics in pixels of a ``height`` x ``width`` image.
        specular: add the specular lobe (off for exact brightness-constancy tests).
        vignetting: darken the image radially around the principal point.
    """
    frames, pixels = c2w.shape[0], height * width
    rays = camera_rays(K, height, width)
    directions = c2w[:, :3, :3] @ rays
    origins = c2w[:, :3, 3:].expand(-1, -1, pixels)
    t_start = cone_start(
        scene.field, c2w[:, :3, 3], directions.reshape(frames, 3, height, width), scene.lipschitz
    )
    origins, directions = (x.transpose(0, 1).reshape(3, -1) for x in (origins, directions))
    depth, hit = sphere_trace(
        scene.field, origins, directions, scene.lipschitz, t_start=t_start.reshape(-1)
    )
    hits = hit.nonzero().squeeze(-1)
    hit_directions = directions[:, hits]
    points = _along(origins[:, hits], hit_directions, depth[hits])
    normals = surface_normals(scene.field, *points)
    albedo = scene.albedo(*points).T

    ray_length = hit_directions.square().sum(0).sqrt()
    distance = depth[hits] * ray_length
    cosine = (-(normals * hit_directions).sum(0) / ray_length).clamp(min=0.0)
    falloff = (scene.reference_distance / distance).square()
    if vignetting:
        # squared distance from the principal point, relative to the squared half-diagonal
        offset = (rays[:, 0] * K[:, 0, 0, None]).square() + (rays[:, 1] * K[:, 1, 1, None]).square()
        radius2 = offset.reshape(-1)[hits] / (0.25 * (height**2 + width**2))
        falloff = falloff * (1.0 - VIGNETTING_STRENGTH * radius2)
    shading = (1.0 - torch.exp(-EXPOSURE * cosine * falloff)).pow(1.0 / GAMMA)
    colour = albedo * shading
    if specular:
        highlight = 1.0 - torch.exp(-SPECULAR_STRENGTH * cosine.pow(SHININESS) * falloff)
        colour = (colour + highlight).clamp(max=1.0)

    def scatter(values: Tensor) -> Tensor:
        out = values.new_zeros(values.shape[0], frames * pixels)
        out[:, hits] = values
        return out.reshape(-1, frames, height, width).transpose(0, 1)

    return RenderedFrames(
        image=scatter(colour),
        depth=depth.reshape(frames, 1, height, width),
        albedo=scatter(albedo),
        normal=scatter(normals),
    )


@dataclass(frozen=True)
class SequenceConfig:
    """Everything that determines a rendered sequence (and its cache key).

    Args:
        scene: "colon" or "abdomen".
        num_frames: frames in the sequence.
        height, width: image size in pixels.
        intrinsics: "fixed" (the SCARED average K), "offcentre" (principal point moved off
            the image centre, per sequence) or "zoom" (focal length varying smoothly per frame).
        specular: render the specular lobe.
        vignetting: render radial vignetting.
        seed: the sequence's random seed.
        motion: camera motion, one of :data:`~endosfm3d.data.synthetic.scenes.CAMERA_MOTIONS`
            ("default", "rotating": 3-5 degrees of pitch and yaw per frame, "forward": no
            rotation at all).
        supersampling: odd number s of rays per pixel side: colours are the mean of the s x s
            sub-pixel samples (a camera integrates light over the pixel; one ray per pixel
            aliases the texture's fine detail, which doubles the residual of an exact warp),
            depth and normals are the middle sample, exactly at the pixel centre.
    """

    scene: str = "colon"
    num_frames: int = 40
    height: int = 128
    width: int = 160
    intrinsics: str = "fixed"
    specular: bool = True
    vignetting: bool = True
    seed: int = 0
    motion: str = "default"
    supersampling: int = 1

    def __post_init__(self):
        if self.scene not in SCENES:
            raise ValueError(
                f"unknown synthetic scene {self.scene!r}; expected one of {sorted(SCENES)}"
            )
        if self.intrinsics not in INTRINSICS_MODES:
            raise ValueError(
                f"unknown intrinsics mode {self.intrinsics!r}; expected one of {INTRINSICS_MODES}"
            )
        if self.motion not in CAMERA_MOTIONS:
            raise ValueError(
                f"unknown camera motion {self.motion!r}; expected one of {CAMERA_MOTIONS}"
            )
        if self.supersampling < 1 or self.supersampling % 2 == 0:
            raise ValueError(f"supersampling must be an odd number >= 1, got {self.supersampling}")
        if self.num_frames < 1 or self.height < 1 or self.width < 1:
            raise ValueError(f"num_frames, height and width must be positive: {asdict(self)}")


@dataclass
class SyntheticSequence:
    """A rendered (or loaded) sequence; F frames of size H x W.

    Attributes:
        config: what produced it.
        images: (F, 3, H, W) in [0, 1].
        depths: (F, 1, H, W) z-depth in mm, 0 = invalid.
        poses: (F, 4, 4) camera-to-world, mm.
        intrinsics: (F, 3, 3) K per frame in pixels.
        albedos: (F, 3, H, W) albedo buffers (only when freshly rendered).
        scene: the scene object (only when freshly rendered).
    """

    config: SequenceConfig
    images: Tensor
    depths: Tensor
    poses: Tensor
    intrinsics: Tensor
    albedos: Tensor | None = None
    scene: Scene | None = None


def draw_intrinsics(
    mode: str, num_frames: int, height: int, width: int, generator: torch.Generator
) -> Tensor:
    """Per-frame intrinsics (num_frames, 3, 3) in pixels for an intrinsics mode."""
    fx, fy, cx, cy = (torch.full((num_frames,), v, dtype=torch.float64) for v in BASE_INTRINSICS)
    if mode == "offcentre":
        shift = 0.04 + 0.06 * torch.rand(2, generator=generator, dtype=torch.float64)
        sign = torch.where(torch.rand(2, generator=generator) < 0.5, -1.0, 1.0).double()
        cx, cy = cx + sign[0] * shift[0], cy + sign[1] * shift[1]
    elif mode == "zoom":
        zoom = 1.0 + SumOfSines(generator, 0.18, 60.0, 150.0)(torch.arange(num_frames).double())
        fx, fy = fx * zoom, fy * zoom
    K_norm = make_intrinsics(fx, fy, cx, cy)
    return intrinsics_from_normalized(K_norm, height, width).float()


def render_sequence(config: SequenceConfig) -> SyntheticSequence:
    """Render a whole sequence; the same config gives bit-identical buffers.

    Rendering runs on one torch thread: other thread counts split the vectorised loops
    differently (which moves pixel values by ~1e-7), and the many small kernels gain little
    from threads while suffering badly when the cores are shared.
    """
    with _one_thread():
        return _render_sequence(config)


@contextmanager
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _render_sequence(config: SequenceConfig) -> SyntheticSequence:
    generator = torch.Generator().manual_seed(config.seed)
    scene = make_scene(config.scene, generator)
    poses = scene.camera_path(config.num_frames, generator, config.motion).float()
    intrinsics = draw_intrinsics(
        config.intrinsics, config.num_frames, config.height, config.width, generator
    )
    s = config.supersampling
    batch = max(1, RAYS_PER_BATCH // (config.height * config.width * s * s))
    parts = [
        _downsampled(
            render_frames(
                scene,
                poses[start : start + batch],
                scale_intrinsics(intrinsics[start : start + batch], s, s),
                config.height * s,
                config.width * s,
                config.specular,
                config.vignetting,
            ),
            s,
        )
        for start in range(0, config.num_frames, batch)
    ]
    return SyntheticSequence(
        config=config,
        images=torch.cat([p.image for p in parts]),
        depths=torch.cat([p.depth for p in parts]),
        poses=poses,
        intrinsics=intrinsics,
        albedos=torch.cat([p.albedo for p in parts]),
        scene=scene,
    )


def _downsampled(frames: RenderedFrames, s: int) -> RenderedFrames:
    """Frames rendered at s times the size -> pixel means of colour, middle samples of depth
    and normals (for odd s the middle sub-pixel lies on the pixel centre)."""
    if s == 1:
        return frames
    middle = s // 2
    return RenderedFrames(
        image=F.avg_pool2d(frames.image, s),
        depth=frames.depth[..., middle::s, middle::s].contiguous(),
        albedo=F.avg_pool2d(frames.albedo, s),
        normal=frames.normal[..., middle::s, middle::s].contiguous(),
    )


def rotation_angles(poses: Tensor) -> Tensor:
    """Rotation angle in degrees (F - 1,) between consecutive camera-to-world poses (F, 4, 4)."""
    R = poses[1:, :3, :3].transpose(-1, -2) @ poses[:-1, :3, :3]
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cos.double()))
