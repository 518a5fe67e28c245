"""The focal length from feature tracks: a bundle adjustment over long baselines.

The photometric calibration (:func:`endosfm3d.calibration.calibrate_video`) judges f on
frame pairs with the network's depth of one frame held (up to an affine correction), and
consecutive pairs barely determine f even at exact geometry (README, "Where the frame pairs
stop"). Tracked over many frames, a point's depth is pinned by all its views at once, and
the same videos determine f to 5-16 % at gaps of 3-10 frames. That is what COLMAP uses, and
this module does the same without COLMAP's incremental start, from the network's depth:

1. :func:`track_features`: corners tracked frame to frame by pyramidal Lucas-Kanade on
   images whose illumination is normalised (:func:`normalise_illumination`; an endoscope's
   light moves with the camera, and on raw frames the tracks of a forward-moving colon were
   dragged by the fixed light pattern: radially 3.8 % short of the true motion per frame, 0.6 %
   after normalising), each step checked forward and backward and refined by an affine
   alignment of the track's first patch (no drift from step to step; a colon's walls, seen
   obliquely, stretch their patches, which translation steps follow 3x worse);
2. :func:`initial_geometry`: every frame's pose by PnP on the tracks seen before it, every new
   track's point from the network's depth at its first frame (rescaled to the running scale);
3. :func:`bundle_adjust`: Levenberg-Marquardt on every pose and every track's inverse depth,
   robust (soft L1) reprojection error, the focal held;
4. :func:`focal_profile`: the bundle adjustment at every focal of a log grid about the start
   (cold starts from step 2 at every other focal, and a warm walk outwards from the best of
   them), the minimum placed by parabolas; :func:`calibrate_from_tracks` runs it twice,
   first coarsely to find the focal at which the observations more than ``outlier_px`` off
   are dropped, then on the rest.

The profile's curvature gives the uncertainty: ``focal_tolerance`` is the focal error (%)
at which the cost rises by ``cost_rise`` of its minimum. A video whose profile has its
minimum at the grid's edge, or whose tolerance exceeds ``max_tolerance``, does not
determine f. On the benchmark's 36 fixed-K fits (three seeds, two starts) every error lay
within it (README, "Affine tracks"); it is a curvature figure, not a statistical interval.

With ``zoom_knots``, every bundle adjustment also fits a zoom: each frame's log focal relative
to frame 0's, piecewise linear between evenly spaced knots; the profile is then frame 0's.

Square pixels are assumed, as in the photometric fit, unless ``fit_aspect`` fits the aspect
fy / fx (one for the video) in every bundle adjustment: the benchmark's own camera is 0.5 %
from square (fx / fy = 1.0049 at 128x160), and with tracks free of tracking error that alone
put a forward-moving colon's square-pixel focal 1.5 % off (README, "The aspect"). The principal
point is held at the image centre unless ``fit_principal_point`` fits it (one for the video).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import Tensor

from endosfm3d.calibration import check_zoom_knots, zoom_profile_basis
from endosfm3d.geometry import make_intrinsics
from endosfm3d.geometry.warp import sample

# The profile's cost rise (fraction of its minimum) that defines the focal tolerance, and the
# tolerance (%) above which the focal counts as not determined (calibration.py's default).
DEFAULT_COST_RISE = 0.01
DEFAULT_MAX_TOLERANCE = 25.0
# observation residuals (px) above this after the first bundle adjustment are dropped
DEFAULT_OUTLIER_PX = 2.0
# the precision of a track (px) below which a profile's minimum cost does not go: measured
# errors of consecutive-frame tracks against the benchmark's true geometry, median, were 0.09
# (abdomen) to 0.48 px (colon) after normalising the illumination
DEFAULT_NOISE_FLOOR_PX = 0.1
# Each step refined by an affine alignment of the track's first patch (this many px square):
# frame-to-frame translation tracking drifted on the benchmark's colon, where the walls are
# seen obliquely and their patches stretch; against the renderer's geometry its steps were off
# by 0.38 px (median; 14 % over 1 px), after the affine refinement 0.11 px (3 %).
DEFAULT_AFFINE_TEMPLATE_PX = 15
# Tracks end after this many frames (None: when the tracker loses them). Translation tracks
# drifted, and were cut after 6 frames (the benchmark's colon test0, the renderer's depth as
# the start, from 0.65x / 1.25x: uncut -14.1 / -15.0 %, cut at 6 -4.6 / -6.7 %). Affine
# tracks do not drift: on the colon's two videos and a rotating colon's (test0, test6, test8,
# the renderer's depth), mean absolute focal error cut at 6 frames 2.07 / 2.16 %, at 12
# 1.55 / 1.55 %, uncut 1.18 / 1.21 %; but with the network's depth, uncut tracks put one
# colon video at -5.4 % from one start on one seed where 12 frames gave +3.1 % on every seed
# and start (README, "Affine tracks"): 12 is steadier.
DEFAULT_MAX_TRACK_LENGTH = 12
# fewer tracks than this are too few to fit
MIN_TRACKS = 20
# Levenberg-Marquardt iterations (at most) of each of the profile's bundle adjustments. 30
# were enough with square pixels; with the aspect fitted they left the benchmark's rotating
# colon (test2, the network's depth, from 0.65x) at +1.97 %, 100 at +0.46 % (README, "The
# aspect"). A fit stops early where it has converged.
DEFAULT_PROFILE_ITERATIONS = 100


class TooFewTracks(ValueError):
    """A video with fewer than :data:`MIN_TRACKS` feature tracks: too little texture for the
    track calibration (the test-time tools fall back to the photometric fit)."""


@dataclass
class FeatureTracks:
    """Observations of tracked points: observation m is track ``track[m]`` seen in frame
    ``frame[m]`` at pixel ``uv[m]`` (continuous coordinates, pixel centres at integers as
    OpenCV's). Every track has at least two observations; its first is its reference."""

    track: np.ndarray
    frame: np.ndarray
    uv: np.ndarray
    num_frames: int

    @property
    def num_tracks(self) -> int:
        return int(self.track.max()) + 1 if len(self.track) else 0

    def references(self) -> np.ndarray:
        """(T,) the index of every track's first observation."""
        first = np.full(self.num_tracks, len(self.track), dtype=np.int64)
        np.minimum.at(first, self.track, np.arange(len(self.track)))
        return first

    def non_references(self) -> np.ndarray:
        """The indices of the observations that are not their track's first: those a bundle
        adjustment scores (a reference is reproduced by its point by construction)."""
        return np.setdiff1d(np.arange(len(self.track)), self.references())

    def subset(self, keep: np.ndarray) -> tuple[FeatureTracks, np.ndarray]:
        """The observations ``keep`` (bool, (M,)), tracks left with fewer than two dropped,
        renumbered; also the old index of every remaining track."""
        track, frame, uv = self.track[keep], self.frame[keep], self.uv[keep]
        counts = np.bincount(track, minlength=self.num_tracks)
        enough = counts[track] >= 2
        old, renumbered = np.unique(track[enough], return_inverse=True)
        return FeatureTracks(renumbered, frame[enough], uv[enough], self.num_frames), old


def normalise_illumination(gray: np.ndarray, sigma: float = 5.0) -> np.ndarray:
    """(H, W) uint8: the image minus its local mean over its local standard deviation
    (Gaussian windows of ``sigma`` px), so that a light moving with the camera (the shading,
    the vignetting) does not pull the tracks."""
    image = gray.astype(np.float32)
    mean = cv2.GaussianBlur(image, (0, 0), sigma)
    spread = np.sqrt(cv2.GaussianBlur((image - mean) ** 2, (0, 0), sigma)) + 2.0
    return np.clip((image - mean) / spread * 40 + 128, 0, 255).astype(np.uint8)


def tracking_images(frames: Tensor) -> list[np.ndarray]:
    """(N, 3, H, W) frames in [0, 1] as the tracker takes them: gray, uint8, illumination
    normalised (:func:`normalise_illumination`)."""
    from endosfm3d.callbacks.images import to_uint8

    return [normalise_illumination(cv2.cvtColor(to_uint8(f), cv2.COLOR_RGB2GRAY)) for f in frames]


def track_features(
    gray: list[np.ndarray],
    max_points: int = 300,
    quality: float = 0.01,
    min_distance: int = 5,
    max_forward_backward_px: float = 0.5,
    border: int = 3,
    min_length: int = 3,
    max_length: int | None = None,
    affine_template_px: int | None = None,
    max_affine_step_px: float = 1.0,
    template_motion: str = "affine",
) -> FeatureTracks:
    """Corners (Shi-Tomasi) tracked from frame to frame by pyramidal Lucas-Kanade.

    A step is kept when tracking the new position back lands within
    ``max_forward_backward_px`` of where it started and the point stays ``border`` px inside
    the image; new corners are detected, at least ``min_distance`` px from the live tracks,
    to keep ``max_points`` alive. Tracks shorter than ``min_length`` frames are dropped; a
    track that reaches ``max_length`` frames ends there (None: when the tracker loses it),
    since frame-to-frame tracking drifts (module docstring).

    With ``affine_template_px``, each step is refined by aligning the
    ``affine_template_px``-square patch the track had in its first frame to the new frame
    under an affine warp (OpenCV's ECC, started from the previous warp moved by the step):
    positions then refer to the track's first frame and do not drift from step to step, and
    the patch may stretch and shear as the surface turns. A step whose alignment fails or
    lands more than ``max_affine_step_px`` from the translation step ends the track.
    ``template_motion="homography"`` aligns it under a homography instead (the patch's
    perspective too: a plane's exact motion).

    Args:
        gray: N (H, W) uint8 frames.
    """
    if template_motion not in TEMPLATE_MOTIONS:
        raise ValueError(
            f"template_motion must be one of {sorted(TEMPLATE_MOTIONS)}, got {template_motion!r}"
        )
    height, width = gray[0].shape
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    lk = {"winSize": (15, 15), "maxLevel": 3, "criteria": criteria}
    half = ((affine_template_px or 1) - 1) / 2
    points = np.zeros((0, 1, 2), np.float32)
    ids = np.zeros(0, np.int64)
    born = np.zeros(0, np.int64)
    next_id = 0
    track, frame, uv = [], [], []
    # per live track: its first frame's patch and the affine warp from the patch to the frame
    templates = np.zeros((0, affine_template_px or 0, affine_template_px or 0), np.float32)
    warps = np.zeros((0, 3, 3), np.float32)
    for k, image in enumerate(gray):
        if k > 0 and len(points):
            moved, ok_forward, _ = cv2.calcOpticalFlowPyrLK(gray[k - 1], image, points, None, **lk)
            back, ok_back, _ = cv2.calcOpticalFlowPyrLK(image, gray[k - 1], moved, None, **lk)
            u, v = moved[:, 0, 0], moved[:, 0, 1]
            ok = (
                (ok_forward[:, 0] == 1)
                & (ok_back[:, 0] == 1)
                & (np.linalg.norm((back - points)[:, 0], axis=1) < max_forward_backward_px)
                & (u >= border)
                & (v >= border)
                & (u <= width - 1 - border)
                & (v <= height - 1 - border)
            )
            if max_length is not None:
                ok &= k - born < max_length
            if affine_template_px is not None:
                target = image.astype(np.float32)
                for i in np.flatnonzero(ok):
                    warp = _align_template(
                        templates[i], target, warps[i], moved[i, 0], template_motion
                    )
                    if warp is None:
                        ok[i] = False
                        continue
                    centre = _apply(warp, half)
                    if np.linalg.norm(centre - moved[i, 0]) > max_affine_step_px:
                        ok[i] = False
                        continue
                    moved[i, 0], warps[i] = centre, warp
                templates, warps = templates[ok], warps[ok]
            points, ids, born = moved[ok], ids[ok], born[ok]
        if len(points) < max_points:
            free = np.zeros((height, width), np.uint8)
            free[border : height - border, border : width - border] = 255
            for u, v in points[:, 0]:
                cv2.circle(free, (round(float(u)), round(float(v))), min_distance, 0, -1)
            corners = cv2.goodFeaturesToTrack(
                image, max_points - len(points), quality, min_distance, mask=free
            )
            if corners is not None:
                if affine_template_px is not None:
                    source = image.astype(np.float32)
                    size = (affine_template_px, affine_template_px)
                    patches = [
                        cv2.getRectSubPix(source, size, (float(u), float(v)))
                        for u, v in corners[:, 0]
                    ]
                    templates = np.concatenate([templates, np.stack(patches)])
                    start = np.repeat(np.eye(3, dtype=np.float32)[None], len(corners), 0)
                    start[:, :2, 2] = corners[:, 0] - half
                    warps = np.concatenate([warps, start])
                points = np.concatenate([points, corners.astype(np.float32)])
                ids = np.concatenate([ids, np.arange(next_id, next_id + len(corners))])
                born = np.concatenate([born, np.full(len(corners), k)])
                next_id += len(corners)
        track.append(ids)
        frame.append(np.full(len(ids), k, np.int64))
        uv.append(points[:, 0].astype(np.float64))
    tracks = FeatureTracks(
        np.concatenate(track), np.concatenate(frame), np.concatenate(uv), len(gray)
    )
    if not len(tracks.track):
        return tracks
    _, renumbered = np.unique(tracks.track, return_inverse=True)
    tracks.track = renumbered
    long_enough = np.bincount(tracks.track)[tracks.track] >= min_length
    return tracks.subset(long_enough)[0]


_ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
# the warps a track's first patch may take to a later frame (OpenCV's ECC motion types)
TEMPLATE_MOTIONS = {"affine": cv2.MOTION_AFFINE, "homography": cv2.MOTION_HOMOGRAPHY}


def _apply(warp: np.ndarray, half: float) -> np.ndarray:
    """(2,) where the (3, 3) ``warp`` takes the template's centre ``(half, half)``."""
    x = warp @ np.array([half, half, 1.0], np.float32)
    return x[:2] / x[2]


def _align_template(
    template: np.ndarray, image: np.ndarray, warp: np.ndarray, centre: np.ndarray, motion: str
) -> np.ndarray | None:
    """The warp (3, 3) aligning ``template`` (its pixels to ``image``'s) by ECC under
    ``motion`` (a key of ``TEMPLATE_MOTIONS``), started from ``warp`` moved so that the
    template's centre lands on ``centre``; None when the alignment fails."""
    half = (template.shape[0] - 1) / 2
    shift = np.eye(3, dtype=np.float32)
    shift[:2, 2] = centre - _apply(warp, half)
    start = shift @ warp
    start = start / start[2, 2]
    affine = motion == "affine"
    try:
        _, aligned = cv2.findTransformECC(
            template,
            image,
            start[:2].copy() if affine else start,
            TEMPLATE_MOTIONS[motion],
            _ECC_CRITERIA,
            None,
            1,
        )
    except cv2.error:  # no convergence, or a degenerate patch
        return None
    return np.vstack([aligned, [0, 0, 1]]).astype(np.float32) if affine else aligned


@dataclass
class TrackGeometry:
    """Poses and points of a bundle adjustment: frame k maps world points to its camera by
    ``R[k] @ X + t[k]`` (frame 0 is the world), and track j's point lies on the ray of its
    reference observation at depth ``exp(-log_inverse_depth[j])``."""

    R: Tensor
    t: Tensor
    log_inverse_depth: Tensor
    # the zoom profile's knots (J,): frame k's focal is the fit's focal times
    # exp(zoom_basis[k] @ log_zoom_knots) (bundle_adjust's zoom_basis); None: one focal
    log_zoom_knots: Tensor | None = None
    # the fitted principal point (OpenCV pixels); None: held where the fit was told
    principal_point: tuple[float, float] | None = None
    # the fitted log aspect (vertical over horizontal focal); None: square pixels
    log_aspect: float | None = None


def _sample(depth: Tensor, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of an (H, W) map at OpenCV pixels ``uv`` (M, 2) (centres at
    integers: the project's continuous coordinates minus half a pixel)."""
    pixels = torch.as_tensor(uv, dtype=torch.float64).T[None, :, None, :] + 0.5
    return sample(depth[None, None].double(), pixels)[0, 0, 0].numpy()


def _camera_matrix(focal: float, centre: tuple[float, float]) -> np.ndarray:
    return np.array([[focal, 0, centre[0]], [0, focal, centre[1]], [0, 0, 1]], dtype=np.float64)


def initial_geometry(
    tracks: FeatureTracks, depths: Tensor, focal: float, centre: tuple[float, float]
) -> TrackGeometry:
    """Poses by PnP on the points the earlier frames gave, points from the network's depth.

    Frame 0 is the world. Frame k's pose is solved (RANSAC PnP, from frame k - 1's pose) on
    its tracks that already have a point; the network's depth of frame k is scaled to those
    points (median ratio; a depth net's scale differs from frame to frame) and gives the
    points of the tracks that start at k. A frame with fewer than six such tracks keeps the
    pose and scale of the frame before.

    Args:
        depths: (N, H, W) depth of every frame, at the tracks' resolution.
    """
    K = _camera_matrix(focal, centre)
    K_inv = np.linalg.inv(K)
    n = tracks.num_frames
    R = np.repeat(np.eye(3)[None], n, 0)
    t = np.zeros((n, 3))
    points = np.full((tracks.num_tracks, 3), np.nan)
    scale = 1.0
    for k in range(n):
        here = np.flatnonzero(tracks.frame == k)
        if k > 0:
            R[k], t[k] = R[k - 1], t[k - 1]
            known = here[~np.isnan(points[tracks.track[here], 0])]
            if len(known) >= 6:
                rvec = cv2.Rodrigues(R[k - 1])[0]
                ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                    points[tracks.track[known]],
                    tracks.uv[known],
                    K,
                    None,
                    rvec,
                    t[k - 1].reshape(3, 1).copy(),
                    useExtrinsicGuess=True,
                    reprojectionError=2.0,
                    iterationsCount=200,
                )
                if ok and inliers is not None and len(inliers) >= 6:
                    R[k], t[k] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
                    inliers = known[inliers[:, 0]]
                    z = (points[tracks.track[inliers]] @ R[k].T + t[k])[:, 2]
                    network = _sample(depths[k], tracks.uv[inliers])
                    ratio = z / np.maximum(network, 1e-9)
                    if np.isfinite(ratio).all() and np.median(ratio) > 0:
                        scale = float(np.median(ratio))
        new = here[np.isnan(points[tracks.track[here], 0])]
        if len(new):
            rays = np.c_[tracks.uv[new], np.ones(len(new))] @ K_inv.T
            in_camera = rays * (_sample(depths[k], tracks.uv[new]) * scale)[:, None]
            points[tracks.track[new]] = (in_camera - t[k]) @ R[k]
    reference = tracks.references()
    frames = tracks.frame[reference]
    z = np.einsum("tij,tj->ti", R[frames], points)[:, 2] + t[frames, 2]
    return TrackGeometry(
        torch.from_numpy(R),
        torch.from_numpy(t),
        torch.from_numpy(-np.log(np.clip(z, 1e-6, None))),
    )


def _skew(v: Tensor) -> Tensor:
    """(M, 3) -> (M, 3, 3) cross-product matrices."""
    zero = torch.zeros_like(v[:, 0])
    return torch.stack(
        [
            torch.stack([zero, -v[:, 2], v[:, 1]], -1),
            torch.stack([v[:, 2], zero, -v[:, 0]], -1),
            torch.stack([-v[:, 1], v[:, 0], zero], -1),
        ],
        -2,
    )


def observation_residuals(
    R_obs: Tensor,
    t_obs: Tensor,
    R_ref: Tensor,
    t_ref: Tensor,
    log_inverse_depth: Tensor,
    uv_ref: Tensor,
    uv_obs: Tensor,
    focal: float,
    centre: tuple[float, float],
    jacobian: bool = False,
    log_zoom_obs: Tensor | None = None,
    log_zoom_ref: Tensor | None = None,
    centre_columns: bool = False,
    log_aspect: float | Tensor = 0.0,
    aspect_column: bool = False,
):
    """Reprojection errors (M, 2) of M observations: the point on the ray of ``uv_ref`` in
    the reference camera (``R_ref``, ``t_ref``) at inverse depth ``exp(log_inverse_depth)``,
    projected into the observing camera, minus ``uv_obs``. With ``jacobian``, also their
    derivatives (M, 2, 13) with respect to a left update of the observing pose (axis angle
    ``exp(w) R``, then ``t + dt``), the same of the reference pose, and the log inverse
    depth.

    With ``log_zoom_obs`` and ``log_zoom_ref`` (M,), the observing and the reference camera
    have the focals ``focal * exp(log_zoom_obs)`` and ``focal * exp(log_zoom_ref)`` (a
    zoom), and the derivatives gain two columns, (M, 2, 15): with respect to each. With
    ``centre_columns``, two more follow, with respect to the principal point's x and y (one
    for every camera): (M, 2, 15) without the zoom's, (M, 2, 17) with them.

    ``focal`` is the horizontal focal; the vertical one is ``focal * exp(log_aspect)`` in every
    camera (0: square pixels). With ``aspect_column``, one last column follows, with respect to
    ``log_aspect``."""
    cx, cy = centre
    zooming = log_zoom_obs is not None
    focal_obs = focal * torch.exp(log_zoom_obs) if zooming else focal
    focal_ref = focal * torch.exp(log_zoom_ref) if zooming else focal
    aspect = torch.exp(torch.as_tensor(log_aspect, dtype=uv_ref.dtype))
    ray = torch.stack(
        [
            (uv_ref[:, 0] - cx) / focal_ref,
            (uv_ref[:, 1] - cy) / (focal_ref * aspect),
            torch.ones_like(uv_ref[:, 0]),
        ],
        -1,
    )
    in_ref = ray * torch.exp(-log_inverse_depth)[:, None]
    offset = in_ref - t_ref
    world = torch.einsum("mji,mj->mi", R_ref, offset)  # R_ref^T (X_ref - t_ref)
    rotated = torch.einsum("mij,mj->mi", R_obs, world)
    seen = rotated + t_obs
    z = seen[:, 2]
    image = torch.stack([seen[:, 0] / z, seen[:, 1] / z], -1)
    # the pixel offsets from the principal point: each axis's focal times the image point
    focal_axes = torch.stack([torch.ones_like(aspect), aspect])
    focal_column = (focal_obs[:, None] if zooming else focal_obs) * focal_axes
    scaled = focal_column * image
    residuals = scaled + torch.stack([torch.as_tensor(c, dtype=z.dtype) for c in centre]) - uv_obs
    if not jacobian:
        return residuals
    zero = torch.zeros_like(z)
    # d(pixel) / d(point in the observing camera)
    projection = (focal_obs[:, None, None] if zooming else focal_obs) * torch.stack(
        [
            torch.stack([1 / z, zero, -seen[:, 0] / z**2], -1),
            aspect * torch.stack([zero, 1 / z, -seen[:, 1] / z**2], -1),
        ],
        -2,
    )
    # d exp(w) y / dw = -[y]x at w = 0
    d_obs = torch.cat([-_skew(rotated), torch.eye(3, dtype=z.dtype).expand(len(z), 3, 3)], -1)
    # world = R_ref^T exp(-w) (X_ref - t_ref - dt): d/dw = R_ref^T [X_ref - t_ref]x
    R_obs_ref_T = R_obs @ R_ref.transpose(1, 2)
    d_ref = torch.cat([R_obs_ref_T @ _skew(offset), -R_obs_ref_T], -1)
    d_depth = -(R_obs_ref_T @ in_ref[:, :, None])
    jac = projection @ torch.cat([d_obs, d_ref, d_depth], -1)
    if zooming:
        # the observing focal scales the projection; the reference focal the ray's x and y
        d_zoom_obs = scaled
        d_ray = -in_ref * torch.tensor([1.0, 1.0, 0.0], dtype=z.dtype)
        d_zoom_ref = (projection @ (R_obs_ref_T @ d_ray[:, :, None]))[..., 0]
        jac = torch.cat([jac, d_zoom_obs[..., None], d_zoom_ref[..., None]], -1)
    if centre_columns:
        # the centre moves every projection by itself, and the reference ray against it
        d_centre = []
        for axis in range(2):
            d_in_ref = torch.zeros_like(in_ref)
            d_in_ref[:, axis] = -torch.exp(-log_inverse_depth) / (focal_ref * focal_axes[axis])
            d_seen = (R_obs_ref_T @ d_in_ref[:, :, None])[..., 0]
            column = (projection @ d_seen[:, :, None])[..., 0]
            column[:, axis] += 1.0
            d_centre.append(column[..., None])
        jac = torch.cat([jac, *d_centre], -1)
    if aspect_column:
        # the aspect scales every vertical projection, and the reference ray's y against it
        d_in_ref = torch.zeros_like(in_ref)
        d_in_ref[:, 1] = -in_ref[:, 1]
        column = (projection @ (R_obs_ref_T @ d_in_ref[:, :, None]))[..., 0]
        column[:, 1] += scaled[:, 1]
        jac = torch.cat([jac, column[..., None]], -1)
    return residuals, jac


@dataclass
class BundleFit:
    """A bundle adjustment at one focal: its geometry, its robust cost (sum over the
    non-reference observations) and every such observation's reprojection error (px)."""

    geometry: TrackGeometry
    cost: float
    errors: Tensor
    iterations: int


def _robust_cost(residuals: Tensor, robust_px: float) -> float:
    squared = (residuals**2).sum(-1)
    s2 = robust_px**2
    return float((2 * s2 * (torch.sqrt(1 + squared / s2) - 1)).sum())


def bundle_adjust(
    tracks: FeatureTracks,
    geometry: TrackGeometry,
    focal: float,
    centre: tuple[float, float],
    iterations: int = 30,
    robust_px: float = 1.0,
    zoom_basis: Tensor | None = None,
    fit_centre: bool = False,
    fit_aspect: bool = False,
) -> BundleFit:
    """Levenberg-Marquardt on every pose but frame 0's and every track's inverse depth, the
    focal held, minimising the soft-L1 reprojection error (scale ``robust_px``) of every
    observation but the tracks' references (which their points reproduce by construction).

    With ``zoom_basis`` (N, J), frame k's focal is ``focal * exp(zoom_basis[k] @ a)`` and
    the J zoom knots ``a`` are fitted too (from ``geometry.log_zoom_knots``, or zero); a zero
    row 0 keeps ``focal`` frame 0's. With ``fit_centre``, the principal point (one for every
    frame) is fitted too, from ``geometry.principal_point`` or ``centre``. With ``fit_aspect``,
    the vertical focal is ``focal * exp(b)`` and the log aspect ``b`` (one for every frame) is
    fitted too, from ``geometry.log_aspect`` or zero (square pixels); else it is held there.

    Each track's one unknown is eliminated from the normal equations (Schur complement),
    which leaves a dense system in the 6 (N - 1) pose unknowns (and the J knots, the
    principal point's two and the aspect's one)."""
    dtype = torch.float64
    n, num_tracks = tracks.num_frames, tracks.num_tracks
    reference = tracks.references()
    others = tracks.non_references()
    track = torch.from_numpy(tracks.track[others])
    frame = torch.from_numpy(tracks.frame[others])
    ref_frame = torch.from_numpy(tracks.frame[reference][tracks.track[others]])
    uv = torch.from_numpy(tracks.uv)
    uv_obs = uv[torch.from_numpy(others)]
    uv_ref = uv[torch.from_numpy(reference)][track]
    num_pose = 6 * (n - 1)

    def pose_columns(f: Tensor) -> Tensor:
        columns = (f - 1)[:, None] * 6 + torch.arange(6)[None]
        return torch.where((f > 0)[:, None], columns, -1)

    num_zoom = 0 if zoom_basis is None else zoom_basis.shape[1]
    if num_zoom and zoom_basis.shape[0] != n:
        raise ValueError(f"zoom_basis must have a row per frame ({n}), got {zoom_basis.shape[0]}")
    basis = zoom_basis.to(dtype) if num_zoom else None
    pose_cols = torch.cat([pose_columns(frame), pose_columns(ref_frame)], 1)
    used = (pose_cols >= 0).to(dtype)
    # the camera's unknowns shared by all frames: the zoom knots, the principal point, the
    # log aspect
    num_camera = num_zoom + (2 if fit_centre else 0) + (1 if fit_aspect else 0)
    # frame 0's pose is held: its columns go to a spare row, dropped after assembly; the
    # camera's columns follow the poses'
    spare = num_pose + num_camera
    global_cols = torch.cat(
        [
            torch.where(pose_cols >= 0, pose_cols, spare),
            (num_pose + torch.arange(num_camera)).expand(len(others), num_camera),
        ],
        1,
    )
    width = 12 + num_camera
    R, t, rho = geometry.R.to(dtype), geometry.t.to(dtype), geometry.log_inverse_depth.to(dtype)
    zoom = torch.zeros(num_zoom, dtype=dtype)
    if num_zoom and geometry.log_zoom_knots is not None:
        zoom = geometry.log_zoom_knots.to(dtype).clone()
    start_centre = geometry.principal_point if geometry.principal_point is not None else centre
    start_aspect = geometry.log_aspect if geometry.log_aspect is not None else 0.0
    camera = torch.cat(
        [
            zoom,
            torch.as_tensor(start_centre, dtype=dtype) if fit_centre else zoom[:0],
            torch.tensor([start_aspect], dtype=dtype) if fit_aspect else zoom[:0],
        ]
    )
    # where the principal point's and the aspect's entries sit in the camera vector
    centre_at = num_zoom
    aspect_at = num_zoom + (2 if fit_centre else 0)

    def evaluate(R, t, rho, camera, jacobian=False):
        zoom = camera[:num_zoom]
        per_frame = basis @ zoom if num_zoom else None
        return observation_residuals(
            R[frame],
            t[frame],
            R[ref_frame],
            t[ref_frame],
            rho[track],
            uv_ref,
            uv_obs,
            float(focal),
            (camera[centre_at], camera[centre_at + 1]) if fit_centre else centre,
            jacobian,
            per_frame[frame] if num_zoom else None,
            per_frame[ref_frame] if num_zoom else None,
            fit_centre,
            camera[aspect_at] if fit_aspect else start_aspect,
            fit_aspect,
        )

    residuals = evaluate(R, t, rho, camera)
    cost = _robust_cost(residuals, robust_px)
    damping = 1e-3
    taken = 0
    for _ in range(iterations):
        taken += 1
        residuals, J = evaluate(R, t, rho, camera, jacobian=True)
        weight = 1 / torch.sqrt(1 + (residuals**2).sum(-1) / robust_px**2)
        J_pose, J_point = J[..., :12] * used[:, None, :], J[..., 12]
        if num_zoom:
            # a knot moves every frame its basis covers: the observing and the reference one
            J_zoom = (
                J[..., 13:14] * basis[frame][:, None] + J[..., 14:15] * basis[ref_frame][:, None]
            )
            J_pose = torch.cat([J_pose, J_zoom], -1)
        if fit_centre or fit_aspect:
            # the principal point's and the aspect's columns come last, in the camera's order
            J_pose = torch.cat([J_pose, J[..., 13 + 2 * bool(num_zoom) :]], -1)
        # the normal equations; each track has one unknown, seen by its observations only, so
        # the points' block is diagonal and is eliminated (Schur complement on the poses)
        pose_blocks = torch.einsum("mki,mkj->mij", J_pose, J_pose) * weight[:, None, None]
        H_poses = torch.zeros(spare + 1, spare + 1, dtype=dtype)
        H_poses.index_put_(
            (
                global_cols[:, :, None].expand(-1, width, width).reshape(-1),
                global_cols[:, None, :].expand(-1, width, width).reshape(-1),
            ),
            pose_blocks.reshape(-1),
            accumulate=True,
        )
        H_cross = torch.zeros(spare + 1, num_tracks, dtype=dtype)
        cross_blocks = torch.einsum("mki,mk->mi", J_pose, J_point) * weight[:, None]
        H_cross.index_put_(
            (global_cols.reshape(-1), track[:, None].expand(-1, width).reshape(-1)),
            cross_blocks.reshape(-1),
            accumulate=True,
        )
        H_points = torch.zeros(num_tracks, dtype=dtype).index_add_(
            0, track, (J_point**2).sum(-1) * weight
        )
        g_poses = torch.zeros(spare + 1, dtype=dtype).index_add_(
            0,
            global_cols.reshape(-1),
            (torch.einsum("mki,mk->mi", J_pose, residuals) * weight[:, None]).reshape(-1),
        )
        g_points = torch.zeros(num_tracks, dtype=dtype).index_add_(
            0, track, (J_point * residuals).sum(-1) * weight
        )
        # the last row and column collect frame 0's (held) columns: dropped
        H_poses, H_cross, g_poses = H_poses[:-1, :-1], H_cross[:-1], g_poses[:-1]
        point_scale = H_points.median()
        accepted = False
        for _ in range(10):
            A = H_poses + torch.diag(damping * torch.diagonal(H_poses).clamp_min(1e-9) + 1e-9)
            # points whose depth ran off to infinity have no curvature left (their views no
            # longer move them): Marquardt's damping, proportional to it, would leave their
            # steps unbounded (NaN), so a share of the median point's curvature is added
            D = H_points * (1 + damping) + damping * point_scale + 1e-9
            reduced = A - (H_cross / D) @ H_cross.T
            pose_update = -torch.linalg.solve(reduced, g_poses - H_cross @ (g_points / D))
            point_update = -(g_points + H_cross.T @ pose_update) / D
            step = torch.cat([pose_update, point_update])
            pose_step = step[:num_pose].reshape(n - 1, 6)
            R_new, t_new = R.clone(), t.clone()
            R_new[1:] = axis_angle_to_rotation_matrix(pose_step[:, :3]) @ R[1:]
            t_new[1:] = t[1:] + pose_step[:, 3:]
            camera_new = camera + step[num_pose:spare]
            rho_new = rho + step[spare:]
            new_residuals = evaluate(R_new, t_new, rho_new, camera_new)
            new_cost = _robust_cost(new_residuals, robust_px)
            if new_cost < cost:
                decrease = (cost - new_cost) / max(cost, 1e-30)
                R, t, rho, camera = R_new, t_new, rho_new, camera_new
                residuals, cost = new_residuals, new_cost
                damping = max(damping / 3, 1e-7)
                accepted = True
                break
            damping *= 4
        if not accepted or decrease < 1e-7:
            break
    geometry = TrackGeometry(
        R,
        t,
        rho,
        camera[:num_zoom] if num_zoom else None,
        (float(camera[centre_at]), float(camera[centre_at + 1])) if fit_centre else None,
        float(camera[aspect_at]) if fit_aspect else geometry.log_aspect,
    )
    return BundleFit(geometry, cost, residuals.norm(dim=-1), taken)


@dataclass
class TrackCalibration:
    """The focal length a video's feature tracks determine.

    Attributes:
        K: (3, 3) intrinsics at the best focal (square pixels; centred unless the principal point
            was fitted), continuous pixels of the frames;
            with a zoom profile, frame 0's.
        focal: the best focal length (px): the profile's minimum, placed by a parabola; with
            a zoom profile, frame 0's (``focal_per_frame`` has every frame's).
        initial_focal: where the search started (px).
        profile: (focal px, robust cost) of every focal of the search.
        focal_tolerance: the focal error (%) at which the profile's cost rises by
            ``cost_rise`` of its minimum (from the parabola's curvature); inf where the
            profile is not curved.
        at_edge: the minimum lies at the search's edge (no minimum inside it).
        determined: not ``at_edge`` and ``focal_tolerance <= max_tolerance``.
        num_tracks, num_observations: what entered the profile (after outliers).
        num_outliers: observations dropped as more than ``outlier_px`` off.
        rms_px: RMS reprojection error at the focal of the profile nearest the best.
        message: one line for logs and reports.
        num_frames: frames fitted.
    """

    K: Tensor
    focal: float
    initial_focal: float
    profile: list[tuple[float, float]]
    focal_tolerance: float
    cost_rise: float
    max_tolerance: float
    at_edge: bool
    determined: bool
    num_tracks: int
    num_observations: int
    num_outliers: int
    rms_px: float
    message: str = ""
    num_frames: int = 0
    # (num_frames,) each frame's log focal relative to frame 0's (a fitted zoom profile, from
    # the fit of the profile nearest the best focal); None: one focal for every frame
    log_zoom_per_frame: Tensor | None = None
    # the fitted principal point (OpenCV pixels: the project's continuous ones minus half a
    # pixel; K holds the continuous one); None: held at the image centre
    principal_point: tuple[float, float] | None = None
    # the fitted log aspect, log(fy / fx) (K holds fy); None: square pixels assumed
    log_aspect: float | None = None

    @property
    def focal_per_frame(self) -> Tensor:
        """(num_frames,) the focal of every frame fitted: ``focal`` is frame 0's, the zoom
        profile (``zoom_knots``) moves the others; without one, the same for each."""
        if self.log_zoom_per_frame is None:
            return torch.full((self.num_frames,), self.focal, dtype=torch.float64)
        return self.focal * torch.exp(self.log_zoom_per_frame.double())

    def to_dict(self) -> dict:
        from endosfm3d.metrics import intrinsics_dict

        return {
            "method": "feature tracks (bundle adjustment profile)",
            "K": intrinsics_dict(self.K),
            "focal": self.focal,
            "initial_focal": self.initial_focal,
            "profile": [list(p) for p in self.profile],
            "focal_tolerance": self.focal_tolerance,
            "cost_rise": self.cost_rise,
            "max_tolerance": self.max_tolerance,
            "at_edge": self.at_edge,
            "determined": self.determined,
            "num_tracks": self.num_tracks,
            "num_observations": self.num_observations,
            "num_outliers": self.num_outliers,
            "rms_px": self.rms_px,
            "message": self.message,
            "num_frames": self.num_frames,
            "focal_per_frame": self.focal_per_frame.tolist(),
            "principal_point_fitted": self.principal_point is not None,
            "aspect_fitted": self.log_aspect is not None,
        }


def _parabola_minimum(x: np.ndarray, y: np.ndarray) -> tuple[float, float, bool]:
    """The minimum of the parabola through the lowest sample and its neighbours, its
    curvature (d2y/dx2; 0 where not convex), and whether the lowest sample is an end one."""
    lowest = int(np.argmin(y))
    at_edge = lowest in (0, len(y) - 1)
    i = min(max(lowest, 1), len(y) - 2)
    (x0, x1, x2), (y0, y1, y2) = x[i - 1 : i + 2], y[i - 1 : i + 2]
    # divided differences (the grid is even in log f, but need not be)
    d01, d12 = (y1 - y0) / (x1 - x0), (y2 - y1) / (x2 - x1)
    curvature = 2 * (d12 - d01) / (x2 - x0)
    if at_edge or curvature <= 0:
        return float(x[lowest]), max(float(curvature), 0.0), at_edge
    slope_mid = d01 + curvature / 2 * (x1 - x0)  # slope at x1 of the parabola
    vertex = x1 - slope_mid / curvature
    return float(np.clip(vertex, x0, x2)), float(curvature), at_edge


def focal_profile(
    tracks: FeatureTracks,
    start: Callable[[float], TrackGeometry],
    initial_focal: float,
    centre: tuple[float, float],
    search_octaves: float = 1.0,
    steps_per_octave: int = 10,
    iterations: int = DEFAULT_PROFILE_ITERATIONS,
    cold_stride: int = 2,
    refine: bool = True,
    cost_rise: float = DEFAULT_COST_RISE,
    noise_floor_px: float = DEFAULT_NOISE_FLOOR_PX,
    max_tolerance: float = DEFAULT_MAX_TOLERANCE,
    num_outliers: int = 0,
    progress=None,
    zoom_basis: Tensor | None = None,
    fit_centre: bool = False,
    fit_aspect: bool = False,
) -> TrackCalibration:
    """The bundle adjustment's cost over a log grid of focals about ``initial_focal``.

    The grid is ``initial_focal * 2 ** (k / steps_per_octave)``, ``|k| <= search_octaves *
    steps_per_octave``. A bundle adjustment has more than one basin, and which one it ends
    in depends on where it starts; the profile is the lower envelope of two kinds of start:

    1. *cold*: every ``cold_stride``-th focal starts afresh from ``start(focal)``
       (:func:`calibrate_from_tracks`: PnP and the network's depth at that focal);
    2. *warm*: from the cold focal of lowest cost, the grid is walked outwards, up and then
       down, each focal starting from its neighbour's result, so that the profile follows
       one basin rather than jumping between the minima of separate starts; where a cold
       start at a focal did better, the walk goes on from it.

    Walked alone from a wrong focal, a fit that once fell into the valley of the points at
    infinity (a rotation-only explanation, which a wrong focal favours) stayed there, 150
    times the cost of the true geometry on exact tracks; started cold alone, the benchmark's
    colon gave a profile whose neighbouring focals differed by up to 50 % in cost.

    The minimum is placed by a parabola through the lowest grid focal and its neighbours,
    then by two finer ones about it; the curvature gives ``focal_tolerance``, the focal error
    at which the cost rises by ``cost_rise`` times the minimum cost, or times the cost of
    every observation ``noise_floor_px`` off where that is larger (exact tracks have a zero
    minimum; no tracker is that precise).

    Args:
        tracks: the observations.
        start: the geometry to start from at a given focal.
        centre: the principal point, in the tracks' pixel coordinates.
        iterations: Levenberg-Marquardt iterations per fit (at most; a fit stops when an
            iteration lowers its cost by less than 1e-7 of it).
        cold_stride: every how many grid focals a cold start is made.
        refine: place the minimum by the two finer parabolas (else by the grid's alone).
        num_outliers: recorded in the result (observations dropped before).
        progress: an optional callable ``progress(done, total)`` called per fit.
        zoom_basis: (N, J) a zoom profile fitted at every focal (:func:`bundle_adjust`'s);
            the profile's focal is then frame 0's.
        fit_centre: the principal point fitted at every focal too (``centre`` its start).
        fit_aspect: the aspect (vertical over horizontal focal) fitted at every focal too,
            from square pixels; the profile's focal is then the horizontal one.
    """
    steps = round(search_octaves * steps_per_octave)
    if steps < 1:
        raise ValueError(
            f"search_octaves * steps_per_octave must give at least one step, got {steps}"
        )
    grid = list(range(-steps, steps + 1))
    cold_grid = (
        grid[::cold_stride] if grid[::cold_stride][-1] == steps else grid[::cold_stride] + [steps]
    )
    total = len(cold_grid) + len(grid) + 6
    done = 0

    def focal_of(k: float) -> float:
        return initial_focal * 2 ** (k / steps_per_octave)

    def report() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    def adjust(geometry: TrackGeometry, focal: float) -> BundleFit:
        return bundle_adjust(
            tracks,
            geometry,
            focal,
            centre,
            iterations,
            zoom_basis=zoom_basis,
            fit_centre=fit_centre,
            fit_aspect=fit_aspect,
        )

    cold: dict[int, BundleFit] = {}
    for k in cold_grid:
        cold[k] = adjust(start(focal_of(k)), focal_of(k))
        report()
    best = min(cold, key=lambda k: cold[k].cost)
    fits: dict[int, BundleFit] = {best: cold[best]}
    for direction in (range(best + 1, steps + 1), range(best - 1, -steps - 1, -1)):
        previous = fits[best]
        for k in direction:
            fit = adjust(previous.geometry, focal_of(k))
            if k in cold and cold[k].cost < fit.cost:
                fit = cold[k]
            fits[k] = previous = fit
            report()
    # every fit of the profile by its log focal, in order: the grid's, then the finer ones
    fitted = [(math.log(focal_of(k)), fits[k]) for k in grid]
    grid_log_focals = [x for x, _ in fitted]
    log_focal, curvature, at_edge = _parabola_minimum(
        np.array(grid_log_focals), np.array([fit.cost for _, fit in fitted])
    )
    # the grid's steps are wide (7 %): the parabola through three of them misplaces a minimum
    # whose valley is not a parabola (the soft L1 is linear in large errors) by up to half a
    # percent; two finer parabolas about it, at a quarter and an eighth of a step, place it
    step = math.log(2) / steps_per_octave
    for fraction in (0.25, 0.125) if refine and not at_edge else ():
        for x in (log_focal - fraction * step, log_focal, log_focal + fraction * step):
            if min(abs(x - y) for y, _ in fitted) < 1e-9:
                continue  # a focal already fitted (a vertex on a grid focal)
            nearest_k = grid[int(np.argmin([abs(x - y) for y in grid_log_focals]))]
            fitted.append((x, adjust(fits[nearest_k].geometry, math.exp(x))))
            report()
        fitted.sort(key=lambda entry: entry[0])
        log_focals = np.array([x for x, _ in fitted])
        near = np.abs(log_focals - log_focal) <= fraction * step * 1.0001
        cost = np.array([fit.cost for _, fit in fitted])
        vertex, local_curvature, _ = _parabola_minimum(log_focals[near], cost[near])
        if local_curvature > 0:
            log_focal = vertex
    log_focals = np.array([x for x, _ in fitted])
    cost = np.array([fit.cost for _, fit in fitted])
    num_residuals = len(fitted[0][1].errors)
    floor = 2 * num_residuals * noise_floor_px**2  # soft L1 ~ squared error for small errors
    rise = cost_rise * max(float(cost.min()), floor)
    tolerance = 100 * math.sqrt(2 * rise / curvature) if curvature > 0 else math.inf
    determined = (not at_edge) and tolerance <= max_tolerance
    focal = math.exp(log_focal)
    nearest = fitted[int(np.argmin(np.abs(log_focals - log_focal)))][1]
    if determined:
        message = (
            f"focal length determined by the video's feature tracks to about +-{tolerance:.1f} % "
            f"(f = {focal:.1f} px, {tracks.num_tracks} tracks)"
        )
    elif at_edge:
        message = (
            "focal length NOT determined by the video's feature tracks: the profile falls to "
            f"the edge of its search ({focal:.1f} px); the focal reported is not a measurement"
        )
    else:
        message = (
            "focal length NOT determined by the video's feature tracks: an error of "
            f"{tolerance:.0f} % raises the reprojection cost by only {100 * cost_rise:.0f} % "
            f"(too little rotation?); the focal reported ({focal:.1f} px) is not a measurement"
        )
    # K in the project's continuous pixels (the tracks' OpenCV pixels plus half a pixel)
    principal_point = nearest.geometry.principal_point if fit_centre else None
    cx, cy = principal_point if fit_centre else centre
    log_aspect = nearest.geometry.log_aspect if fit_aspect else None
    f_t = torch.tensor(focal, dtype=torch.float64)
    fy = f_t * math.exp(log_aspect or 0.0)
    K = make_intrinsics(f_t, fy, torch.tensor(cx + 0.5), torch.tensor(cy + 0.5))
    return TrackCalibration(
        K=K.float(),
        focal=focal,
        initial_focal=float(initial_focal),
        profile=[(math.exp(x), float(y)) for x, y in zip(log_focals, cost)],
        focal_tolerance=tolerance,
        cost_rise=cost_rise,
        max_tolerance=max_tolerance,
        at_edge=at_edge,
        determined=determined,
        num_tracks=tracks.num_tracks,
        num_observations=len(tracks.track),
        num_outliers=num_outliers,
        rms_px=float(nearest.errors.pow(2).mean().sqrt()),
        message=message,
        num_frames=tracks.num_frames,
        log_zoom_per_frame=(
            None
            if zoom_basis is None
            else (zoom_basis.double() @ nearest.geometry.log_zoom_knots).float()
        ),
        principal_point=principal_point,
        log_aspect=log_aspect,
    )


def calibrate_from_tracks(
    frames: Tensor,
    depths: Tensor,
    initial_focal: float,
    outlier_px: float | None = DEFAULT_OUTLIER_PX,
    max_points: int = 300,
    max_track_length: int | None = DEFAULT_MAX_TRACK_LENGTH,
    affine_template_px: int | None = DEFAULT_AFFINE_TEMPLATE_PX,
    zoom_knots: int = 0,
    fit_principal_point: bool = False,
    fit_aspect: bool = True,
    template_motion: str = "affine",
    **profile_options,
) -> TrackCalibration:
    """Fit one video's focal length on feature tracks (see the module's docstring).

    Args:
        frames: (N, 3, H, W) consecutive frames in [0, 1].
        depths: (N, H, W) or (N, 1, H, W) the network's depth of every frame (any scale per
            frame), at the frames' size; invalid pixels (0 or less, not finite) start their
            points at the frame's median depth.
        initial_focal: the focal (px of these frames) to start from.
        outlier_px: observations this far off (px) after the bundle adjustment at the focal
            a first, coarse profile prefers are dropped before the full profile (at the
            initial focal, a wrong f would drop the observations that identify it); None
            keeps every one and runs the full profile alone.
        max_points, max_track_length: live tracks kept per frame, and the frames a track
            may span (:func:`track_features`'s ``max_points`` and ``max_length``).
        affine_template_px: :func:`track_features`'s (None: translation steps only).
        zoom_knots: 0 (one focal for the video) or K >= 2: a zoom, frame k's log focal
            relative to frame 0's piecewise linear between K evenly spaced knots
            (:func:`endosfm3d.calibration.zoom_profile_basis`, frame 0's knot held at zero),
            fitted in every bundle adjustment; ``focal`` is then frame 0's and
            ``focal_per_frame`` every frame's.
        fit_principal_point: also fit the principal point (one for the video) in every
            bundle adjustment, from the image centre (else held there); ``K`` holds it.
        fit_aspect: fit the aspect fy / fx too (one for the video) in every bundle
            adjustment, from square pixels; ``focal`` is then fx, ``K`` holds fy. False holds
            square pixels (the default until the benchmark's own camera, 0.5 % from square,
            was found to cost its colon videos' focal up to 3.5 %: README, "The aspect").
        template_motion: :func:`track_features`'s: ``"homography"`` follows a patch's
            perspective too; on the benchmark it was worse with square pixels and on every
            zooming video, better on five of six fixed-K videos with the aspect (README, "The
            aspect").
        profile_options: keywords of :func:`focal_profile` (``search_octaves``, ...).
    """
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be (N, 3, H, W), got {tuple(frames.shape)}")
    n, _, height, width = frames.shape
    if n < 3:
        raise ValueError(f"the track calibration needs at least 3 frames, got {n}")
    if depths.numel() != n * height * width:
        raise ValueError(
            f"depths must be (N, H, W) = {(n, height, width)} as the frames, "
            f"got {tuple(depths.shape)}"
        )
    depths = depths.reshape(n, height, width).detach().cpu().double()
    # invalid depth (0 or less, or not finite: no surface) only starts the points there; each
    # frame's median valid depth stands in, and the bundle adjustment moves them
    valid = torch.isfinite(depths) & (depths > 0)
    empty = [k for k in range(n) if not bool(valid[k].any())]
    if empty:
        raise ValueError(f"depths of frames {empty} have no valid (finite, positive) pixel")
    medians = torch.stack([depths[k][valid[k]].median() for k in range(n)])
    depths = torch.where(valid, depths, medians[:, None, None])
    if not (initial_focal > 0 and math.isfinite(initial_focal)):
        raise ValueError(f"initial_focal must be a positive number of pixels, got {initial_focal}")
    check_zoom_knots(zoom_knots, "zoom_knots", n)
    # frame 0's knot is the profile's focal: its column dropped
    zoom_basis = zoom_profile_basis(n, zoom_knots)[:, 1:].double() if zoom_knots else None
    centre = (width / 2 - 0.5, height / 2 - 0.5)  # OpenCV's pixel centres are at integers
    gray = tracking_images(frames)
    tracks = track_features(
        gray,
        max_points=max_points,
        max_length=max_track_length,
        affine_template_px=affine_template_px,
        template_motion=template_motion,
    )
    if tracks.num_tracks < MIN_TRACKS:
        raise TooFewTracks(
            f"only {tracks.num_tracks} feature tracks of 3 frames or more in {n} frames "
            f"(at least {MIN_TRACKS} needed): too little texture for the track calibration"
        )

    def profile_of(tracks: FeatureTracks, **options) -> TrackCalibration:
        return focal_profile(
            tracks,
            lambda focal: initial_geometry(tracks, depths, focal, centre),
            initial_focal,
            centre,
            zoom_basis=zoom_basis,
            fit_centre=fit_principal_point,
            fit_aspect=fit_aspect,
            **options,
        )

    num_outliers = 0
    if outlier_px is not None:
        # the observations no geometry explains, judged at the focal the tracks prefer (at the
        # initial focal a wrong f would also drop the observations that identify it)
        # a coarse profile serves (half the grid's steps per octave, no finer parabolas)
        coarse = profile_options | {
            "steps_per_octave": max(2, profile_options.get("steps_per_octave", 10) // 2),
            "refine": False,
        }
        first = profile_of(tracks, **coarse)
        fit = bundle_adjust(
            tracks,
            initial_geometry(tracks, depths, first.focal, centre),
            first.focal,
            centre,
            zoom_basis=zoom_basis,
            fit_centre=fit_principal_point,
            fit_aspect=fit_aspect,
        )
        keep = np.ones(len(tracks.track), bool)
        keep[tracks.non_references()] = (fit.errors < outlier_px).numpy()
        tracks = tracks.subset(keep)[0]
        num_outliers = int((~keep).sum())
    profile = profile_of(tracks, num_outliers=num_outliers, **profile_options)
    return replace(profile, num_frames=n)
