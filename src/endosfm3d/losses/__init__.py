"""Self-supervised loss terms and the objective that weights and sums them.

The terms: photometric, smoothness and appearance flow; the objective: :class:`Objective`,
configured from ``conf/loss/``.
"""

from endosfm3d.losses.objective import (
    DisparityAnchor,
    DisparitySmoothness,
    LossTerm,
    MotionDistillation,
    Objective,
    ObjectiveInputs,
    PhotometricReprojection,
    PositionSmoothness,
    Registration,
    TransformConstraint,
    TransformSmoothness,
)
from endosfm3d.losses.photometric import (
    masked_mean,
    min_reprojection,
    photometric_error,
    ssim_dissimilarity,
)
from endosfm3d.losses.smoothness import edge_aware_smoothness, image_gradients

__all__ = [
    "DisparityAnchor",
    "DisparitySmoothness",
    "MotionDistillation",
    "LossTerm",
    "Objective",
    "ObjectiveInputs",
    "PhotometricReprojection",
    "PositionSmoothness",
    "Registration",
    "TransformConstraint",
    "TransformSmoothness",
    "edge_aware_smoothness",
    "image_gradients",
    "masked_mean",
    "min_reprojection",
    "photometric_error",
    "ssim_dissimilarity",
]
