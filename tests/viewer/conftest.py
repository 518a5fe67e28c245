"""A small synthetic reconstruction to look at: a zooming colon video reconstructed with
ground-truth depth, motion and K (the oracle predictor of ``tests/recon``)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from endosfm3d.callbacks.images import TRAJECTORY_ALIGNMENT, TRAJECTORY_FORMAT
from endosfm3d.data.synthetic.renderer import SequenceConfig, render_sequence
from endosfm3d.recon import FrameSource, ReconstructOptions, reconstruct

RECON_TESTS = Path(__file__).resolve().parents[1] / "recon"
FRAMES = 12


def _recon_helpers():
    """tests/recon/conftest.py as a module (pytest imports each conftest as ``conftest``)."""
    spec = importlib.util.spec_from_file_location("recon_test_helpers", RECON_TESTS / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def synthetic_reconstruction(tmp_path_factory):
    """(sequence, folder): 12 frames of 64x80 whose focal length changes from frame to frame."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    helpers = _recon_helpers()
    sequence = render_sequence(
        SequenceConfig(
            scene="colon", num_frames=FRAMES, height=64, width=80, intrinsics="zoom", seed=3
        )
    )
    root = tmp_path_factory.mktemp("viewer")
    video = helpers.write_video(root / "zoom_colon.mp4", sequence.images)
    source = FrameSource(video)
    out = root / "recon"
    options = ReconstructOptions(voxel_size=0.3, progress=False, device="cpu")
    reconstruct(
        source, helpers.OraclePredictor(sequence, helpers.FrameLookup(source)), out, options
    )
    torch.set_num_threads(threads)
    return sequence, out


def _write_validation(folder: Path, step: int, snippets: int = 3) -> np.ndarray:
    """An ``images/val_trajectory_step_XXXXXX.json`` as ImageLogger writes it; its GT centres."""
    rng = np.random.default_rng(step)
    gt = np.cumsum(rng.normal(size=(snippets, 3, 3)), 1)
    record = {
        "format": TRAJECTORY_FORMAT,
        "step": step,
        "frame_ids": [-1, 0, 1],
        "units": "GT pose units (mm)",
        "alignment": TRAJECTORY_ALIGNMENT,
        "gt": gt.tolist(),
        "pred": (gt + 0.1).tolist(),
    }
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "images" / f"val_trajectory_step_{step:06d}.json").write_text(json.dumps(record))
    return gt


@pytest.fixture
def write_validation():
    return _write_validation
