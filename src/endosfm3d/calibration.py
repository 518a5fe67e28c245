"""How well a video determines the focal length: the identifiability report.

Monocular video fixes the focal length only through camera rotation: under translation the
flow depends on f only through ``f * t`` (Gordon et al., "Depth from Videos in the Wild",
ICCV 2019), and even with rotation the first-order flow ``f * omega`` is absorbed by
rescaling the rotation; only the second-order term ``omega (u - c)^2 / f`` identifies f, and
a tilt of the depth map absorbs part of that. A clip of mostly forward motion therefore
leaves f undetermined, whatever method estimates it (COLMAP's reprojection error stays flat
over a wide range of fixed focals on such clips), and a focal length reported for it is a
prior, not a measurement.

:func:`focal_identifiability` measures this from a reconstruction (or from exact ground
truth): the correspondences that the depth, motion and K of frame pairs imply are re-fitted
with the focal length scaled by ``1 +- relative_change``, the motion of every pair and an
affine correction of its inverse depth (offset and tilt) free. The RMS reprojection error
that is left, in pixels, is what that focal error costs on this video: large means f is
determined, near zero means any f explains the video as well. From it,
``focal_tolerance`` is the focal error (in %) whose cost reaches ``threshold_px`` (linear in
the error for small errors), and the focal length counts as *not determined* when that
tolerance exceeds ``max_tolerance`` (%).
"""

from __future__ import annotations

import inspect
import math
import operator
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import torch
from torch import Tensor

from endosfm3d.geometry import MotionRefinement, pixel_grid
from endosfm3d.metrics import intrinsics_dict, intrinsics_parameters
from endosfm3d.models.pose import image_unit_factors

# A focal error whose re-fitted reprojection error stays below this many pixels counts as
# undetectable: a fraction of the sub-pixel precision of dense photometric matching.
DEFAULT_THRESHOLD_PX = 0.05
# focal tolerances above this (%) are reported as "not determined by this video's frame pairs"
DEFAULT_MAX_TOLERANCE = 25.0
# A calibration whose frame pairs disagree by more than this (robust standard deviation of
# their focal estimates, %) or whose search edge holds the minimum of more than this fraction
# of pairs is not a measurement. Measured on 16-frame colon videos (rotating and default
# motion, 64x80; experiments/calibration_wrong_depth.py): with exact depth the pairs spread by
# 4.5-9.6 % with at most 1 of 16 minima at the edge; with the depth distorted (depth^0.5 or
# depth^2, median kept) by 26-62 % with 2-8 at the edge and the fit 1-19 % off, while the
# curvature of the loss alone still rated f "determined to about +-6-9 %".
DEFAULT_MAX_SPREAD = 15.0
DEFAULT_MAX_EDGE_FRACTION = 0.25
# The direct alignment that can start every pair's motion (calibrate_video's refinement).
# Measured on a fixed-K benchmark checkpoint (step 228 with motion refinement in training;
# experiments/checkpoint_probe.py with and without --refine-motion), six fits from 0.65x and
# 1.25x: with it the rotating colon's fits came out +2.6 / +1.3 % (pairs spread by 14 / 11 %,
# reported determined), without it +0.3 / +0.0 % (spread 15 / 24 %, not determined); colon
# +6.9 / +3.5 % against +4.5 / +3.7 %. It makes the pairs agree more but not the focal more
# accurate, so it is off by default. (Measured before MotionRefinement's step test compared
# errors on the pixels in view before and after a step.)
MOTION_REFINEMENT = MotionRefinement(levels=(3, 2, 1, 0))
# The test-time tools' (eval, reconstruct) fraction of each pair's pixels left out of the fit
# as explained by no focal (calibrate_video(unexplained_fraction=); the function itself keeps
# every pixel unless asked). Measured on the synthetic benchmark's shipped row, seeds 0, 1 and
# 2, from 0.533 W, q = 0 against 0.3: fixed-K focal error colon 41.7 / 54.4 / 30.6 ->
# 18.9 / 28.4 / 13.0 %, abdomen 25.6 / 49.1 / 16.6 -> 19.9 / 43.9 / 11.3 %, rotating colon
# 3.9 / 4.0 / 3.5 -> 2.3 / 2.2 / 1.8 %, the zooming videos' too (README, "Pixels no focal
# explains"). The training's calibration rounds keep every pixel: there it did not help.
TEST_TIME_UNEXPLAINED_FRACTION = 0.3
# The test-time tools' fits of a video's camera: "photometric" (calibrate_video, frame pairs)
# or "tracks" (endosfm3d.track_calibration.calibrate_from_tracks, a bundle adjustment)
CALIBRATION_METHODS = ("photometric", "tracks")
# The eval's default: the tracks (reconstruct, for any video at any size, keeps the frame
# pairs: see ReconstructOptions.calibration_method). On the synthetic benchmark's shipped row
# (seeds 0 and 1, from 0.65x and 1.25x, 40 frames at 128x160) they reach the fixed-K colon to
# 0.89 %, the abdomen to 0.43 % and the rotating colon to 0.54 % (aspect fitted), and every
# zooming video to 1.9 % per frame with r >= 0.95; the frame pairs 20.1 / 24.0, 25.0 / 47.9 and
# 2.1 / 3.8 %, their zoom profile 5.4-6.3 % off with r 0.1-0.3 (README, "The aspect", "Where it
# stands"). A video with too little texture for the tracks (track_calibration.TooFewTracks)
# falls back to the frame pairs, logged
EVAL_CALIBRATION_METHOD = "tracks"


@dataclass
class IdentifiabilityReport:
    """What a focal error costs on a set of frame pairs.

    Attributes:
        relative_change: the focal error tried (0.05 = 5 %).
        residual_px: RMS reprojection error (pixels) left after re-fitting, mean of the
            ``1 + change`` and ``1 - change`` hypotheses.
        residual_px_per_pair: the same per pair.
        focal_tolerance: the focal error (%) whose re-fitted cost reaches ``threshold_px``.
        threshold_px: the detection threshold used.
        determined: ``focal_tolerance <= max_tolerance``.
        num_pairs, num_points: pairs and correspondences used.
        rotation_deg: mean rotation angle of the pairs (degrees).
        message: one line for logs and reports.
        pair_spread: after a calibration (:meth:`with_pair_fits`), the robust standard
            deviation (1.4826 x median absolute deviation, %) of the focal lengths that the
            frame pairs give one by one; NaN before.
        pairs_at_edge: of those pairs, how many have their best focal at the edge of the
            search (no minimum inside it).
        num_fitted_pairs: pairs the calibration fitted one by one (0 before).
    """

    relative_change: float
    residual_px: float
    residual_px_per_pair: list[float]
    focal_tolerance: float
    threshold_px: float
    max_tolerance: float
    determined: bool
    num_pairs: int
    num_points: int
    rotation_deg: float
    message: str
    pair_spread: float = math.nan
    pairs_at_edge: int = 0
    num_fitted_pairs: int = 0

    def with_pair_fits(
        self,
        pair_focals: Sequence[float],
        pairs_at_edge: int,
        max_spread: float = DEFAULT_MAX_SPREAD,
        max_edge_fraction: float = DEFAULT_MAX_EDGE_FRACTION,
    ) -> IdentifiabilityReport:
        """This report, checked against the focal lengths the frame pairs give one by one.

        The curvature of the loss (``focal_tolerance``) says how sharply a focal error is
        seen *if the depth and motion are right*; it cannot see a depth map that is wrong,
        which moves the minimum without flattening it. Pairs see different parts of the
        scene, so a wrong depth moves their minima apart: the calibration is a measurement
        only when the pairs agree (spread at most ``max_spread`` %) and locate their minima
        inside the search (at most ``max_edge_fraction`` at its edge).

        Args:
            pair_focals: each fitted pair's best focal (any unit: only ratios count).
            pairs_at_edge: how many of them lie at the edge of the search.
        """
        log_focals = torch.tensor([math.log(f) for f in pair_focals], dtype=torch.float64)
        if len(log_focals) == 0:
            raise ValueError("with_pair_fits needs the focal of at least one pair")
        deviation = (log_focals - log_focals.median()).abs().median()
        spread = 100.0 * 1.4826 * float(deviation)
        consistent = spread <= max_spread and pairs_at_edge <= max_edge_fraction * len(pair_focals)
        message = self.message
        if self.determined and not consistent:
            message = (
                f"focal length NOT determined: the frame pairs disagree (their focal lengths "
                f"spread by {spread:.0f} %, {pairs_at_edge} of {len(pair_focals)} at the edge "
                f"of the search; a measurement needs at most {max_spread:.0f} % and "
                f"{max_edge_fraction:.0%}), which is what a wrong depth map does, although a "
                f"{100 * self.relative_change:.0f} % focal error would be visible on this "
                f"video's geometry ({self.residual_px:.3f} px). The reported focal length is "
                "not a measurement."
            )
        elif self.determined:
            message = f"{message}; the frame pairs agree to {spread:.1f} %"
        return replace(
            self,
            determined=self.determined and consistent,
            message=message,
            pair_spread=spread,
            pairs_at_edge=int(pairs_at_edge),
            num_fitted_pairs=len(pair_focals),
        )

    @property
    def geometry_determines_focal(self) -> bool:
        """Whether the video's geometry alone fixes f (``focal_tolerance <= max_tolerance``),
        whatever the frame pairs' agreement."""
        return self.focal_tolerance <= self.max_tolerance

    def to_dict(self) -> dict:
        """JSON-ready: an infinite tolerance (nothing determined at all) becomes None."""
        values = asdict(self)
        for key in ("focal_tolerance", "rotation_deg", "pair_spread"):
            if not math.isfinite(values[key]):
                values[key] = None
        return values

    @classmethod
    def undetermined(cls, message: str) -> IdentifiabilityReport:
        """A report for geometry that cannot be measured at all (e.g. no valid depth)."""
        return cls(
            relative_change=0.05,
            residual_px=0.0,
            residual_px_per_pair=[],
            focal_tolerance=math.inf,
            threshold_px=DEFAULT_THRESHOLD_PX,
            max_tolerance=DEFAULT_MAX_TOLERANCE,
            determined=False,
            num_pairs=0,
            num_points=0,
            rotation_deg=math.nan,
            message=message,
        )


def _rotation(axis_angle: Tensor) -> Tensor:
    """Rotation matrices (P, 3, 3) of axis-angle vectors (P, 3), Rodrigues' formula."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    axis = axis_angle / angle.clamp_min(1e-12)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype).expand_as(cross)
    sin, cos = angle.sin()[..., None], angle.cos()[..., None]
    return eye + sin * cross + (1 - cos) * (cross @ cross)


def _reprojection(
    params: Tensor, rays: Tensor, inv_depth: Tensor, xy: Tensor, K_source: Tensor
) -> Tensor:
    """Source pixels (P, N, 2) of target rays (N, 3) for P sets of pose + inverse-depth
    parameters (P, 9).

    ``1 / z' = 1 / z + (d0 + b x + c y) * scale`` with ``(x, y)`` the normalised pixel offsets
    from the principal point and ``scale`` the median inverse depth.
    """
    R, t = _rotation(params[:, :3]), params[:, 3:6]
    offset = params[:, 6:7] + params[:, 7:8] * xy[:, 0] + params[:, 8:9] * xy[:, 1]
    scale = inv_depth.median()
    corrected = (inv_depth + offset * scale).clamp_min(1e-3 * scale)
    points = rays / corrected[..., None]
    camera = (points @ R.transpose(1, 2) + t[:, None]) @ K_source.T
    return camera[..., :2] / camera[..., 2:3].clamp_min(1e-9)


def _refit(
    target_px: Tensor,
    rays: Tensor,
    inv_depth: Tensor,
    xy: Tensor,
    K_source: Tensor,
    start: Tensor,
    iterations: int,
) -> float:
    """Levenberg-Marquardt over the 9 pose + inverse-depth parameters, with central
    finite-difference Jacobians (all 18 probes in one batched evaluation); returns the RMS
    residual in pixels."""
    step_size = 1e-6
    probes = torch.cat([torch.eye(9), -torch.eye(9)]).to(start) * step_size

    def residual(p: Tensor) -> Tensor:
        return (_reprojection(p, rays, inv_depth, xy, K_source) - target_px).reshape(len(p), -1)

    params = start.clone()
    damping = 1e-3
    error = residual(params[None])[0]
    cost = float(error.square().sum())
    for _ in range(iterations):
        probed = residual(params + probes)
        J = ((probed[:9] - probed[9:]) / (2 * step_size)).T
        JtJ = J.T @ J
        gradient = J.T @ error
        diagonal = torch.diag(JtJ.diagonal().clamp_min(1e-12))
        improved = False
        for _ in range(8):
            step = torch.linalg.solve(JtJ + damping * diagonal, -gradient)
            candidate = params + step
            new_error = residual(candidate[None])[0]
            new_cost = float(new_error.square().sum())
            if new_cost < cost:
                params, error, cost = candidate, new_error, new_cost
                damping = max(damping / 3, 1e-9)
                improved = True
                break
            damping *= 4
        if not improved or float(step.abs().max()) < 1e-10:
            break
    return math.sqrt(cost / max(1, error.numel() // 2))


def _axis_angle(R: Tensor) -> Tensor:
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    return rotation_matrix_to_axis_angle(R[None])[0]


def focal_identifiability(
    depths: Sequence[Tensor],
    T_source_from_target: Sequence[Tensor],
    K_target: Sequence[Tensor],
    K_source: Sequence[Tensor] | None = None,
    relative_change: float = 0.05,
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    max_tolerance: float = DEFAULT_MAX_TOLERANCE,
    points_per_pair: int = 600,
    iterations: int = 25,
) -> IdentifiabilityReport:
    """What a focal error of ``relative_change`` costs on frame pairs (see the module docs).

    Args:
        depths: per pair, the target's z-depth (H, W); 0 or less = invalid.
        T_source_from_target: per pair, (4, 4) motion.
        K_target: per pair, (3, 3) intrinsics of the target, pixels of the depth map.
        K_source: per pair, the source's intrinsics (a zooming camera); default K_target.
        relative_change: the focal error tried (both signs).
        threshold_px: the reprojection error a focal error must cause to be detectable.
        max_tolerance: focal tolerances above this (%) count as not determined.
        points_per_pair: correspondences sampled on a regular grid per pair.
        iterations: Levenberg-Marquardt iterations per fit.
    """
    if not depths or not len(depths) == len(T_source_from_target) == len(K_target):
        raise ValueError(
            f"need as many depths ({len(depths)}), motions ({len(T_source_from_target)}) and "
            f"intrinsics ({len(K_target)}) as pairs, at least one"
        )
    K_source = K_target if K_source is None else K_source
    residuals, rotations, total_points = [], [], 0
    for depth, T, K_t, K_s in zip(depths, T_source_from_target, K_target, K_source):
        depth, T, K_t, K_s = (x.detach().double().cpu() for x in (depth, T, K_t, K_s))
        height, width = depth.shape[-2:]
        stride = max(1, int(math.sqrt(height * width / points_per_pair)))
        grid = pixel_grid(height, width, dtype=torch.float64)[
            :, stride // 2 :: stride, stride // 2 :: stride
        ]
        z = depth.reshape(height, width)[stride // 2 :: stride, stride // 2 :: stride]
        rays = (torch.linalg.inv(K_t) @ grid.reshape(3, -1)).T
        points = rays * z.reshape(-1, 1)
        source_points = points @ T[:3, :3].T + T[:3, 3]
        source_px = source_points @ K_s.T
        source_px = source_px[:, :2] / source_px[:, 2:3].clamp_min(1e-9)
        keep = (
            (z.reshape(-1) > 0)
            & (source_points[:, 2] > 1e-6)
            & (source_px[:, 0] >= 0)
            & (source_px[:, 0] <= width)
            & (source_px[:, 1] >= 0)
            & (source_px[:, 1] <= height)
        )
        if int(keep.sum()) < 20:
            continue
        pixels = grid.reshape(3, -1)[:, keep]
        source_px = source_px[keep]
        inv_depth = 1.0 / z.reshape(-1)[keep]
        xy = (pixels[:2].T - intrinsics_parameters(K_t)[2:]) / width
        rotation = _axis_angle(T[:3, :3])
        rotations.append(float(rotation.norm()) * 180.0 / math.pi)
        start = torch.cat([rotation, T[:3, 3], torch.zeros(3, dtype=torch.float64)])
        pair_residual = []
        for sign in (1.0, -1.0):
            scale = torch.tensor(
                [1.0 + sign * relative_change, 1.0 + sign * relative_change, 1.0],
                dtype=torch.float64,
            )
            K_t_h, K_s_h = K_t.clone(), K_s.clone()
            K_t_h[:2, :2] *= scale[:2, None]
            K_s_h[:2, :2] *= scale[:2, None]
            rays_h = (torch.linalg.inv(K_t_h) @ pixels).T
            pair_residual.append(_refit(source_px, rays_h, inv_depth, xy, K_s_h, start, iterations))
        residuals.append(sum(pair_residual) / len(pair_residual))
        total_points += pixels.shape[1]
    if not residuals:
        raise ValueError("no frame pair has 20 valid correspondences inside both images")
    residual = sum(residuals) / len(residuals)
    tolerance = math.inf if residual <= 0 else 100.0 * relative_change * threshold_px / residual
    determined = tolerance <= max_tolerance
    rotation_deg = sum(rotations) / len(rotations)
    if determined:
        message = (
            f"focal length determined to about +-{tolerance:.1f} % by this video's frame pairs (a "
            f"{100 * relative_change:.0f} % focal error leaves {residual:.3f} px of reprojection "
            f"error after re-fitting motion and depth tilt; mean rotation {rotation_deg:.2f} deg "
            "per pair)"
        )
    else:
        message = (
            f"focal length NOT determined by this video's frame pairs: a "
            f"{100 * relative_change:.0f} % focal error leaves only {residual:.4f} px of "
            f"reprojection error after re-fitting motion and depth tilt (detectable: "
            f"{threshold_px} px; mean rotation {rotation_deg:.2f} deg per pair). The reported "
            "focal length is the prior / initial value, not a measurement: f shows only through "
            "the rotation (pitch, yaw) between the frames compared, and frames further apart "
            "than these pairs (long feature tracks, as COLMAP's) may still determine it."
        )
    return IdentifiabilityReport(
        relative_change=relative_change,
        residual_px=residual,
        residual_px_per_pair=residuals,
        focal_tolerance=tolerance,
        threshold_px=threshold_px,
        max_tolerance=max_tolerance,
        determined=determined,
        num_pairs=len(residuals),
        num_points=total_points,
        rotation_deg=rotation_deg,
        message=message,
    )


@dataclass
class VideoCalibration:
    """The camera of one video, fitted at test time with the networks frozen.

    Attributes:
        K: (3, 3) the fitted intrinsics of a frame without zoom (pixels of the frames given).
        focal_per_frame: (N,) fitted focal length fx of every frame (the zoom head's
            relative zoom integrated along the video, with ``zoom_knots`` corrected, times
            the fitted focal), pixels.
        initial_focal: fx at the start of the fit, pixels.
        loss_first, loss_last: photometric loss before and after the fit.
        steps: Adam steps taken.
        profile: (f / W, photometric loss) of the profile search, motion re-fitted at each.
        identifiability: the report for the fitted geometry (see :func:`focal_identifiability`),
            checked against the pairs' own focal lengths
            (:meth:`IdentifiabilityReport.with_pair_fits`).
        pair_focals: the best focal length (pixels) of every fitted pair on its own, from the
            profile search.
        pair_gaps: the frame gap of each of those pairs.
        depth_contrast: with ``fit_depth_contrast``, the exponent fitted on the depth about
            its median (1: the network's depth as it is; 2: its log contrast doubled); 1.0
            without.
        unexplained_fraction: the fraction of each pair's pixels left out of the fit as
            explained by no focal (0: every pixel), recorded with the result because it moves
            the focal.
        pass_focals: the focal length (pixels) each pass of the fit ended at (``passes`` of
            :func:`calibrate_video`; one entry for one pass): the last is ``K``'s.
    """

    K: Tensor
    focal_per_frame: Tensor
    initial_focal: float
    loss_first: float
    loss_last: float
    steps: int
    identifiability: IdentifiabilityReport
    profile: list[tuple[float, float]]
    pair_focals: list[float]
    pair_gaps: list[int] = field(default_factory=list)
    depth_contrast: float = 1.0
    unexplained_fraction: float = 0.0
    pass_focals: list[float] = field(default_factory=list)

    @property
    def determined(self) -> bool:
        """The identifiability report's verdict: whether the fit is a measurement."""
        return self.identifiability.determined

    def to_dict(self) -> dict:
        return {
            "method": "photometric (frame pairs)",
            "K": intrinsics_dict(self.K),
            "focal_per_frame": [float(f) for f in self.focal_per_frame],
            "initial_focal": self.initial_focal,
            "loss_first": self.loss_first,
            "loss_last": self.loss_last,
            "steps": self.steps,
            "profile": [list(p) for p in self.profile],
            "pair_focals": list(self.pair_focals),
            "pair_gaps": list(self.pair_gaps),
            "depth_contrast": self.depth_contrast,
            "unexplained_fraction": self.unexplained_fraction,
            "pass_focals": list(self.pass_focals),
            "identifiability": self.identifiability.to_dict(),
        }


@torch.no_grad()
def frame_depths(model, frames: Tensor, batch_size: int) -> Tensor:
    """(N, 1, H, W) the depth network's depth of every frame (N, 3, H, W), ``batch_size``
    frames per call."""
    return torch.cat(
        [
            model.predict_depth(frames[i : i + batch_size])[1][0]
            for i in range(0, len(frames), batch_size)
        ]
    )


@torch.no_grad()
def _frozen_predictions(
    model, frames: Tensor, pairs: list[tuple[int, int]], K: Tensor, batch_size: int
):
    """Depth of every frame, and the motion (at K) and relative zoom of every pair."""
    depths = frame_depths(model, frames, batch_size)
    axis_angles, translations, zooms = [], [], []
    width = frames.shape[-1]
    for start in range(0, len(pairs), batch_size):
        chunk = pairs[start : start + batch_size]
        first = model.net_input(frames[[a for a, _ in chunk]])
        second = model.net_input(frames[[b for _, b in chunk]])
        out = model.pose(first, second)
        axis_angle, translation = out.axis_angle, out.translation
        if getattr(model.pose, "motion_in_image_units", False):
            axis_angle, translation = model.pose.metric_motion(
                axis_angle, translation, K.expand(len(chunk), 3, 3), width
            )
        axis_angles.append(axis_angle)
        translations.append(translation)
        zooms.append(out.log_zoom if out.log_zoom is not None else torch.zeros(len(chunk)))
    return depths, torch.cat(axis_angles), torch.cat(translations), torch.cat(zooms)


def chain_motions(consecutive: Tensor, pairs: Sequence[tuple[int, int]]) -> Tensor:
    """The motion (P, 4, 4) of each pair (a, b), a < b, as the product of the consecutive ones.

    Args:
        consecutive: (N - 1, 4, 4), ``consecutive[k]`` maps points from frame k's camera into
            frame k + 1's (``T_source_from_target`` of the pair (k, k + 1)).
        pairs: (a, b) frame pairs, ``0 <= a < b <= N - 1``.
    """
    chained = []
    for a, b in pairs:
        if not 0 <= a < b <= len(consecutive):
            raise ValueError(f"pair ({a}, {b}) is not a < b within {len(consecutive) + 1} frames")
        T = consecutive[a]
        for k in range(a + 1, b):
            T = consecutive[k] @ T
        chained.append(T)
    return torch.stack(chained)


def frame_zoom(num_frames: int, pairs: list[tuple[int, int]], log_zoom: Tensor) -> Tensor:
    """Per-frame log zoom (N,) integrated from the consecutive pairs' relative zoom, mean 0.

    Args:
        pairs: (a, b) frame pairs; those with ``b == a + 1`` are integrated.
        log_zoom: (P,) ``log(f_b / f_a)`` of every pair.
    """
    steps = torch.zeros(num_frames, dtype=log_zoom.dtype)
    for (a, b), z in zip(pairs, log_zoom):
        if b == a + 1:
            steps[b] = z
    profile = torch.cumsum(steps, 0)
    return profile - profile.mean()


def parse_gaps(gaps, key: str) -> list[int] | None:
    """``gaps`` of :func:`calibrate_video` as an option gives them: None (the model's frame
    gaps) or a list of frame gaps, each an integer of at least 1; returned sorted, each once.

    Raises:
        ValueError: naming ``key``, the option the value came from.
    """
    if gaps is None:
        return None
    problem = (
        f"{key}={gaps!r}; expected null (the model's frame gaps) or a list of frame gaps, "
        "each an integer of at least 1"
    )
    if isinstance(gaps, (str, bytes)) or not hasattr(gaps, "__iter__"):
        raise ValueError(problem)
    values = []
    for gap in gaps:
        try:
            value = operator.index(gap) if not isinstance(gap, bool) else 0
        except TypeError:
            raise ValueError(problem) from None
        if value < 1:
            raise ValueError(problem)
        values.append(value)
    if not values:
        raise ValueError(problem)
    return sorted(set(values))


def check_unexplained_fraction(fraction, key: str) -> float:
    """``fraction`` as a float in [0, 1), else a ValueError naming ``key``."""
    number = isinstance(fraction, (int, float)) and not isinstance(fraction, bool)
    if not (number and 0.0 <= fraction < 1.0):
        raise ValueError(f"{key}={fraction!r}: expected a number in [0, 1)")
    return float(fraction)


def check_passes(passes, key: str) -> int:
    """``passes`` of :func:`calibrate_video` as an option gives it: an integer of at least 1."""
    if isinstance(passes, bool) or not isinstance(passes, int) or passes < 1:
        raise ValueError(f"{key}={passes!r}; expected an integer of at least 1 (passes of the fit)")
    return passes


def check_flag(value, key: str) -> bool:
    """A true / false option of the calibration (``refine_motion``, ...), refused with its
    ``key`` named when it is anything else (a string "false" would otherwise be true)."""
    if not isinstance(value, bool):
        raise ValueError(f"{key}={value!r}; expected true or false")
    return value


def explained_pixels(floor: Tensor, mask: Tensor, fraction: float) -> Tensor:
    """Per pair (the first dimension), its pixels in view (``mask`` > 0) but for the
    ``fraction`` of them whose ``floor`` is highest, as a mask of ``mask``'s dtype and shape.

    ``floor`` is each pixel's lowest photometric error over a focal search: a pixel whose
    error stays high at every focal is one no focal explains (a wrong depth, an occlusion, a
    moving instrument), and leaving it out keeps it from pulling the fit.
    """
    keep = torch.zeros_like(mask)
    for i in range(len(mask)):
        inside = mask[i] > 0
        if not bool(inside.any()):
            continue
        limit = torch.quantile(floor[i][inside].float(), 1.0 - fraction)
        keep[i] = ((floor[i] <= limit) & inside).to(mask.dtype)
    return keep


def check_zoom_knots(zoom_knots: int, key: str, num_frames: int | None = None) -> None:
    """``zoom_knots`` of :func:`calibrate_video`: 0 or at least 2 (and, where the video is
    known, at most its ``num_frames``).

    Raises:
        ValueError: naming ``key``, the option the value came from.
    """
    too_many = num_frames is not None and zoom_knots > num_frames
    if zoom_knots == 1 or zoom_knots < 0 or too_many:
        video = "" if num_frames is None else f" and at most the video's {num_frames} frames"
        raise ValueError(
            f"{key}={zoom_knots}; expected 0 (no profile fit) or at least 2 knots{video}"
        )


def radial_depth(depth: Tensor) -> Tensor:
    """(B,) per depth map (B, 1, H, W), the forward translation that, divided by the depth,
    best matches a unit relative zoom's flow in the least-squares sense: the radial flow of a
    zoom d is d (u - c) and of a forward translation t_z about (u - c) t_z / Z, so t_z = d Z*
    with ``Z* = sum(rho^2 / Z) / sum(rho^2 / Z^2)`` over the pixels with depth (rho: the
    distance to the image centre). The depth itself where it is constant."""
    height, width = depth.shape[-2:]
    pixels = pixel_grid(height, width, device=depth.device, dtype=depth.dtype)
    rho2 = (pixels[0] - width / 2) ** 2 + (pixels[1] - height / 2) ** 2
    valid = depth > 0
    inverse = torch.where(valid, depth.clamp_min(1e-12).reciprocal(), torch.zeros_like(depth))
    return (rho2 * inverse).sum((1, 2, 3)) / (rho2 * inverse**2).sum((1, 2, 3)).clamp_min(1e-12)


def zoom_compensated_translation(
    translation: Tensor, relative_log_zoom: Tensor, radial_depths: Tensor
) -> Tensor:
    """(B, 3) ``translation`` with ``t_z`` moved by ``relative_log_zoom`` (B,), the source's
    log(f_source / f_target), times ``radial_depths`` (B,), the :func:`radial_depth` of the
    target's depth: with it, that zoom and the translation move the source pixels as no zoom
    and the plain translation do, to first order."""
    forward = relative_log_zoom * radial_depths
    return translation + torch.stack([torch.zeros_like(forward)] * 2 + [forward], -1)


def zoom_profile_basis(num_frames: int, num_knots: int) -> Tensor:
    """(N, K) piecewise-linear interpolation from K evenly spaced knots (the first at frame
    0, the last at frame N - 1) to every frame: each row sums to 1. K = 0: (N, 0)."""
    basis = torch.zeros(num_frames, num_knots)
    if num_knots == 0:
        return basis
    position = torch.arange(num_frames, dtype=torch.float64) * (num_knots - 1) / (num_frames - 1)
    left = position.floor().long().clamp(max=num_knots - 2)
    weight = (position - left).float()
    rows = torch.arange(num_frames)
    basis[rows, left] = 1 - weight
    basis[rows, left + 1] = weight
    return basis


def profile_minima(log_focals: Tensor, losses: Tensor) -> tuple[Tensor, Tensor]:
    """Where each profile of a focal search has its minimum.

    Args:
        log_focals: (S,) the searched log focal lengths, increasing.
        losses: (S, P) the loss of each of P profiles (frame pairs) at each focal.

    Returns:
        (P,) log focal of each minimum (a parabola through the lowest point and its two
        neighbours, so between grid points), and (P,) whether the lowest point is the first
        or last of the search: a minimum at the edge is not located by the search.
    """
    lowest = losses.argmin(0)
    at_edge = (lowest == 0) | (lowest == len(log_focals) - 1)
    middle = lowest.clamp(1, len(log_focals) - 2)
    columns = torch.arange(losses.shape[1])
    x0, x1, x2 = (log_focals[middle + k] for k in (-1, 0, 1))
    y0, y1, y2 = (losses[middle + k, columns] for k in (-1, 0, 1))
    # vertex of the parabola through (x0, y0), (x1, y1), (x2, y2)
    numerator = (x1 - x0) ** 2 * (y1 - y2) - (x1 - x2) ** 2 * (y1 - y0)
    denominator = (x1 - x0) * (y1 - y2) - (x1 - x2) * (y1 - y0)
    curved = denominator.abs() > 1e-12
    vertex = x1 - 0.5 * numerator / torch.where(curved, denominator, torch.ones_like(x1))
    vertex = torch.where(curved, vertex.clamp(x0, x2), x1)
    return torch.where(at_edge, log_focals[lowest], vertex), at_edge


def starting_focal(model, choice: str | float, key: str) -> float:
    """f / W where a test-time calibration of ``model``'s learnable camera starts.

    Args:
        model: a model with a learnable camera (``model.intrinsics=global``).
        choice: "learned" (the mean of the model's cameras, its prior for an unseen camera),
            "prior" (the training's initial focal) or f / W.
        key: the option ``choice`` came from, named in the error.
    """
    if choice == "learned":
        return float(model.camera.log_focal.detach().mean().exp())
    if choice == "prior":
        return float(model.camera.initial_focal)
    try:
        return float(choice)
    except (TypeError, ValueError):
        raise ValueError(f"{key}={choice!r}: expected 'learned', 'prior' or f / W") from None


def calibrate_video(
    model,
    frames: Tensor,
    initial_focal: float,
    gaps: Sequence[int] | None = None,
    motion_steps: int = 40,
    search: Sequence[float] = tuple(2.0 ** (k / 4) for k in range(-4, 5)),
    search_steps: int = 10,
    steps: int = 60,
    lr: float = 1e-2,
    motion_lr: float = 2e-3,
    max_pairs: int = 32,
    batch_size: int = 8,
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    max_tolerance: float = DEFAULT_MAX_TOLERANCE,
    max_spread: float = DEFAULT_MAX_SPREAD,
    max_edge_fraction: float = DEFAULT_MAX_EDGE_FRACTION,
    refinement: MotionRefinement | None = None,
    zoom_knots: int = 0,
    fit_depth_contrast: bool = False,
    compose_motion: bool = False,
    unexplained_fraction: float = 0.0,
    zoom_flow_compensation: bool = False,
    passes: int = 1,
) -> VideoCalibration:
    """Fit the focal length of one video with the model's networks frozen.

    The depth of every frame, the motion of the frame pairs (at the initial K) and the
    relative zoom come from the networks once. The motion is then held in image units (so a
    change of f keeps the first-order flow, see ``PoseIntrinsicsNet``) and re-fitted per pair,
    so that the focal length is judged with each pair's best motion rather than the pose
    net's (whose errors would otherwise pass into f):

    0. with ``refinement``, every pair's motion is first refined by direct alignment at the
       initial focal (:class:`~endosfm3d.geometry.MotionRefinement`, coarse to fine), for a
       pose net whose motion is outside the basin of the Adam steps below (see
       :data:`MOTION_REFINEMENT` for what it measured);
    1. ``motion_steps`` Adam steps on every pair's motion at the initial focal, at half
       resolution;
    2. a profile search at half resolution: for each focal in ``initial_focal * search``
       the motion is re-fitted for ``search_steps`` steps and the photometric loss recorded;
       the best focal is kept;
    3. ``steps`` joint Adam steps on the log focal and the motion at full resolution (with
       ``zoom_knots``, and on a correction of the zoom profile).

    Square pixels and the image centre as principal point are assumed. A zooming video's
    per-frame focal is the fitted one times the relative zoom integrated along the video
    (:func:`frame_zoom`): the pose net's zoom head's, or none without one. With
    ``zoom_knots`` = K >= 2 a correction of that profile is fitted in stage 3 as well:
    piecewise linear in the frame index between K evenly spaced knots, its mean over the
    frames held at 0 (the mean is the fitted focal's), for a zoom head that did not learn
    the zoom.

    The identifiability report (:func:`focal_identifiability`, at the fitted depth and
    motion) is computed on a dozen of the narrowest pairs (gap ``min(gaps)``), spread over
    the video, and completed with the spread of every fitted pair's own best focal.

    Args:
        model: a trained :class:`~endosfm3d.lit_module.SfMLitModule` (eval mode).
        frames: (N, 3, H, W) the video's frames at the model's input size, in [0, 1].
        initial_focal: f / W to start from (a field-of-view prior, or the model's camera).
        gaps: frame gaps of the pairs (default: those of the model's ``frame_ids``).
        motion_steps, search, search_steps, steps: the three stages above.
        lr, motion_lr: Adam learning rates of the log focal (and of the depth's contrast)
            and of the image-unit motion.
        max_pairs: at most this many pairs, spread evenly over the video, enter the fit.
        batch_size: frames per network call.
        threshold_px, max_tolerance: see :func:`focal_identifiability`.
        max_spread, max_edge_fraction: see :meth:`IdentifiabilityReport.with_pair_fits`;
            the profile search gives every pair's own best focal as well.
        refinement: the direct alignment of stage 0 (e.g. :data:`MOTION_REFINEMENT`); None
            (default) starts from the pose net's motion.
        zoom_knots: 0 (default: the zoom profile as the networks give it) or the number of
            knots of the fitted profile correction.
        fit_depth_contrast: fit, with the motion in stages 1-3 (learning rate ``lr``), one
            exponent ``c`` for the video that turns each depth map into
            ``median * (depth / median) ** c``: for a depth net whose depth is compressed or
            exaggerated about the right median, which biases f. It undoes depth^0.5 and
            depth^2 on exact synthetic geometry, but not the benchmark's trained depth, whose
            error is not one of contrast (README, "A depth with the wrong contrast"), so it is
            off by default. Only the fit uses it: the depth the model predicts is unchanged.
        compose_motion: start the motion of a pair wider than one frame from the product of
            the consecutive pairs' motions between its frames (:func:`chain_motions`) rather
            than from the pose net's own prediction for the pair (a pose net trained on
            consecutive frames, ``frame_ids`` of +-1, never saw a wider one; README, "Gap 3
            from chained motion"). Off by default.
        unexplained_fraction: after the profile search, leave out of the fit, per pair, this
            fraction of its pixels: those whose photometric error stays highest at every
            focal of the search (their error at their own best focal, :func:`explained_pixels`),
            which no focal explains, as a wrong depth or an occlusion does. The profile and
            the pairs' own best focals are re-scored without them before the best focal is
            picked, and stage 3 fits without them; the report's reprojection residual is
            geometric and unchanged. 0 (default) keeps every pixel in view (README, "Pixels
            no focal explains").
        zoom_flow_compensation: with ``zoom_knots`` (needed), move each pair's forward
            translation with the profile's correction between its frames, by the relative
            zoom times the pair's :func:`radial_depth`, so that the correction keeps the
            first-order flow (the knots' counterpart of motion in image units). A
            reparametrisation with the same minima that lets the fit take a zoom out of the
            forward motion a pose net put it in (with exact depth; tested). Off by default:
            on the benchmark's trained models it did not bring the profile closer (README,
            "The zoom profile: the forward motion took it").
        passes: run the whole fit this many times, each pass from the focal the one before
            ended at (its motion re-fitted there, its search centred there), so that the result
            no longer depends on where the first pass started: a flat valley of the loss
            stops one pass short of its minimum, on the side it came from. The result is the
            last pass's (``initial_focal`` and ``loss_first`` the first's, ``steps`` summed,
            every pass's focal in ``pass_focals``). 1 (default): one pass (README, "A second
            pass: the fit no longer depends on its start").
    """
    passes = check_passes(passes, "passes")
    if passes > 1:
        # every argument but the start and the pass count, as this call was given them
        options = {k: v for k, v in locals().items() if k in _FIT_OPTIONS}
        fits = []
        focal = initial_focal
        for _ in range(passes):
            fits.append(calibrate_video(model, frames, focal, **options))
            focal = float(intrinsics_parameters(fits[-1].K)[0]) / frames.shape[-1]
        return replace(
            fits[-1],
            initial_focal=fits[0].initial_focal,
            loss_first=fits[0].loss_first,
            steps=sum(fit.steps for fit in fits),
            pass_focals=[float(intrinsics_parameters(fit.K)[0]) for fit in fits],
        )
    import torch.nn.functional as F
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    from endosfm3d.geometry import make_intrinsics, pose_from_axis_angle, warp_image
    from endosfm3d.lit_module import zoom_intrinsics
    from endosfm3d.losses import masked_mean, photometric_error

    n, _, height, width = frames.shape
    gaps = parse_gaps(gaps, "gaps")
    gaps = sorted({abs(o) for o in model.frame_ids if o != 0}) if gaps is None else gaps
    consecutive = [(a, a + 1) for a in range(n - 1)]
    fitted = [(a, a + g) for g in gaps for a in range(n - g)]
    if max(gaps) >= n:
        raise ValueError(f"the video has {n} frames: too few for frame pairs at gaps {gaps}")
    check_zoom_knots(zoom_knots, "zoom_knots", n)
    unexplained_fraction = check_unexplained_fraction(unexplained_fraction, "unexplained_fraction")
    if check_flag(zoom_flow_compensation, "zoom_flow_compensation") and zoom_knots == 0:
        raise ValueError("zoom_flow_compensation=True needs a zoom profile: zoom_knots >= 2")
    if len(fitted) > max_pairs:
        picks = torch.linspace(0, len(fitted) - 1, max_pairs).round().long().unique().tolist()
        fitted = [fitted[k] for k in picks]
    device = frames.device
    ssim_alpha = model.objective.ssim_alpha

    def K_of(log_focal: Tensor, scale: float = 1.0) -> Tensor:
        f = log_focal.exp() * width * scale
        return make_intrinsics(
            f,
            f,
            torch.tensor(width * scale / 2, device=device),
            torch.tensor(height * scale / 2, device=device),
        )

    K_start = K_of(torch.tensor(math.log(initial_focal), device=device))
    # the relative zoom of consecutive pairs gives the per-frame zoom profile
    # with compose_motion the wide pairs' motion comes from the consecutive pairs' alone
    predicted = consecutive + ([] if compose_motion else fitted)
    depths, axis_angle, translation, log_zoom = _frozen_predictions(
        model, frames, predicted, K_start, batch_size
    )
    head_zoom = frame_zoom(n, consecutive, log_zoom[: len(consecutive)].cpu()).to(device)
    knots = torch.zeros(zoom_knots, device=device, requires_grad=True)
    hats = zoom_profile_basis(n, zoom_knots).to(device)

    def frame_log_zoom() -> Tensor:
        """(N,) the per-frame log zoom about the fitted focal: the head's, corrected."""
        if zoom_knots == 0:
            return head_zoom
        correction = hats @ knots
        return head_zoom + correction - correction.mean()

    if compose_motion:
        # a pair wider than the pose net's training gap starts from the product of the
        # consecutive pairs' motions between its frames
        composed = chain_motions(pose_from_axis_angle(axis_angle, translation), fitted)
        axis_angle, translation = (
            rotation_matrix_to_axis_angle(composed[:, :3, :3]),
            composed[:, :3, 3],
        )
    else:
        axis_angle, translation = axis_angle[len(consecutive) :], translation[len(consecutive) :]
    first = torch.tensor([a for a, _ in fitted], device=device)
    second = torch.tensor([b for _, b in fitted], device=device)
    # every pair warps its later frame into the earlier one (the earlier is the target)
    target_zoom, source_zoom = head_zoom[first], head_zoom[second]
    if refinement is not None:
        K_pairs = K_start.expand(len(fitted), 3, 3)
        T = refinement(
            frames[first],
            frames[second],
            depths[first],
            pose_from_axis_angle(axis_angle, translation),
            zoom_intrinsics(K_pairs, target_zoom),
            zoom_intrinsics(K_pairs, source_zoom),
        )
        axis_angle, translation = rotation_matrix_to_axis_angle(T[:, :3, :3]), T[:, :3, 3]
    # image-unit motion relative to the starting focal (a ratio: the same at every resolution)
    start_focal = intrinsics_parameters(K_start)[0].expand(len(fitted))
    start_scale = image_unit_factors(K_start.expand(len(fitted), 3, 3), start_focal)
    rot = (axis_angle / start_scale[0]).detach().clone().requires_grad_(True)
    trans = (translation / start_scale[1]).detach().clone().requires_grad_(True)
    levels = {
        1.0: (frames[first], frames[second], depths[first]),
        0.5: tuple(
            F.interpolate(x, scale_factor=0.5, mode=mode)
            for x, mode in (
                (frames[first], "area"),
                (frames[second], "area"),
                (depths[first], "nearest"),
            )
        ),
    }

    if zoom_flow_compensation:
        # A change d of a pair's relative zoom log(f_source / f_target) scales the source image
        # about the centre as a forward translation of d times the depth does (to first
        # order, (u - c)(1 + d)(1 - t_z / Z)). So t_z moves with the profile's correction, by
        # d times the pair's radial depth (the depth in the least-squares sense of that
        # radial flow): a move of the knots at fixed motion keeps the first-order flow, and
        # their gradient carries only what tells a zoom from a forward motion, the depth's
        # variation. Of the depth as the networks give it, also with fit_depth_contrast: any
        # fixed value per pair is a reparametrisation with the same minima.
        radial_depths = radial_depth(depths[first])

    def geometry(log_focal: Tensor, scale: float) -> tuple[Tensor, Tensor, Tensor]:
        K = K_of(log_focal, scale).expand(len(fitted), 3, 3)
        zoom = frame_log_zoom()
        K_t, K_s = zoom_intrinsics(K, zoom[first]), zoom_intrinsics(K, zoom[second])
        r_scale, t_scale = image_unit_factors(K_t, start_focal * scale)
        translation = trans * t_scale
        if zoom_flow_compensation:
            correction = zoom - head_zoom
            translation = zoom_compensated_translation(
                translation, correction[second] - correction[first], radial_depths
            )
        return pose_from_axis_angle(rot * r_scale, translation), K_t, K_s

    masks: dict[float, Tensor] = {}
    # fit_depth_contrast: every target depth becomes median * (depth / median) ** contrast,
    # one contrast for the video, each depth map's median (full resolution, the same at both
    # levels: the scale the motion is fitted at) kept
    log_contrast = torch.zeros((), device=device, requires_grad=fit_depth_contrast)
    if fit_depth_contrast:
        medians = torch.stack(
            [d[d > 0].median() if bool((d > 0).any()) else d.new_ones(()) for d in levels[1.0][2]]
        ).view(-1, 1, 1, 1)

    def contrasted(depth: Tensor) -> Tensor:
        if not fit_depth_contrast:
            return depth
        exponent = log_contrast.exp()
        return torch.where(
            depth > 0, medians * (depth.clamp_min(1e-6) / medians) ** exponent, depth
        )

    def error_at(log_focal: Tensor, scale: float) -> Tensor:
        target, source, depth = levels[scale]
        depth = contrasted(depth)
        T, K_t, K_s = geometry(log_focal, scale)
        warped, _ = warp_image(source, depth, T, K_t, K_s)
        return photometric_error(warped, target, ssim_alpha)

    def loss_at(log_focal: Tensor, scale: float = 1.0) -> Tensor:
        return masked_mean(error_at(log_focal, scale), masks[scale])

    # One mask per level for the whole fit: the pixels that stay inside the source at every
    # focal of the search. A mask that followed the focal would let the fit leave out the
    # hardest (peripheral) pixels by moving f, which biases it (towards short focals, whose
    # larger quadratic flow pushes more of the periphery out of view).
    with torch.no_grad():
        for scale, (_, source, depth) in levels.items():
            common = (depth > 0).to(frames.dtype)
            for factor in (min(search), 1.0, max(search)):
                T, K_t, K_s = geometry(
                    torch.tensor(math.log(initial_focal * factor), device=device), scale
                )
                common = common * warp_image(source, depth, T, K_t, K_s)[1]
            masks[scale] = common

    def descend(
        parameters: list, log_focal: Tensor, count: int, scale: float
    ) -> tuple[float, Tensor, Tensor]:
        """``count`` Adam steps; the loss after them, overall and per pair, and the error
        map (one warp)."""
        optimizer = torch.optim.Adam(parameters)
        for _ in range(count):
            loss = loss_at(log_focal, scale)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            error = error_at(log_focal, scale)
            per_pair = masked_mean(error, masks[scale], dim=(1, 2, 3))
            return float(masked_mean(error, masks[scale])), per_pair.cpu(), error

    def drop_unexplained(floor: Tensor) -> None:
        """Remove from both levels' masks the pixels :func:`explained_pixels` leaves out of
        the half-resolution error ``floor``."""
        keep = explained_pixels(floor, masks[0.5], unexplained_fraction)
        masks[0.5] = masks[0.5] * keep
        full = F.interpolate(keep, size=masks[1.0].shape[-2:], mode="nearest")
        masks[1.0] = masks[1.0] * full

    # what is fitted at a fixed focal: the motion, and the depth's contrast when asked
    nuisance = [rot, trans, log_contrast]

    def nuisance_groups() -> list:
        contrast = [{"params": [log_contrast], "lr": lr}] if fit_depth_contrast else []
        return [{"params": [rot, trans], "lr": motion_lr}, *contrast]

    def snapshot() -> list[Tensor]:
        return [x.detach().clone() for x in nuisance]

    def restore(state: list[Tensor]) -> None:
        with torch.no_grad():
            for x, value in zip(nuisance, state):
                x.copy_(value)

    start = torch.tensor(math.log(initial_focal), device=device)
    with torch.no_grad():
        loss_first = float(loss_at(start))
    descend(nuisance_groups(), start, motion_steps, 0.5)
    fitted_at_start = snapshot()
    profile, pair_profiles, error_maps = [], [], []
    for factor in search:
        restore(fitted_at_start)
        candidate = torch.tensor(math.log(initial_focal * factor), device=device)
        value, per_pair, error = descend(nuisance_groups(), candidate, search_steps, 0.5)
        profile.append((value, float(candidate), snapshot()))
        pair_profiles.append(per_pair)
        error_maps.append(error)
    if unexplained_fraction > 0:
        # leave out of every later stage, per pair, the pixels that no focal of the search
        # explains (highest error at their best focal): a wrong depth or an occlusion
        # (re-scored from the search's own error maps: only the mask changed)
        drop_unexplained(torch.stack(error_maps).amin(0))
        for k, ((_, log_f, state), error) in enumerate(zip(profile, error_maps, strict=True)):
            pair_profiles[k] = masked_mean(error, masks[0.5], dim=(1, 2, 3)).cpu()
            profile[k] = (float(masked_mean(error, masks[0.5])), log_f, state)
    del error_maps
    _, best, best_state = min(profile, key=lambda entry: entry[0])
    order = sorted(range(len(profile)), key=lambda k: profile[k][1])
    pair_log_focal, pair_at_edge = profile_minima(
        torch.tensor([profile[k][1] for k in order], dtype=torch.float64),
        torch.stack([pair_profiles[k] for k in order]).double(),
    )
    restore(best_state)
    log_focal = torch.tensor(best, device=device, requires_grad=True)
    loss_last, _, _ = descend(
        [{"params": [log_focal, knots], "lr": lr}, *nuisance_groups()], log_focal, steps, 1.0
    )
    with torch.no_grad():
        T, K_t, K_s = geometry(log_focal, 1.0)
        K = K_of(log_focal)
        fitted_depth = contrasted(levels[1.0][2])
    # The report is computed on the narrowest pairs. A wider gap's loss is sharper in f, but
    # a learned depth's error grows with the gap as well, which that curvature cannot see:
    # computed on the widest pairs (gaps 1 and 3, chained motion), the tolerance covered the
    # focal error on 17 of the benchmark's 36 test videos, against 35 of 36 at gap 1 alone
    # (README, "Gap 3 from chained motion").
    narrowest = [i for i, (a, b) in enumerate(fitted) if b - a == min(gaps)]
    # a dozen pairs spread over the video measure it as well as all of them, much faster
    chosen = [
        narrowest[round(k)]
        for k in torch.linspace(0, len(narrowest) - 1, min(12, len(narrowest))).tolist()
    ]
    report = focal_identifiability(
        [fitted_depth[i, 0] for i in chosen],
        [T[i] for i in chosen],
        [K_t[i] for i in chosen],
        [K_s[i] for i in chosen],
        threshold_px=threshold_px,
        max_tolerance=max_tolerance,
    ).with_pair_fits(
        pair_log_focal.exp().tolist(),
        int(pair_at_edge.sum()),
        max_spread=max_spread,
        max_edge_fraction=max_edge_fraction,
    )
    return VideoCalibration(
        K=K.cpu(),
        focal_per_frame=(intrinsics_parameters(K)[0] * frame_log_zoom().detach().exp()).cpu(),
        initial_focal=initial_focal * width,
        loss_first=loss_first,
        loss_last=loss_last,
        steps=motion_steps + len(search) * search_steps + steps,
        identifiability=report,
        profile=[(math.exp(c), value) for value, c, _ in profile],
        pair_focals=(pair_log_focal.exp() * width).tolist(),
        pair_gaps=[b - a for a, b in fitted],
        depth_contrast=float(log_contrast.detach().exp()),
        unexplained_fraction=unexplained_fraction,
        pass_focals=[float(intrinsics_parameters(K)[0])],
    )


# what calibrate_video passes on to each of its passes (all its arguments but these three)
_FIT_OPTIONS = frozenset(inspect.signature(calibrate_video).parameters) - {
    "model",
    "frames",
    "initial_focal",
    "passes",
}
