"""Self-supervised loss terms: photometric, smoothness and the appearance-flow regularisers."""

from dataclasses import dataclass

from endosfm3d.losses.photometric import (
    masked_mean,
    min_reprojection,
    photometric_error,
    ssim_dissimilarity,
)
from endosfm3d.losses.smoothness import edge_aware_smoothness, image_gradients


@dataclass
class LossConfig:
    """Weights and switches of the training objective.

    Attributes:
        ssim_alpha: weight of SSIM in the photometric term.
        disparity_smoothness: edge-aware disparity smoothness weight.
        min_reprojection: Monodepth2's per-pixel minimum over sources (else their mean,
            as AF-SfMLearner does).
        automask: Monodepth2's automasking of static pixels (off in the AF protocol).
        transform_constraint: L_ax, appearance flow vs optical flow (AF: 0.01).
        transform_smoothness: L_rs, residual-based smoothness of the appearance flow (AF: 0.01).
        position_smoothness: optical-flow smoothness in the flow step (AF: 1e-3).
    """

    ssim_alpha: float = 0.85
    disparity_smoothness: float = 1e-4
    min_reprojection: bool = False
    automask: bool = False
    transform_constraint: float = 0.01
    transform_smoothness: float = 0.01
    position_smoothness: float = 1e-3


__all__ = [
    "LossConfig",
    "edge_aware_smoothness",
    "image_gradients",
    "masked_mean",
    "min_reprojection",
    "photometric_error",
    "ssim_dissimilarity",
]
