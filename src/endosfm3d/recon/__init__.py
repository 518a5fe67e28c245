"""Reconstruction from a video: depth maps, intrinsics, trajectory, fused point cloud.

Command line: ``python -m endosfm3d.reconstruct input=PATH ckpt_path=CKPT out=DIR``; the
library entry is :func:`reconstruct` with any :class:`Predictor` (see
:mod:`endosfm3d.recon.pipeline` for the output layout and units).
"""

from endosfm3d.recon.output import check_output
from endosfm3d.recon.pipeline import ReconstructOptions, check_options, reconstruct
from endosfm3d.recon.predictor import NetworkPredictor, Predictor, resolve_device
from endosfm3d.recon.source import FrameSource, detect_endoscope_mask, select_frames

__all__ = [
    "FrameSource",
    "NetworkPredictor",
    "Predictor",
    "ReconstructOptions",
    "check_options",
    "check_output",
    "detect_endoscope_mask",
    "reconstruct",
    "resolve_device",
    "select_frames",
]
