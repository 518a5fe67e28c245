"""AF-SfMLearner's optical-flow ("position") and appearance-flow ("transform") networks."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from endosfm3d.geometry import warp_by_flow
from endosfm3d.models.flow.occlusion import occlusion_mask, splat_weights
from endosfm3d.models.flow.pair_net import PairEncoderDecoder
from endosfm3d.models.flow.position import PositionNet, upsample_flow
from endosfm3d.models.flow.transform import TransformNet, refine_target

__all__ = [
    "AppearanceFlow",
    "AppearanceFlowOutput",
    "PairEncoderDecoder",
    "PositionNet",
    "TransformNet",
    "occlusion_mask",
    "refine_target",
    "splat_weights",
    "upsample_flow",
]


@dataclass
class AppearanceFlowOutput:
    """Everything the AF-SfMLearner losses need for one (target, source) pair.

    All full-resolution tensors are (B, C, H, W) at the target's size; S = number of scales.

    Attributes:
        flows: S flows (B, 2, H / 2**s, W / 2**s) on the target grid pointing into the source,
            in full-resolution pixels (for the position smoothness at scale s).
        registrations: S images (B, 3, H, W): the source warped onto the target with the
            flow of scale s upsampled (``warp_by_flow``).
        visibility: (B, 1, H, W) occlusion mask V on the target grid from the scale-0
            reverse flow, 1 = visible; no gradient.
        transforms: S appearance residuals upsampled to (B, 3, H, W).
        refined: S refined targets ``clamp(target + transform_s * V, 0, 1)``.
    """

    flows: list[Tensor]
    registrations: list[Tensor]
    visibility: Tensor
    transforms: list[Tensor]
    refined: list[Tensor]

    def chunk(self, n: int) -> list[AppearanceFlowOutput]:
        """Split a batched output into ``n`` outputs along the batch dimension."""

        def split(tensors: list[Tensor]) -> list[list[Tensor]]:
            return list(zip(*(t.chunk(n) for t in tensors)))

        return [
            AppearanceFlowOutput(list(f), list(r), v, list(t), list(c))
            for f, r, v, t, c in zip(
                split(self.flows),
                split(self.registrations),
                self.visibility.chunk(n),
                split(self.transforms),
                split(self.refined),
            )
        ]


class AppearanceFlow(nn.Module):
    """The position and transform nets with the occlusion mask, run as AF-SfMLearner does.

    For a pair: flows target->source from ``position(target, source)``; registrations of the
    clean source; V from the reverse flow ``position(source, target)`` at scale 0 (computed
    without gradient: only its thresholded mask is used); appearance residuals from
    ``transform(registration_0, target)``; refined targets.

    The registration is detached before it enters the transform net, so the position net is
    trained only by the losses on ``flows`` / ``registrations`` (in AF-SfMLearner it is
    stepped by its own optimiser and sees no gradient from the transform branch).

    Args:
        position: :class:`PositionNet`.
        transform: :class:`TransformNet` with the same number of scales.
        occlusion_threshold: splat weight above which a target pixel counts as visible.
    """

    def __init__(
        self, position: PositionNet, transform: TransformNet, occlusion_threshold: float = 0.95
    ):
        super().__init__()
        if position.num_scales != transform.num_scales:
            raise ValueError(
                f"position ({position.num_scales}) and transform ({transform.num_scales}) "
                "nets must have the same number of scales"
            )
        self.position = position
        self.transform = transform
        self.occlusion_threshold = occlusion_threshold
        self.num_scales = position.num_scales

    def forward(
        self,
        target: Tensor,
        source: Tensor,
        target_aug: Tensor | None = None,
        source_aug: Tensor | None = None,
    ) -> AppearanceFlowOutput:
        """Run the flow branch on one pair.

        Args:
            target, source: (B, 3, H, W) clean images in [0, 1], used for warping, for the
                transform net's input and for the refined target.
            target_aug, source_aug: optional colour-augmented copies fed to the position net
                (AF-SfMLearner's ``color_aug``); default the clean images.
        """
        target_aug = target if target_aug is None else target_aug
        source_aug = source if source_aug is None else source_aug
        size = tuple(target.shape[-2:])
        # geometry in float32 even under bf16 autocast (bf16 splat indices go out of bounds)
        flows = [f.float() for f in self.position(target_aug, source_aug)]
        with torch.no_grad():
            reverse = self.position(source_aug, target_aug)[0].float()
        with torch.autocast(target.device.type, enabled=False):
            registrations = [warp_by_flow(source.float(), upsample_flow(f, size)) for f in flows]
            visibility = occlusion_mask(upsample_flow(reverse, size), self.occlusion_threshold)
        transforms = [
            F.interpolate(t.float(), size=size, mode="bilinear", align_corners=False)
            for t in self.transform(registrations[0].detach(), target)
        ]
        refined = [refine_target(target, t, visibility) for t in transforms]
        return AppearanceFlowOutput(flows, registrations, visibility, transforms, refined)
