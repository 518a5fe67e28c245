"""The training objective: named, weighted loss terms that the LightningModule calls once.

An :class:`Objective` holds :class:`LossTerm` objects keyed by name (``conf/loss/*.yaml``
lists them). Each term reads what it needs from an :class:`ObjectiveInputs` (the batch, the
model's :class:`~endosfm3d.batch.SfMOutput` and the optional appearance-flow outputs),
averages itself over the pyramid scales and returns an unweighted scalar, or ``None`` when
it does not apply (the appearance-flow terms without a flow model). The objective weights
and sums the terms of each optimiser step: ``"main"`` (depth, pose, intrinsics, transform
net) and ``"flow"`` (AF-SfMLearner's position net, stepped by its own optimiser).

Adding a term is one :class:`LossTerm` subclass and one key under ``terms:`` in the loss
config.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.checkpoint import checkpoint as activation_checkpoint

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.losses.appearance import flow_smoothness, residual_smoothness, transform_constraint
from endosfm3d.losses.photometric import masked_mean, min_reprojection, photometric_error
from endosfm3d.losses.smoothness import edge_aware_smoothness

STEPS = ("main", "flow")
# the error given to out-of-view samples so that they never win a per-pixel minimum
_OUT_OF_VIEW_ERROR = 1e3


@dataclass
class ObjectiveInputs:
    """Everything a loss term may read for one batch.

    Attributes:
        batch: the batch; ``batch.frames[:, 0]`` is the target.
        output: the main forward pass; ``output.poses`` is keyed by source frame id in
            ``frame_ids`` order, ``output.warped`` by (source frame id, scale).
        flow: per source frame id, the appearance-flow outputs, or None without a flow model.
        photometric: the objective's per-pixel photometric error ``(pred, target) -> (B, 1,
            H, W)`` (see :meth:`Objective.photometric_error`).
    """

    batch: Batch
    output: SfMOutput
    flow: Mapping | None
    photometric: object

    @property
    def target(self) -> Tensor:
        """(B, 3, H, W) target frame."""
        return self.batch.frames[:, 0]

    @property
    def source_ids(self) -> list[int]:
        """Source frame ids (offsets) in ``frame_ids`` order."""
        return list(self.output.poses)

    def source(self, offset: int) -> Tensor:
        """(B, 3, H, W) clean source frame at ``offset``."""
        return self.batch.frames[:, 1 + self.source_ids.index(offset)]

    @staticmethod
    def at_size(image: Tensor, size: Sequence[int]) -> Tensor:
        """``image`` (B, C, H, W) area-resized to ``size`` (itself if it has that size).

        A warp at a pyramid level (``model.photometric_pyramid``) is compared with the target
        at its own resolution.
        """
        if tuple(image.shape[-2:]) == tuple(size):
            return image
        return F.interpolate(image, size=tuple(size), mode="area")

    @property
    def num_scales(self) -> int:
        """Scales of the depth prediction."""
        return len(self.output.depths)


class LossTerm:
    """One weighted term of the objective.

    Args:
        weight: factor in the weighted sum of its optimiser step.
    """

    step = "main"

    def __init__(self, weight: float = 1.0):
        self.weight = float(weight)

    def __call__(self, inputs: ObjectiveInputs) -> Tensor | None:
        """The unweighted term, or None when it does not apply to this model."""
        raise NotImplementedError


class PhotometricReprojection(LossTerm):
    """Photometric error of the warped sources against the target, mean over scales.

    With a flow model the reference is AF-SfMLearner's refined target of each source and the
    error is averaged over its occlusion mask; else the target itself.

    Args:
        weight: term weight.
        min_reprojection: Monodepth2's per-pixel minimum over sources (else their mean, as
            AF-SfMLearner does).
        automask: Monodepth2's automasking of pixels the unwarped sources explain better.
        mask_out_of_view: leave out pixels whose warp samples outside the source image
            (border padding otherwise fills them with edge colours).
    """

    def __init__(
        self,
        weight: float = 1.0,
        min_reprojection: bool = False,
        automask: bool = False,
        mask_out_of_view: bool = False,
    ):
        super().__init__(weight)
        self.min_reprojection = min_reprojection
        self.automask = automask
        self.mask_out_of_view = mask_out_of_view

    def __call__(self, inputs: ObjectiveInputs) -> Tensor:
        """The photometric error, mean over scales."""
        target, flow = inputs.target, inputs.flow
        offsets = inputs.source_ids
        # the unwarped sources' errors, per image size (one size unless the warps are a
        # pyramid)
        identity_at: dict[tuple[int, int], list[Tensor]] = {}
        total = 0.0
        for s in range(inputs.num_scales):
            errors, masks = [], []
            size = tuple(inputs.output.warped[(offsets[0], s)].shape[-2:])
            for offset in offsets:
                reference, mask = target, None
                if flow is not None:
                    reference, mask = flow[offset].refined[s], flow[offset].visibility
                reference = inputs.at_size(reference, size)
                mask = None if mask is None else inputs.at_size(mask, size)
                if self.mask_out_of_view:
                    valid = inputs.output.extras[("valid", offset, s)]
                    mask = valid if mask is None else mask * valid
                errors.append(inputs.photometric(inputs.output.warped[(offset, s)], reference))
                masks.append(mask)
            identity = None
            if self.automask:
                if size not in identity_at:
                    small = inputs.at_size(target, size)
                    identity_at[size] = [
                        inputs.photometric(inputs.at_size(inputs.source(o), size), small)
                        for o in offsets
                    ]
                identity = identity_at[size]
            if self.min_reprojection or self.automask:
                if self.mask_out_of_view:
                    # an out-of-view sample must not win the per-pixel minimum
                    errors = [
                        e if m is None else torch.where(m > 0, e, _OUT_OF_VIEW_ERROR)
                        for e, m in zip(errors, masks)
                    ]
                error, automask = min_reprojection(errors, identity)
                valid = automask if self.automask else None
                if self.mask_out_of_view:
                    seen = (error < _OUT_OF_VIEW_ERROR).to(error.dtype)
                    valid = seen if valid is None else valid * seen
                total = total + masked_mean(error, valid)
            else:
                total = total + sum(masked_mean(e, m) for e, m in zip(errors, masks)) / len(errors)
        return total / inputs.num_scales


class DisparitySmoothness(LossTerm):
    """Edge-aware smoothness of the disparity (Monodepth2).

    The smoothness of the mean-normalised disparity, weighted ``1 / 2**s`` at scale s, mean
    over scales.
    """

    def __call__(self, inputs: ObjectiveInputs) -> Tensor:
        """The weighted smoothness, mean over scales."""
        total = 0.0
        for s, disp in enumerate(inputs.output.disparities):
            image = F.interpolate(inputs.target, size=disp.shape[-2:], mode="area")
            total = total + edge_aware_smoothness(disp, image) / 2**s
        return total / inputs.num_scales


class DisparityAnchor(LossTerm):
    """Holds the depth net's sigmoid disparity in its responsive range.

    The term is the squared distance of each image's mean disparity from ``centre``, mean
    over images and scales.

    Monocular depth has no scale, so the network's is a gauge that the photometric loss does
    not fix (with ``model.normalize_depth`` it cannot even see it). Left free it drifts: on
    the synthetic benchmark with motion refinement every disparity reached 1 within 456
    steps (every depth at ``model.min_depth``), where the sigmoid passes no gradient and the
    depth is flat. Pinning the mean fixes the gauge; the photometric term (normalised, blind
    to the scale) does not resist it as long as the disparity the depth's shape needs fits
    in the sigmoid's range about that mean (roughly: its maximum under twice its mean).

    Args:
        weight: term weight.
        centre: the mean disparity aimed at (0.5: the sigmoid's steepest point).
    """

    def __init__(self, weight: float = 1.0, centre: float = 0.5):
        super().__init__(weight)
        self.centre = centre

    def __call__(self, inputs: ObjectiveInputs) -> Tensor:
        """The mean squared offset of the images' mean disparity from the centre."""
        total = 0.0
        for disp in inputs.output.disparities:
            total = total + (disp.mean((1, 2, 3)) - self.centre).square().mean()
        return total / inputs.num_scales


class MotionDistillation(LossTerm):
    """The pose net's motion against the one direct alignment refined from it.

    With ``model.motion_refinement``: L1 over the rotation matrix's entries plus L1 over the
    translation in units of the target depth's scale (``extras[("depth_unit",)]``,
    :meth:`endosfm3d.lit_module.SfMLitModule.depth_unit`: the mean depth, or the harmonic mean under
    ``model.normalize_depth=disparity``, which a few far pixels do not move), mean over
    pairs and sources.

    It teaches the pose net the motion that explains each pair (the refinement's result
    carries no gradient). None without a refinement (no ``("net_motion", offset)`` extras).
    """

    def __call__(self, inputs: ObjectiveInputs) -> Tensor | None:
        """The mean distillation error, or None without a refinement."""
        extras = inputs.output.extras
        offsets = [o for o in inputs.source_ids if ("net_motion", o) in extras]
        if not offsets:
            return None
        # translation in units of the depth's scale as model.normalize_depth defines it (1
        # when normalised); SfMLitModule always sets it with a refinement, and an output
        # built by hand without it is counted in the mean depth
        depth_unit = extras.get(("depth_unit",))
        if depth_unit is None:
            depth_unit = inputs.output.depths[0].detach().mean((1, 2, 3))
        depth_unit = depth_unit.clamp_min(1e-6)
        total = 0.0
        for offset in offsets:
            net, refined = extras[("net_motion", offset)], inputs.output.poses[offset].detach()
            rotation = (net[:, :3, :3] - refined[:, :3, :3]).abs().sum((1, 2))
            translation = (net[:, :3, 3] - refined[:, :3, 3]).abs().sum(1) / depth_unit
            total = total + (rotation + translation).mean()
        return total / len(offsets)


class _TransformTerm(LossTerm):
    """A main-step term on the appearance-flow outputs of each source.

    Averaged over the sources and the depth scales; None without a flow model.
    """

    def __call__(self, inputs: ObjectiveInputs) -> Tensor | None:
        """The term's mean over sources and scales, or None without a flow model."""
        if inputs.flow is None:
            return None
        total = 0.0
        for out in inputs.flow.values():
            for s in range(inputs.num_scales):
                total = total + self.at_scale(inputs, out, s) / len(inputs.flow)
        return total / inputs.num_scales

    def at_scale(self, inputs: ObjectiveInputs, out, s: int) -> Tensor:
        """The term for one source's flow outputs ``out`` at scale ``s``."""
        raise NotImplementedError


class TransformConstraint(_TransformTerm):
    """AF-SfMLearner's L_ax, the appearance-flow transform constraint.

    Each scale's refined target against the finest registration, mean over sources and
    scales; None without a flow model.
    """

    def at_scale(self, inputs, out, s):
        """The refined target at scale ``s`` against the finest registration."""
        return transform_constraint(out.refined[s], out.registrations[0], out.visibility)


class TransformSmoothness(_TransformTerm):
    """AF-SfMLearner's L_rs, the smoothness of the appearance flow.

    Residual-based smoothness of each scale's appearance flow, mean over sources and scales;
    None without a flow model.
    """

    def at_scale(self, inputs, out, s):
        """The residual-based smoothness of the appearance flow at scale ``s``."""
        return residual_smoothness(
            out.transforms[s], inputs.target, out.registrations[s], out.visibility
        )


class _FlowStepTerm(LossTerm):
    """A term of AF-SfMLearner's position (optical-flow) step.

    Averaged over the flow net's scales and the sources; None without a flow model.
    """

    step = "flow"

    def __call__(self, inputs: ObjectiveInputs) -> Tensor | None:
        """The term's mean over scales and sources, or None without a flow model."""
        if inputs.flow is None:
            return None
        num_scales = len(next(iter(inputs.flow.values())).flows)
        total = 0.0
        for s in range(num_scales):
            for out in inputs.flow.values():
                total = total + self.at_scale(inputs, out, s) / len(inputs.flow)
        return total / num_scales

    def at_scale(self, inputs: ObjectiveInputs, out, s: int) -> Tensor:
        """The term for one source's flow outputs ``out`` at scale ``s``."""
        raise NotImplementedError


class Registration(_FlowStepTerm):
    """AF-SfMLearner's position objective: the photometric error of the registration.

    Each scale's registration against the detached refined target, over the occlusion mask.
    """

    def at_scale(self, inputs, out, s):
        """The masked photometric error of the registration at scale ``s``."""
        error = inputs.photometric(out.registrations[s], out.refined[s].detach())
        return masked_mean(error, out.visibility)


class PositionSmoothness(_FlowStepTerm):
    """Edge-aware first-order smoothness of the optical flow at each scale, ``1 / 2**s``."""

    def at_scale(self, inputs, out, s):
        """The flow's smoothness at scale ``s``, weighted ``1 / 2**s``."""
        target = inputs.target
        image = F.interpolate(target, scale_factor=0.5**s, mode="area") if s else target
        return flow_smoothness(out.flows[s], image) / 2**s


class Objective:
    """The weighted sum of named loss terms, per optimiser step.

    Args:
        terms: name -> :class:`LossTerm`; a None entry is left out (so a config can drop a
            term with ``loss.terms.NAME=null``).
        ssim_alpha: weight of SSIM in every photometric error (0.85 in Monodepth2 and
            AF-SfMLearner).
        recompute_photometric: keep only the inputs of each photometric error for backward
            and recompute its SSIM there (``torch.utils.checkpoint``): the full-resolution SSIM
            intermediates of every scale and source otherwise dominate peak memory.
    """

    def __init__(
        self,
        terms: Mapping[str, LossTerm | None],
        ssim_alpha: float = 0.85,
        recompute_photometric: bool = True,
    ):
        self.terms = {name: term for name, term in terms.items() if term is not None}
        for name, term in self.terms.items():
            if not isinstance(term, LossTerm):
                raise TypeError(f"loss term {name!r} is a {type(term).__name__}, not a LossTerm")
            if term.step not in STEPS or name in ("loss", *STEPS):
                raise ValueError(f"loss term {name!r}: bad name or step {term.step!r}")
        self.ssim_alpha = ssim_alpha
        self.recompute_photometric = recompute_photometric

    def photometric_error(self, pred: Tensor, target: Tensor) -> Tensor:
        """:func:`~endosfm3d.losses.photometric_error` with this objective's alpha.

        Recomputed in backward when asked (and when a gradient is being taken).
        """
        if (
            self.recompute_photometric
            and torch.is_grad_enabled()
            and (pred.requires_grad or target.requires_grad)
        ):
            return activation_checkpoint(
                photometric_error, pred, target, self.ssim_alpha, use_reentrant=False
            )
        return photometric_error(pred, target, self.ssim_alpha)

    def __call__(
        self, batch: Batch, output: SfMOutput, flow: Mapping | None = None
    ) -> dict[str, Tensor]:
        """Every applicable term (unweighted) and each step's weighted sum.

        Returns:
            ``{name: term}`` for every term that applies, ``"loss"``: the weighted sum of the
            main-step terms, and ``"flow"``: that of the flow-step terms when any applies.
        """
        inputs = ObjectiveInputs(batch, output, flow, self.photometric_error)
        values: dict[str, Tensor] = {}
        sums: dict[str, Tensor] = {}
        for name, term in self.terms.items():
            value = term(inputs)
            if value is None:
                continue
            values[name] = value
            weighted = term.weight * value
            sums[term.step] = weighted if term.step not in sums else sums[term.step] + weighted
        if "main" not in sums:
            raise ValueError(f"no main-step loss term applies; terms: {list(self.terms)}")
        values["loss"] = sums["main"]
        if "flow" in sums:
            values["flow"] = sums["flow"]
        return values
