"""SfMLitModule: wires depth, pose-intrinsics and flow nets -> geometry -> objective -> logging.

One training step (AF-SfMLearner's alternating scheme when a flow model is present):

1. *flow step*: the optical-flow ("position") net registers each source onto the target;
   its photometric (against the detached refined target) and smoothness losses update the
   flow optimiser only.
2. *main step*: depth, pose(-intrinsics) and the appearance-flow ("transform") net against
   the refined target, with the transform constraint (L_ax) and residual smoothness (L_rs).

Both steps come from one forward pass: the transform net sees the registration detached,
so the two objectives share no parameter and AF-SfMLearner's second forward pass would
only recompute the same tensors.

Without a flow model (``model/flow=none``) only the main step runs, Monodepth2-style.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.geometry import (
    MAX_DEPTH,
    MIN_DEPTH,
    disp_to_depth,
    pose_from_axis_angle,
    pyramid_level,
    relative_pose,
    warp_image,
)
from endosfm3d.geometry.direct_alignment import MotionRefinement
from endosfm3d.losses import (
    MotionDistillation,
    Objective,
    PhotometricReprojection,
    masked_mean,
    photometric_error,
)
from endosfm3d.metrics.intrinsics import INTRINSICS_COLUMNS, intrinsics_parameters
from endosfm3d.models.flow import AppearanceFlowOutput

# the translation lengths (factors of the refined one) that fit_translation_length tries
TRANSLATION_LENGTH_FACTORS = (0.8, 0.9, 1.0, 1.1, 1.25)


def fit_translation_length(
    target: Tensor,
    source: Tensor,
    depth: Tensor,
    T: Tensor,
    K_target: Tensor,
    K_source: Tensor,
    alpha: float = 0.85,
) -> Tensor:
    """``T`` (B, 4, 4) with its translation scaled, per sample, by the length that minimises
    the pair's photometric error (SSIM + L1 with ``alpha``) at ``depth``.

    Each :data:`TRANSLATION_LENGTH_FACTORS` is scored by the mean error over the pixels in
    view at all of them; the best one's neighbours give a parabola in the log factor whose
    vertex is taken (the best grid factor at the ends of the grid). The depth and the
    direction of motion stay as they are: only d(error)/d(length) is brought to 0, and with
    it d(error)/d(depth scale), its negative (a longer translation is a smaller depth).
    """
    factors = torch.tensor(TRANSLATION_LENGTH_FACTORS, dtype=T.dtype, device=T.device)
    errors, in_view = [], torch.ones_like(depth, dtype=torch.bool)
    with torch.no_grad():
        for factor in factors:
            trial = T.clone()
            trial[:, :3, 3] = trial[:, :3, 3] * factor
            warped, valid = warp_image(source, depth, trial, K_target, K_source)
            errors.append(photometric_error(warped, target, alpha))
            in_view &= valid > 0
        weight = in_view.float()
        mean = torch.stack(
            [masked_mean(e, weight, dim=(1, 2, 3)) for e in errors], 1
        )  # (B, factors)
        x = factors.log()
        best = mean.argmin(1)
        inner = best.clamp(1, len(factors) - 2)
        rows = torch.arange(len(best), device=T.device)
        x0, x1, x2 = x[inner - 1], x[inner], x[inner + 1]
        e0, e1, e2 = mean[rows, inner - 1], mean[rows, inner], mean[rows, inner + 1]
        numerator = (x1 - x0) ** 2 * (e1 - e2) - (x1 - x2) ** 2 * (e1 - e0)
        denominator = (x1 - x0) * (e1 - e2) - (x1 - x2) * (e1 - e0)
        vertex = x1 - 0.5 * numerator / torch.where(denominator.abs() > 1e-12, denominator, 1.0)
        # a parabola that opens downwards, or a best factor at an end, keeps the grid's best
        curved = (denominator.abs() > 1e-12) & (best == inner) & (e0 + e2 > 2 * e1)
        log_factor = torch.where(curved, vertex.clamp(x0, x2), x[best])
    fitted = T.clone()
    fitted[:, :3, 3] = fitted[:, :3, 3] * log_factor.exp()[:, None]
    return fitted


log = logging.getLogger(__name__)

INTRINSICS_SOURCES = ("fixed", "predicted", "global")
# checkpoint entries beside Lightning's: the resolved run config and the RNG states
CONFIG_KEY = "endosfm3d_config"
RNG_KEY = "endosfm3d_rng_states"


@dataclass
class PairMotion:
    """The geometry of one (target, source) pair, batched.

    Attributes:
        T_source_from_target: (B, 4, 4) rigid motion from the target to the source camera.
        K_target: (B, 3, 3) intrinsics the target is backprojected with.
        K_source: (B, 3, 3) intrinsics the source is projected with: the source frame's own
            with the dataset's K (``intrinsics="fixed"``) when the batch has it, else
            K_target; zoomed by the relative zoom where the pose net has a zoom head.
        K_head: (B, 3, 3) the pose net's intrinsics head's prediction (logged, and used as
            K_target with ``intrinsics="predicted"``).
        log_zoom: (B,) the zoom head's ``log(f_source / f_target)``, or None without a zoom
            head. With the dataset's source K (``intrinsics="fixed"`` and ``K_sources``) it
            zooms that K, so it is a residual there (zero at the truth).
    """

    T_source_from_target: Tensor
    K_target: Tensor
    K_source: Tensor
    K_head: Tensor
    log_zoom: Tensor | None = None


def zoom_intrinsics(K: Tensor, log_zoom: Tensor) -> Tensor:
    """K (B, 3, 3) with both focal lengths scaled by ``exp(log_zoom)`` (B,), about the
    principal point (an optical zoom)."""
    scale = torch.ones_like(K)
    scale[:, :2, :2] = log_zoom.exp()[:, None, None]
    return K * scale


DEPTH_NORMALIZERS = ("depth", "disparity")


def _depth_normalizer(normalize_depth: bool | str) -> str | None:
    """``model.normalize_depth`` as the quantity whose per-image mean is held at 1: None,
    ``"depth"`` (``true``) or ``"disparity"``."""
    if normalize_depth is False or normalize_depth is None:
        return None
    if normalize_depth is True:
        return "depth"
    if normalize_depth not in DEPTH_NORMALIZERS:
        raise ValueError(
            f"model.normalize_depth must be false, true, 'depth' or 'disparity', "
            f"got {normalize_depth!r}"
        )
    return normalize_depth


def _under(name: str, path: str) -> bool:
    """Whether parameter ``name`` is ``path`` or lies under the module ``path``."""
    return name == path or name.startswith(path + ".")


class SfMLitModule(L.LightningModule):
    """Self-supervised depth, motion and intrinsics from monocular video.

    Args:
        depth: depth net; ``forward(images) -> list`` of sigmoid disparities per scale.
        pose: pose-intrinsics net; ``forward(a, b)`` -> axis_angle, translation, K.
        intrinsics: what warps a target frame: "fixed" the dataset's K, "predicted" the pose
            net's per-pair head (the paper), "global" the learnable ``camera``.
        camera: the learnable camera (:class:`endosfm3d.models.camera.PinholeCamera`) of
            ``intrinsics="global"``, in its own optimiser group at its own learning rate.
        calibration: optional self-calibration rounds of the camera
            (:class:`endosfm3d.callbacks.calibration.CameraCalibration`), a callback the
            module brings to the trainer itself (``configure_callbacks``).
        adapter: applied to the depth net once (``adapter.apply(depth)``); None trains all.
        flow: optional AF-SfMLearner appearance-flow model (position + transform nets).
        objective: the training objective (:class:`endosfm3d.losses.Objective`); None: the
            photometric reprojection term alone.
        optimizer: partial optimiser for the main step (``params -> Optimizer``).
        flow_optimizer: partial optimiser for the flow step (defaults to ``optimizer``).
        scheduler: partial LR scheduler applied to every optimiser, stepped per epoch.
        alternating: AF-SfMLearner's two optimiser steps; False trains everything jointly.
        accumulate_grad_batches: optimiser steps every this many batches (the Trainer's option
            does not apply to manual optimisation).
        frame_ids: frame offsets of a sample, target first.
        min_depth, max_depth: range of ``disp_to_depth`` (the network's depth range; the
            ground truth's, which evaluation masks with, is the data config's).
        normalize_depth: hold each predicted depth map's scale at 1, so that the warp, the
            poses and every consumer of :meth:`predict_depth` see depth in units of the
            image's own scale: ``true`` or ``"depth"`` divides it by its mean depth,
            ``"disparity"`` multiplies it by its mean inverse depth (Wang et al. 2018,
            "Learning Depth from Monocular Videos using Direct Methods", normalise the
            inverse depth). The mean depth is ruled by the farthest pixels: on the synthetic
            benchmark the dark lumen of the colon drifted hundreds of times farther than the
            walls, and dividing by the mean shrank every other pixel with it; a far pixel's
            inverse depth is near 0, so the mean disparity barely sees it (README, "The far
            lumen"). Monocular depth has no scale; unnormalised, nothing holds
            the network's scale, and on the synthetic benchmark it drifted into
            ``min_depth`` where the sigmoid passes no gradient (see ``depth_at_limit``). With
            the scale divided out the loss cannot depend on it, so it gets no gradient
            (nor any pull back: the scale can still wander, and the depth's range can still
            grow into the limits). Each map is in units of its own mean, and the pose net's
            translation in units of the target's: where the mean depth changes along a
            video, consecutive frames' depths and chained poses do not share one scale, so a
            whole-trajectory Sim(3) fit (``ape_sim3_rmse``) or a fused point cloud is
            distorted by it. Per-image results (median-scaled depth, snippet ATE, the
            calibration, which re-fits the motion per pair) are not.
        detach_depth_scale: with ``normalize_depth``, each map's scale (its mean depth, or
            mean inverse depth) is a constant in the backward pass: the forward is the same,
            but a pixel's gradient no longer includes how moving it moves the scale and so
            every other pixel. With the motion held fixed in a step, that coupling is
            d(loss)/d(scale), which is not 0 at a motion refined by another loss; on the
            benchmark it cancelled the pull of the colon's too-far lumen rim back towards
            its true depth (README, "The far lumen"). The network's raw scale then gets the
            gradient that the coupling carried, which the forward's normalisation ignores and
            only ``loss.terms.disparity_anchor`` resists: on the benchmark from random weights
            it did not, the disparity ran to the sigmoid's limit and the depth went flat
            (val AbsRel 0.2609 at step 228). Off by default.
        photometric_pyramid: warp and compare scale s at that scale's own resolution (the
            source and target area-downsampled, the depth of the disparity at its native size,
            K scaled), as SfMLearner and Monodepth did, instead of Monodepth2's comparison of
            every scale at full resolution. The pyramid's coarse levels give the pose a basin
            as wide as the image's low frequencies: on a synthetic abdomen pair that rotates by
            4 degrees, gradient descent on a free motion at the true depth from no motion
            ended 3.9 degrees off with the full-resolution loss and 0.14 degrees off with the
            pyramid (tests/losses/test_photometric_pyramid.py). In the benchmark's training it
            did not help the pose net (see the README).
        motion_refinement: in training, each pair's motion from the pose net is refined by
            direct alignment at the current depth
            (:class:`~endosfm3d.geometry.direct_alignment.MotionRefinement`, no gradient) and
            the refined motion warps the sources, so the depth learns from a motion that
            explains the pair. The pose net then learns from the ``motion_distillation`` term
            (its motion against the refined one) instead of through the warp; the pose net's
            own motion is stored as ``extras[("net_motion", offset)]``. Validation, test and
            every consumer of :meth:`predict_motion` use the pose net alone. None: the pose
            net's motion warps (Monodepth2).
        fit_translation_length: with ``motion_refinement``, each refined motion's translation
            is then lengthened or shortened to the length that minimises the pair's
            photometric error (:func:`fit_translation_length`). The refinement minimises
            another loss, so at its motion d(loss)/d(depth scale) is not 0, and under
            ``normalize_depth`` that derivative couples every pixel to the scale: on the
            benchmark it held the colon's lumen rim too far (README, "The far lumen").
        fit_translation_length_after: the training step from which ``fit_translation_length``
            applies. From random weights the fit kept the depth flat (the coupling it removes
            is also what first gives the depth its contrast); switched on at step 456 of the
            benchmark it lowered val AbsRel at step 912 from 0.1045 to 0.0858 (seed 0) and from
            0.0972 to 0.0809 (seed 1).
        ground_truth_motion: a diagnostic for data with true poses and depths (the synthetic
            data): in training, every pair is warped with its true motion, the translation
            brought to the predicted depth's unit (:meth:`true_motions`), in place of the pose
            net's or the refinement's; the pose net's own is stored as with a refinement, so
            ``motion_distillation`` teaches it the true motion. Whether the depth still goes
            wrong when the motion cannot (README, "The far lumen").
        lr_multipliers: learning-rate factors by module path, e.g.
            ``{"pose.intrinsics_head": 10}`` for every parameter under that module (the
            longest matching path wins, others get 1).
        channels_last: run the nets on NHWC tensors (weights and inputs), which oneDNN
            convolves faster on CPU (measured: ResNet flow nets -12 %, DA2 -7 % per forward +
            backward at 256x320); the same results up to float rounding.
    """

    def __init__(
        self,
        depth: nn.Module,
        pose: nn.Module,
        intrinsics: str = "fixed",
        camera: nn.Module | None = None,
        calibration: L.Callback | None = None,
        adapter=None,
        flow: nn.Module | None = None,
        objective: Objective | None = None,
        optimizer: Callable | None = None,
        flow_optimizer: Callable | None = None,
        scheduler: Callable | None = None,
        alternating: bool = True,
        accumulate_grad_batches: int = 1,
        frame_ids: Sequence[int] = (0, -1, 1),
        min_depth: float = MIN_DEPTH,
        max_depth: float = MAX_DEPTH,
        normalize_depth: bool | str = False,
        detach_depth_scale: bool = False,
        photometric_pyramid: bool = False,
        motion_refinement: MotionRefinement | None = None,
        fit_translation_length: bool = False,
        fit_translation_length_after: int = 0,
        ground_truth_motion: bool = False,
        lr_multipliers: dict[str, float] | None = None,
        channels_last: bool = True,
    ):
        super().__init__()
        if intrinsics not in INTRINSICS_SOURCES:
            raise ValueError(
                f"model.intrinsics must be one of {INTRINSICS_SOURCES}, got {intrinsics!r}"
            )
        if (intrinsics == "global") != (camera is not None):
            raise ValueError(
                "model.intrinsics=global needs model.camera (model/intrinsics=global sets both); "
                f"got intrinsics={intrinsics!r} with camera={type(camera).__name__}"
            )
        if adapter is not None:
            adapter.apply(depth)
        self.depth = depth
        self.pose = pose
        self.camera = camera
        if calibration is not None and camera is None:
            raise ValueError(
                "model.calibration re-fits a learnable camera: it needs model.intrinsics=global"
            )
        self.calibration = calibration
        self.flow = flow
        self.intrinsics = intrinsics
        self.objective = objective or Objective({"photometric": PhotometricReprojection()})
        self.optimizer_factory = optimizer or (lambda params: torch.optim.Adam(params, lr=1e-4))
        self.flow_optimizer_factory = flow_optimizer or self.optimizer_factory
        self.scheduler_factory = scheduler
        self.alternating = alternating and flow is not None
        if accumulate_grad_batches < 1:
            raise ValueError(f"accumulate_grad_batches must be >= 1, got {accumulate_grad_batches}")
        self.accumulate_grad_batches = accumulate_grad_batches
        self.frame_ids = tuple(frame_ids)
        self.min_depth, self.max_depth = min_depth, max_depth
        self.normalize_depth = normalize_depth
        self.detach_depth_scale = detach_depth_scale
        self.photometric_pyramid = photometric_pyramid
        self.motion_refinement = motion_refinement
        self.ground_truth_motion = ground_truth_motion
        if fit_translation_length and motion_refinement is None:
            raise ValueError(
                "model.fit_translation_length fits the length of the refined motion: it needs "
                "model.motion_refinement (or set model.fit_translation_length=false, which "
                "+experiment=synthetic_bench turns on)"
            )
        self.fit_translation_length = fit_translation_length
        self.fit_translation_length_after = int(fit_translation_length_after)
        if motion_refinement is not None and not any(
            isinstance(term, MotionDistillation) for term in self.objective.terms.values()
        ):
            raise ValueError(
                "model.motion_refinement warps with the refined motion, so the pose net learns "
                "only from a loss.terms entry of endosfm3d.losses.MotionDistillation; there is none"
            )
        self.lr_multipliers = dict(lr_multipliers or {})
        trainable = [name for name, p in self.named_parameters() if p.requires_grad]
        for prefix in self.lr_multipliers:
            if not any(_under(name, prefix) for name in trainable):
                raise ValueError(f"model.lr_multipliers: no trainable parameter under {prefix!r}")
        self.run_config: dict | None = None
        self.automatic_optimization = False
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.to(memory_format=self.memory_format)

    def net_input(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) images in the nets' memory format."""
        return images.contiguous(memory_format=self.memory_format)

    # ----------------------------------------------------------------- networks -> geometry
    def predict_depth(self, images: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """Disparities per scale and full-resolution depths per scale.

        Args:
            images: (B, 3, H, W) in [0, 1].
        """
        disparities = [d.float() for d in self.depth(self.net_input(images))]
        size = images.shape[-2:]
        depths = [
            self.depth_of(F.interpolate(disp, size=size, mode="bilinear", align_corners=False))
            for disp in disparities
        ]
        return disparities, depths

    def depth_of(self, disparity: Tensor) -> Tensor:
        """The depth (B, 1, h, w) of a sigmoid disparity map at its own size: ``disp_to_depth``,
        then :meth:`normalized_depth`."""
        return self.normalized_depth(disp_to_depth(disparity, self.min_depth, self.max_depth)[1])

    def normalized_depth(self, depth: Tensor) -> Tensor:
        """A depth map (B, 1, h, w) as ``normalize_depth`` holds it: divided by its per-image
        mean depth (``"depth"``), multiplied by its mean inverse depth (``"disparity"``), or
        as it is; that scale without a gradient with ``detach_depth_scale``."""
        if self.normalize_depth == "depth":
            scale = depth.mean((2, 3), keepdim=True).reciprocal()
        elif self.normalize_depth == "disparity":
            scale = depth.reciprocal().mean((2, 3), keepdim=True)
        else:
            return depth
        return depth * (scale.detach() if self.detach_depth_scale else scale)

    def depth_unit(self, depth: Tensor) -> Tensor:
        """The scale (B,) of each depth map (B, 1, H, W) that ``normalize_depth`` holds at 1:
        its mean depth, or with ``"disparity"`` its harmonic mean (without normalisation, the
        mean depth). Translation is in these units where a term compares motions."""
        if self.normalize_depth == "disparity":
            return depth.reciprocal().mean((1, 2, 3)).reciprocal()
        return depth.mean((1, 2, 3))

    def true_motions(self, batch: Batch, depth: Tensor) -> dict[int, Tensor]:
        """Each source's true ``T_source_from_target`` (B, 4, 4) from the batch's camera-to-world
        poses, its translation in units of the predicted ``depth`` (B, 1, H, W): multiplied by
        :meth:`depth_unit` of ``depth`` over the same unit of the true depth.

        The true unit is taken as ``depth_unit`` takes it, except that pixels without true depth
        (0: a lumen past the render's range) count as infinitely far (disparity 0) in the
        harmonic mean and are left out of the mean depth."""
        if batch.pose_gt is None or batch.depth_gt is None:
            raise ValueError(
                "model.ground_truth_motion warps with the true motion: it needs data with true "
                "poses and depths (the synthetic data); this batch has "
                f"pose_gt={batch.pose_gt is not None}, depth_gt={batch.depth_gt is not None}"
            )
        gt = batch.depth_gt.float()
        valid = gt > 0
        if self.normalize_depth == "disparity":
            inverse = torch.where(valid, gt, 1.0).reciprocal() * valid
            true_unit = valid[0].numel() / inverse.sum((1, 2, 3))
        else:
            true_unit = (gt * valid).sum((1, 2, 3)) / valid.sum((1, 2, 3))
        scale = (self.depth_unit(depth) / true_unit)[:, None]
        poses = batch.pose_gt.float()
        motions = {}
        for i, offset in enumerate(self.frame_ids[1:], start=1):
            T = relative_pose(poses[:, i], poses[:, 0]).clone()
            T[:, :3, 3] = T[:, :3, 3] * scale
            motions[offset] = T
        return motions

    @property
    def normalize_depth(self) -> str | None:
        """``model.normalize_depth`` as the quantity whose per-image mean is held at 1: None,
        ``"depth"`` or ``"disparity"`` (an assignment is checked as the option is)."""
        return self._normalize_depth

    @normalize_depth.setter
    def normalize_depth(self, value: bool | str | None) -> None:
        self._normalize_depth = _depth_normalizer(value)

    @property
    def depth_range(self) -> tuple[float, float]:
        """The (min, max) depth :meth:`predict_depth` can return: ``disp_to_depth``'s range,
        or with ``normalize_depth`` the ratios that a mean depth (or mean inverse depth)
        between the two limits allows."""
        if self.normalize_depth:
            return self.min_depth / self.max_depth, self.max_depth / self.min_depth
        return self.min_depth, self.max_depth

    def predict_motion(
        self,
        target: Tensor,
        source: Tensor,
        offset: int,
        K: Tensor | None = None,
        camera: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """``T_source_from_target`` (B, 4, 4) and the target's K (B, 3, 3) for one pair.

        The earlier frame always goes first into the pose net and the motion of the later
        one is inverted, as Monodepth2 does, so the net sees pairs in temporal order.

        Args:
            K: (B, 3, 3) the dataset's K of the target (needed with fixed intrinsics when the
                pose net predicts motion in image units).
            camera: (B,) camera ids for a learnable camera (None: an unseen camera).
        """
        (pair,) = self.predict_motions(target, [source], [offset], K, camera)
        return pair.T_source_from_target, pair.K_target

    def intrinsics_of(
        self,
        K_head: Tensor,
        K_given: Tensor | None,
        height: int,
        width: int,
        camera: Tensor | None = None,
        frame_numbers: Tensor | None = None,
    ) -> Tensor:
        """The K (B, 3, 3) that warps a target frame: the dataset's, the head's or the camera's
        (``camera``: (B,) camera ids, ``frame_numbers``: (B,) for a zooming camera's
        per-frame focal; see :mod:`endosfm3d.batch`)."""
        if self.intrinsics == "predicted":
            return K_head
        if self.intrinsics == "global":
            return self.camera(height, width, camera, frame_numbers).expand_as(K_head)
        if K_given is None:
            raise ValueError(
                "this model warps with the dataset's K (model.intrinsics=fixed) and its pose net "
                "predicts motion in image units: pass K to predict_motion"
            )
        return K_given

    def predict_motions(
        self,
        target: Tensor,
        sources: Sequence[Tensor],
        offsets: Sequence[int],
        K: Tensor | None = None,
        camera: Tensor | None = None,
        K_sources: Sequence[Tensor] | None = None,
        frame_numbers: Tensor | None = None,
    ) -> list[PairMotion]:
        """The motion and intrinsics of every (target, source) pair in one batched pose-net
        call (see :meth:`predict_motion`).

        ``K_sources``: per source, the dataset's K (B, 3, 3) of that frame (a zooming camera's
        differs from the target's). With the dataset's K (``intrinsics="fixed"``) each source
        is projected with its own; a model that estimates K ignores them. ``frame_numbers``:
        (B, 1 + sources) the numbers in their video of the target and of each source frame
        (the batch's ``frame_number``):
        with a zooming learnable camera (``model.camera.zoom_frames``) each frame of a pair
        is warped with its own focal.

        One call of batch ``len(sources) * B`` instead of one per source: fewer, larger
        convolutions; in training mode the pose net's batch-norm statistics are then taken over
        all pairs of the batch.
        """
        target = self.net_input(target)
        sources = [self.net_input(source) for source in sources]
        first = torch.cat([s if o < 0 else target for s, o in zip(sources, offsets)])
        second = torch.cat([target if o < 0 else s for s, o in zip(sources, offsets)])
        out = self.pose(first, second)
        n = len(sources)
        height, width = target.shape[-2:]
        K_given = None if K is None else K.repeat(n, 1, 1)
        cameras = None if camera is None else camera.repeat(n)
        zooming = (
            self.intrinsics == "global"
            and frame_numbers is not None
            and cameras is not None
            and self.camera.zoom_frames > 0
        )
        target_numbers = frame_numbers[:, 0].repeat(n) if zooming else None
        K_target = self.intrinsics_of(out.K, K_given, height, width, cameras, target_numbers)
        axis_angle, translation = out.axis_angle, out.translation
        if getattr(self.pose, "motion_in_image_units", False):
            axis_angle, translation = self.pose.metric_motion(
                axis_angle, translation, K_target, width
            )
        pairs = []
        for i, offset in enumerate(offsets):
            rows = slice(i * target.shape[0], (i + 1) * target.shape[0])
            K_t = K_target[rows]
            K_s = K_t
            if self.intrinsics == "fixed" and K_sources is not None:
                K_s = K_sources[i].to(K_t)
            elif zooming:
                K_s = self.intrinsics_of(
                    out.K[rows], None, height, width, camera, frame_numbers[:, 1 + i]
                )
            log_zoom = None
            if out.log_zoom is not None:
                # the head gives log(f_second / f_first); the source comes first for offset < 0;
                # on top of the dataset's source K it is a residual (zero at the truth)
                log_zoom = out.log_zoom[rows] * (1 if offset > 0 else -1)
                K_s = zoom_intrinsics(K_s, log_zoom)
            T = pose_from_axis_angle(axis_angle[rows], translation[rows], invert=offset < 0)
            pairs.append(PairMotion(T, K_t, K_s, out.K[rows], log_zoom))
        return pairs

    def forward(self, batch: Batch) -> SfMOutput:
        """Depth, motion, K and warped sources for a batch (the main step's forward)."""
        disparities, depths = self.predict_depth(batch.frames_aug[:, 0])
        out = SfMOutput(disparities=disparities, depths=depths)
        offsets = self.frame_ids[1:]
        pairs = self.predict_motions(
            batch.frames_aug[:, 0],
            [batch.frames_aug[:, i] for i in range(1, len(self.frame_ids))],
            offsets,
            batch.K[:, 0],
            batch.camera,
            None if batch.K_frames is None else batch.K_frames[:, 1:].unbind(1),
            batch.frame_number,
        )
        oracle = self.ground_truth_motion and self.training
        refine = self.motion_refinement is not None and self.training and not oracle
        if refine or oracle:
            out.extras[("depth_unit",)] = self.depth_unit(depths[0].detach())
        true_motions = self.true_motions(batch, depths[0].detach()) if oracle else {}
        for i, (offset, pair) in enumerate(zip(offsets, pairs), start=1):
            T = pair.T_source_from_target
            if oracle:
                out.extras[("net_motion", offset)] = T
                T = true_motions[offset]
            elif refine:
                out.extras[("net_motion", offset)] = T
                # float32 geometry, as for the warp below
                with torch.autocast(batch.frames.device.type, enabled=False):
                    T = self.motion_refinement(
                        batch.frames[:, 0].float(),
                        batch.frames[:, i].float(),
                        depths[0].detach().float(),
                        T.detach().float(),
                        pair.K_target.detach().float(),
                        pair.K_source.detach().float(),
                    )
                    if (
                        self.fit_translation_length
                        and self.global_step >= self.fit_translation_length_after
                    ):
                        T = fit_translation_length(
                            batch.frames[:, 0].float(),
                            batch.frames[:, i].float(),
                            depths[0].detach().float(),
                            T,
                            pair.K_target.detach().float(),
                            pair.K_source.detach().float(),
                            self.objective.ssim_alpha,
                        )
            out.poses[offset] = T
            if pair.log_zoom is not None:
                out.extras[("log_zoom", offset)] = pair.log_zoom
            # geometry in float32 even under bf16 autocast: bf16 pixel coordinates are off by
            # up to a pixel past coordinate 256
            with torch.autocast(batch.frames.device.type, enabled=False):
                for s, depth in enumerate(depths):
                    source = batch.frames[:, i].float()
                    K_target, K_source = pair.K_target.float(), pair.K_source.float()
                    if self.photometric_pyramid and s > 0:
                        depth = self.depth_of(disparities[s])
                        source, (K_target, K_source) = pyramid_level(
                            source, (K_target, K_source), depth.shape[-2:]
                        )
                    warped, valid = warp_image(source, depth, T.float(), K_target, K_source)
                    out.warped[(offset, s)] = warped
                    out.extras[("valid", offset, s)] = valid
        out.K_pred = torch.stack([p.K_head for p in pairs]).mean(0)
        out.K = torch.stack([p.K_target for p in pairs]).mean(0)
        return out

    def run_flow(self, batch: Batch) -> dict[int, AppearanceFlowOutput]:
        """The appearance-flow branch for every source frame, in one batched call (see
        :meth:`predict_motions`)."""
        sources = range(1, len(self.frame_ids))
        n = len(sources)

        def pairs(frames: Tensor) -> tuple[Tensor, Tensor]:
            target = frames[:, 0].repeat(n, 1, 1, 1)
            return self.net_input(target), self.net_input(
                torch.cat([frames[:, i] for i in sources])
            )

        out = self.flow(*pairs(batch.frames), *pairs(batch.frames_aug))
        return dict(zip(self.frame_ids[1:], out.chunk(n)))

    def losses(self, batch: Batch) -> tuple[dict[str, Tensor], SfMOutput, dict | None]:
        """The objective's terms for a batch, with the forward outputs they came from."""
        out = self(batch)
        flow_out = self.run_flow(batch) if self.flow is not None else None
        return self.objective(batch, out, flow_out), out, flow_out

    # ---------------------------------------------------------------------- Lightning hooks
    def training_step(self, batch: dict, batch_idx: int) -> dict:
        """One (or AF-SfMLearner's two) optimiser steps.

        Returns:
            ``{"loss", "batch", "output", "flow"}``: the main loss and the batch's
            :class:`Batch`, :class:`SfMOutput` and appearance-flow outputs, which Lightning
            hands to the callbacks' ``on_train_batch_end`` (the image logger draws them).
        """
        b = Batch.from_dict(batch)
        optimizers = self.optimizers()
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        terms, out, flow_out = self.losses(b)
        loss = terms["loss"]
        step = (batch_idx + 1) % self.accumulate_grad_batches == 0 or self.trainer.is_last_batch
        if "flow" in terms:
            # the two objectives share no parameter (the transform net sees the registration
            # detached), so one forward serves both optimiser steps
            if self.alternating:
                self._step(optimizers[1], terms["flow"], "flow", step)
            else:
                loss = loss + terms["flow"]
        self._step(optimizers[0], loss, "main", step)
        bs = b.frames.shape[0]
        self.log_dict(
            {f"train/{k}": v.detach() for k, v in terms.items() if k != "loss"},
            prog_bar=True,
            batch_size=bs,
        )
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=bs)
        if self.intrinsics != "fixed":
            self._log_intrinsics("train", out.K, b)
        return {"loss": loss.detach(), "batch": b, "output": out, "flow": flow_out}

    def _step(self, optimizer, loss: Tensor, name: str, step: bool = True) -> None:
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"non-finite {name} loss {loss.item()} at step {self.global_step}; "
                "lower the learning rate or check the input data"
            )
        self.manual_backward(loss / self.accumulate_grad_batches)
        if step:
            if self.camera is not None and self.camera.frozen_at(self.optimizer_steps):
                for p in self.camera.parameters():
                    p.grad = None
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)

    @property
    def optimizer_steps(self) -> int:
        """Steps taken by the main optimiser (``global_step`` counts every optimiser's)."""
        optimizers = self.trainer.optimizers if self._trainer is not None else []
        return self.global_step // max(1, len(optimizers))

    def configure_callbacks(self) -> list[L.Callback]:
        return [] if self.calibration is None else [self.calibration]

    def on_train_epoch_end(self) -> None:
        schedulers = self.lr_schedulers()
        if schedulers is None:
            return
        for scheduler in schedulers if isinstance(schedulers, list) else [schedulers]:
            scheduler.step()

    def _log_intrinsics(self, stage: str, K: Tensor, b: Batch) -> None:
        bs = K.shape[0]
        predicted = intrinsics_parameters(K.detach()).mean(0)
        true = intrinsics_parameters(b.K[:, 0]).mean(0)
        for i, name in enumerate(INTRINSICS_COLUMNS):
            self.log(f"{stage}/K_{name}", predicted[i], batch_size=bs)
            self.log(f"{stage}/K_{name}_gt", true[i], batch_size=bs)

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        return self._eval_step(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        return self._eval_step(batch, "test")

    def _eval_step(self, batch: dict, stage: str) -> dict:
        b = Batch.from_dict(batch)
        b.frames_aug = b.frames
        terms, out, flow_out = self.losses(b)
        bs = b.frames.shape[0]
        self.log(f"{stage}/loss", terms["loss"], prog_bar=True, batch_size=bs, sync_dist=True)
        self.log(f"{stage}/photometric", terms["photometric"], batch_size=bs, sync_dist=True)
        return {"batch": b, "output": out, "flow": flow_out}

    def _param_groups(self, params: list[nn.Parameter]) -> list[dict]:
        """``params`` grouped by their learning-rate multiplier (see ``lr_multipliers``)."""
        names = {id(p): name for name, p in self.named_parameters()}
        groups: dict[float, list[nn.Parameter]] = {}
        for p in params:
            matches = [k for k in self.lr_multipliers if _under(names[id(p)], k)]
            factor = self.lr_multipliers[max(matches, key=len)] if matches else 1.0
            groups.setdefault(float(factor), []).append(p)
        return [{"params": ps, "lr_multiplier": f} for f, ps in groups.items()]

    def _optimizer(self, factory: Callable, params: list[nn.Parameter]) -> torch.optim.Optimizer:
        camera = {id(p) for p in self.camera.parameters()} if self.camera is not None else set()
        groups = self._param_groups([p for p in params if id(p) not in camera])
        camera_params = [p for p in params if id(p) in camera]
        if camera_params:
            groups.append({"params": camera_params, "lr_multiplier": 1.0, "camera": True})
        optimizer = factory(groups)
        for group in optimizer.param_groups:
            if group.get("camera") and self.camera.lr is not None:
                group["lr"] = self.camera.lr
            else:
                group["lr"] *= group["lr_multiplier"]
        return optimizer

    def configure_optimizers(self):
        trainable = [p for p in self.parameters() if p.requires_grad]
        if self.flow is not None and self.alternating:
            position = {id(p) for p in self.flow.position.parameters() if p.requires_grad}
            main = [p for p in trainable if id(p) not in position]
            flow = [p for p in trainable if id(p) in position]
            optimizers = [
                self._optimizer(self.optimizer_factory, main),
                self._optimizer(self.flow_optimizer_factory, flow),
            ]
        else:
            optimizers = [self._optimizer(self.optimizer_factory, trainable)]
        if self.scheduler_factory is None:
            return optimizers
        return optimizers, [self.scheduler_factory(opt) for opt in optimizers]

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if self.run_config is not None:
            checkpoint[CONFIG_KEY] = self.run_config
        # the next epoch's shuffle and augmentation draw from torch's generators: restoring
        # them makes a run resumed from an epoch-end checkpoint continue bit for bit
        checkpoint[RNG_KEY] = {
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        states = checkpoint.get(RNG_KEY)
        if states is None:
            return
        torch.set_rng_state(states["torch"])
        if states["cuda"] and len(states["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states["cuda"])
