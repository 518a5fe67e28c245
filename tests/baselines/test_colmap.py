"""The COLMAP baseline recovers a known focal, shares our pixel convention, scores honestly."""

from __future__ import annotations

import json
import math
import sys
import tempfile

import cv2
import numpy as np
import pytest
import torch

from endosfm3d.baselines.colmap import INSTALL_HINT, main, score_focals, self_calibrate
from endosfm3d.data.synthetic import SequenceConfig, ensure_sequence, read_intrinsics

SKIP_REASON = f"pycolmap is not installed (the optional extra: {INSTALL_HINT})"
# the smallest sequence of the synthetic renders the test runs on: 20 frames at 128 x 160
# (at 64 x 80 COLMAP registers at most half of a 40-frame sequence, often none)
CONFIG = SequenceConfig(
    scene="abdomen",
    num_frames=20,
    height=128,
    width=160,
    intrinsics="fixed",
    specular=False,
    vignetting=False,
    seed=123,
)
INITIAL_SCALE = 0.8
# measured with pycolmap 4.2.1: 0.48 % from 0.8x and from 1.25x the true fx (130.57 px vs
# 131.2); over other 128 x 160 renders COLMAP lands 0.5-5 % off (and sometimes ~20 % off, a
# wrong minimum of forward motion). 1.5 % leaves room for other COLMAP builds and still fails
# for an unrefined focal (20 % off) or a wrong convergence.
MAX_FOCAL_ERROR = 1.5


def _K(fx, fy, cx=80.0, cy=64.0):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_score_focals_against_hand_computation():
    K_true = torch.stack([_K(100.0, 100.0), _K(110.0, 100.0), _K(120.0, 100.0), _K(130.0, 130.0)])
    score = score_focals([105.0, None, 108.0, 104.0], K_true)
    # fx errors over the registered frames 0, 2, 3: 5 %, 10 %, 20 %
    assert score["num_frames"] == 4
    assert score["num_registered"] == 3
    assert score["registered_fraction"] == 0.75
    assert score["unregistered"] == [1]
    assert score["fx_err_median"] == pytest.approx(10.0)
    assert score["fx_err_max"] == pytest.approx(20.0)
    assert score["fx_err_mean"] == pytest.approx(35.0 / 3)
    # fy errors: 5 %, 8 %, 20 %
    assert score["fy_err_median"] == pytest.approx(8.0)
    assert score["fy_err_max"] == pytest.approx(20.0)
    # Pearson r of (105, 108, 104) with the true fx (100, 120, 130): deviations from the
    # means (-2, 7, -5) / 3 and (-50, 10, 40) / 3, so r = -30 / sqrt(78 * 4200)
    assert score["fx_corr"] == pytest.approx(-30 / math.sqrt(78 * 4200))
    assert score["fx_corr"] == pytest.approx(-0.05241, abs=1e-5)


def test_score_focals_counts_failures_and_undefined_correlation():
    K_true = torch.stack([_K(100.0, 100.0)] * 3)
    nothing = score_focals([None, None, None], K_true)
    assert nothing["num_registered"] == 0 and nothing["unregistered"] == [0, 1, 2]
    assert math.isnan(nothing["fx_err_median"]) and math.isnan(nothing["fx_corr"])
    # constant truth (a fixed-K sequence): no correlation to report, errors still are
    fixed = score_focals([101.0, 99.0, 102.0], K_true)
    assert math.isnan(fixed["fx_corr"])
    assert fixed["fx_err_max"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match=r"\(2, 3, 3\)"):
        score_focals([100.0, 100.0], K_true)


def test_missing_pycolmap_names_the_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pycolmap", None)
    with pytest.raises(ImportError, match=r'pip install -e "\.\[colmap\]"'):
        self_calibrate([np.zeros((8, 8, 3), np.uint8)] * 2, 10.0)
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path), "--out", str(tmp_path / "results.json")])
    assert 'pip install -e ".[colmap]"' in str(exit_info.value.code)
    assert not (tmp_path / "results.json").exists()


@pytest.fixture(scope="module")
def pycolmap():
    return pytest.importorskip("pycolmap", reason=SKIP_REASON)


def test_colmap_pixel_centres_are_ours(pycolmap, tmp_path):
    """A SIFT keypoint on a blob centred on pixel (row i, column j) is at (j + 0.5, i + 0.5):
    COLMAP's pixel coordinates are this project's, so the principal point (W/2, H/2) needs no
    shift."""
    centres = [(40, 30), (100, 90), (120, 70)]
    rows, cols = np.mgrid[0:128, 0:160]
    image = np.full((128, 160), 30.0)
    for j, i in centres:
        image += 200.0 * np.exp(-((cols - j) ** 2 + (rows - i) ** 2) / (2 * 3.0**2))
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "blob.png"), image.astype(np.uint8))
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = 1
    pycolmap.extract_features(
        tmp_path / "db.db",
        tmp_path / "images",
        extraction_options=options,
        device=pycolmap.Device.cpu,
    )
    with pycolmap.Database.open(tmp_path / "db.db") as db:
        keypoints = db.read_keypoints(1)[:, :2]
    for j, i in centres:
        nearest = np.abs(keypoints - [j + 0.5, i + 0.5]).sum(1).min()
        assert nearest < 0.1


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    return ensure_sequence(CONFIG, tmp_path_factory.mktemp("synthetic"))


@pytest.fixture(scope="module")
def cli_results(pycolmap, sequence, tmp_path_factory):
    out = tmp_path_factory.mktemp("colmap") / "results.json"
    workspaces = tmp_path_factory.mktemp("workspaces")
    previous, tempfile.tempdir = tempfile.tempdir, str(workspaces)
    try:
        main([str(sequence), "--initial-scale", str(INITIAL_SCALE), "--out", str(out)])
    finally:
        tempfile.tempdir = previous
    return json.loads(out.read_text()), workspaces


def test_recovers_the_focal_from_a_wrong_start(cli_results, sequence):
    results, workspaces = cli_results
    (row,) = results["sequences"]
    fx_true = float(read_intrinsics(sequence / "intrinsics.txt")[0, 0, 0])
    assert row["initial_focal"] == pytest.approx(INITIAL_SCALE * fx_true)
    assert row["num_registered"] == row["num_frames"] == CONFIG.num_frames
    assert abs(row["focal"] - fx_true) / fx_true * 100 < MAX_FOCAL_ERROR
    assert row["fx_err_max"] < MAX_FOCAL_ERROR
    # one shared camera: every frame has its focal; the principal point stayed put
    assert row["focals"] == [row["focal"]] * CONFIG.num_frames
    assert row["principal_point"] == [CONFIG.width / 2, CONFIG.height / 2]
    assert row["camera"] == "single" and row["prior_focal"] is True
    assert list(workspaces.iterdir()) == []


def test_repeated_run_is_identical(cli_results, sequence):
    (row,) = cli_results[0]["sequences"]
    frames = sorted((sequence / "images").glob("*.png"))
    again = self_calibrate(frames, row["initial_focal"])
    assert again.focals == row["focals"]
    assert again.num_models == row["num_models"]
