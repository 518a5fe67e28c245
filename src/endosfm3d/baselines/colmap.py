"""COLMAP self-calibration as a baseline: the focal length from SIFT and incremental SfM.

:func:`self_calibrate` runs COLMAP (through pycolmap, ``pip install -e ".[colmap]"``) on a
frame sequence the way a user would to get the focal length: SIFT features, sequential or
exhaustive matching, incremental mapping with focal refinement, starting from a given
(wrong) focal length. :func:`score_focals` compares the recovered focals with the true
per-frame K. The command line runs both on rendered synthetic sequences
(:mod:`endosfm3d.data.synthetic`)::

    python -m endosfm3d.baselines.colmap SEQ [SEQ ...] --initial-scale 0.65 \\
        --camera single|per_image [--matching sequential|exhaustive] --out results.json

Camera model: SIMPLE_PINHOLE (one focal f, square pixels), no distortion, the principal point
fixed at the image centre (W / 2, H / 2). COLMAP puts the centre of pixel column j at
x = j + 0.5, as this project does (a SIFT keypoint on a blob centred on column j lands at
j + 0.5; ``tests/baselines/test_colmap.py`` checks it), so the principal point needs no shift.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor
from torchmetrics.functional import pearson_corrcoef

from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.data.synthetic.storage import INTRINSICS_FILE, META_FILE, read_intrinsics, read_meta
from endosfm3d.metrics import FOCAL_COLUMNS, intrinsics_error, intrinsics_parameters

INSTALL_HINT = 'pip install -e ".[colmap]"'
# one shared camera for the sequence, or one per frame (zooming video)
CAMERAS = ("single", "per_image")
MATCHINGS = ("sequential", "exhaustive")
# COLMAP's own log lines (glog) below this level are dropped unless verbose
QUIET_LOG_LEVEL = 2


def import_pycolmap():
    """The pycolmap module, or an ImportError that names the extra to install."""
    try:
        import pycolmap
    except ImportError as error:
        raise ImportError(
            f"the COLMAP baseline needs pycolmap, the optional extra: {INSTALL_HINT}"
        ) from error
    return pycolmap


@dataclass
class ColmapCalibration:
    """What COLMAP recovered from one frame sequence.

    Attributes:
        focals: per input frame, the recovered focal in pixels; None where the frame is not
            registered in the largest reconstruction.
        focal: the shared estimate, the median of the registered frames' focals (with one
            camera, that camera's focal); None when no frame was registered.
        principal_point: (cx, cy) in pixels (held at the image centre).
        image_size: (H, W).
        initial_focal: the focal COLMAP started from, in pixels.
        camera: "single" or "per_image".
        matching: "sequential" or "exhaustive".
        prior_focal: whether ``initial_focal`` was a prior focal length.
        num_models: reconstructions COLMAP made; frames outside the largest one count as
            unregistered.
        wall_time: seconds for the whole run (frames written, features, matching, mapping).
    """

    focals: list[float | None]
    focal: float | None
    principal_point: tuple[float, float]
    image_size: tuple[int, int]
    initial_focal: float
    camera: str
    matching: str
    prior_focal: bool
    num_models: int
    wall_time: float

    @property
    def num_frames(self) -> int:
        return len(self.focals)

    @property
    def num_registered(self) -> int:
        return sum(f is not None for f in self.focals)


def self_calibrate(
    frames: Sequence[np.ndarray | str | os.PathLike],
    initial_focal: float,
    camera: str = "single",
    matching: str = "sequential",
    prior_focal: bool = True,
    seed: int = 0,
    verbose: bool = False,
) -> ColmapCalibration:
    """Recover the focal length of a frame sequence with COLMAP's self-calibration.

    The frames are written as PNGs into a temporary workspace (removed afterwards); COLMAP
    extracts SIFT features, matches them (sequentially: each frame with the next 10 and
    quadratically spaced later ones; or exhaustively), and maps incrementally. Every camera is
    SIMPLE_PINHOLE, starts from ``f = initial_focal`` and has its focal refined in every
    bundle adjustment; the principal point stays at (W / 2, H / 2).

    Determinism: everything runs on the CPU with one thread and the seed given to every
    random generator COLMAP exposes (global, RANSAC, mapper, triangulator), so a repeated run
    in the same environment returns the same focals. Not deterministic: ``wall_time``; and
    results can change with the pycolmap version, its build (SIFT, Ceres, Eigen) and the CPU
    (floating-point paths), and would change on a GPU SIFT.

    Args:
        frames: the sequence in order, each an (H, W, 3) uint8 RGB array or an image path;
            all of one size.
        initial_focal: starting focal length in pixels.
        camera: "single" (one camera shared by all frames) or "per_image" (one camera, and
            so one focal, per frame: zooming video).
        matching: "sequential" or "exhaustive".
        prior_focal: mark ``initial_focal`` as a prior focal length, as COLMAP does for
            given camera parameters: two-view geometry is then also tried as calibrated
            (essential matrix), and a frame whose camera has not been refined yet is
            registered with ``initial_focal`` (P3P) before its focal is refined. Without
            the prior COLMAP estimates that frame's focal during registration instead
            (P3P over sampled focals around ``initial_focal``).
        seed: seed of COLMAP's random generators.
        verbose: keep COLMAP's informational log lines.

    Returns:
        The recovered focals, per frame and shared, and the run's settings and wall time.

    Raises:
        ImportError: pycolmap is not installed (the message names the extra).
    """
    pycolmap = import_pycolmap()
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
    if matching not in MATCHINGS:
        raise ValueError(f"matching must be one of {MATCHINGS}, got {matching!r}")
    if not initial_focal > 0:
        raise ValueError(f"initial_focal must be a positive number of pixels, got {initial_focal}")
    start = time.perf_counter()
    images = _read_frames(frames)
    height, width = images[0].shape[:2]
    centre = (width / 2, height / 2)
    names = [f"{index:06d}.png" for index in range(len(images))]
    with (
        tempfile.TemporaryDirectory(prefix="endosfm3d-colmap-") as workspace,
        _colmap_log_level(pycolmap, None if verbose else QUIET_LOG_LEVEL),
    ):
        image_dir, database = Path(workspace) / "images", Path(workspace) / "database.db"
        image_dir.mkdir()
        for name, image in zip(names, images):
            cv2.imwrite(str(image_dir / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        pycolmap.set_random_seed(seed)
        _extract_features(
            pycolmap, database, image_dir, names, camera, initial_focal, centre, prior_focal
        )
        _match(pycolmap, database, matching, seed)
        output = Path(workspace) / "sparse"
        output.mkdir()
        models = pycolmap.incremental_mapping(
            database, image_dir, output, options=_mapping_options(pycolmap, seed)
        )
        focals, principal_point = _read_largest_model(models, names, centre)
    registered = [f for f in focals if f is not None]
    return ColmapCalibration(
        focals=focals,
        focal=float(np.median(registered)) if registered else None,
        principal_point=principal_point,
        image_size=(height, width),
        initial_focal=float(initial_focal),
        camera=camera,
        matching=matching,
        prior_focal=prior_focal,
        num_models=len(models),
        wall_time=time.perf_counter() - start,
    )


def _read_frames(frames: Sequence[np.ndarray | str | os.PathLike]) -> list[np.ndarray]:
    images = []
    for index, frame in enumerate(frames):
        if isinstance(frame, str | os.PathLike):
            bgr = cv2.imread(str(frame), cv2.IMREAD_COLOR)
            if bgr is None:
                raise DatasetLayoutError(f"cannot read image {frame} (missing or corrupt)")
            frame = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(
                f"frame {index}: expected an (H, W, 3) uint8 RGB array, got {frame.dtype} "
                f"{tuple(frame.shape)}"
            )
        if images and frame.shape != images[0].shape:
            raise ValueError(
                f"frame {index} is {tuple(frame.shape)}, frame 0 {tuple(images[0].shape)}: "
                "all frames must have one size"
            )
        images.append(frame)
    if len(images) < 2:
        raise ValueError(f"self-calibration needs at least 2 frames, got {len(images)}")
    return images


@contextmanager
def _colmap_log_level(pycolmap, level: int | None) -> Iterator[None]:
    previous = pycolmap.logging.minloglevel
    if level is not None:
        pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _extract_features(pycolmap, database, image_dir, names, camera, focal, centre, prior):
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_PINHOLE"
    reader.camera_params = ",".join(repr(float(v)) for v in (focal, *centre))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    extraction.use_gpu = False
    mode = pycolmap.CameraMode.SINGLE if camera == "single" else pycolmap.CameraMode.PER_IMAGE
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=names,
        camera_mode=mode,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    # COLMAP marks given camera_params as a prior; set the flag either way, explicitly
    with pycolmap.Database.open(database) as db:
        for cam in db.read_all_cameras():
            cam.has_prior_focal_length = prior
            db.update_camera(cam)


def _match(pycolmap, database, matching: str, seed: int) -> None:
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = 1
    options.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    verification.ransac.num_threads = 1
    if matching == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.num_threads = 1
        match = pycolmap.match_sequential
    else:
        pairing = pycolmap.ExhaustivePairingOptions()
        match = pycolmap.match_exhaustive
    match(
        database,
        matching_options=options,
        pairing_options=pairing,
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )


def _mapping_options(pycolmap, seed: int):
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 1
    options.random_seed = seed
    options.mapper.num_threads = 1
    options.mapper.random_seed = seed
    options.triangulation.random_seed = seed
    options.ba_refine_focal_length = True
    options.ba_refine_principal_point = False
    options.mapper.abs_pose_refine_focal_length = True
    options.extract_colors = False
    return options


def _read_largest_model(models: dict, names: list[str], centre: tuple[float, float]):
    """Per-frame focals (None where unregistered) and the principal point of the model
    with the most registered frames (the image centre when there is none)."""
    focals: list[float | None] = [None] * len(names)
    if not models:
        return focals, centre
    index = {name: i for i, name in enumerate(names)}
    model = max(models.values(), key=lambda m: m.num_reg_images())
    principal_point = centre
    for image in model.images.values():
        if image.has_pose:
            cam = model.cameras[image.camera_id]
            focals[index[image.name]] = float(cam.focal_length)
            principal_point = (float(cam.principal_point_x), float(cam.principal_point_y))
    return focals, principal_point


def score_focals(focals: Sequence[float | None], K_true: Tensor) -> dict:
    """Focal % errors of per-frame recovered focals against the true per-frame K.

    The single recovered focal f of a frame (square pixels) is compared with both the true
    fx and fy of that frame, by :func:`endosfm3d.metrics.intrinsics_error`
    (``100 |f - true| / true``). Frames with no focal (unregistered) are failures: they are
    counted and listed, and the error statistics are over the registered frames only, so
    read them together with ``registered_fraction``.

    Args:
        focals: per frame the recovered focal in pixels, or None where unregistered.
        K_true: (F, 3, 3) true intrinsics of the same F frames, same resolution.

    Returns:
        ``num_frames``, ``num_registered``, ``registered_fraction``, ``unregistered`` (frame
        indices) and, for f in fx, fy: ``{f}_err_median``, ``{f}_err_max``, ``{f}_err_mean``
        over the registered frames (NaN when none is), and ``{f}_corr``, the Pearson
        correlation of the recovered with the true focal over the registered frames (NaN for
        fewer than 2 or when either series is constant: any fixed-K sequence, or one camera
        over a zoom).
    """
    K_true = torch.as_tensor(K_true, dtype=torch.float64)
    if K_true.ndim != 3 or K_true.shape[-2:] != (3, 3) or len(K_true) != len(focals):
        raise ValueError(
            f"K_true must be ({len(focals)}, 3, 3) for {len(focals)} focals, "
            f"got {tuple(K_true.shape)}"
        )
    registered = [i for i, f in enumerate(focals) if f is not None]
    out: dict = {
        "num_frames": len(focals),
        "num_registered": len(registered),
        "registered_fraction": len(registered) / len(focals) if focals else math.nan,
        "unregistered": [i for i, f in enumerate(focals) if f is None],
    }
    pred = torch.tensor([focals[i] for i in registered], dtype=torch.float64)
    K_pred = K_true[registered].clone()
    K_pred[:, 0, 0] = pred
    K_pred[:, 1, 1] = pred
    errors = intrinsics_error(K_pred, K_true[registered])
    true_focals = intrinsics_parameters(K_true[registered])
    for i, name in enumerate(FOCAL_COLUMNS):
        error = errors[name]
        empty = len(error) == 0
        out[f"{name}_err_median"] = math.nan if empty else float(error.median())
        out[f"{name}_err_max"] = math.nan if empty else float(error.max())
        out[f"{name}_err_mean"] = math.nan if empty else float(error.mean())
        true = true_focals[:, i]
        constant = len(pred) < 2 or bool(pred.std() == 0) or bool(true.std() == 0)
        out[f"{name}_corr"] = math.nan if constant else float(pearson_corrcoef(pred, true))
    return out


def calibrate_sequence(
    root: Path,
    initial_scale: float,
    camera: str,
    matching: str = "sequential",
    prior_focal: bool = True,
    seed: int = 0,
) -> dict:
    """Self-calibrate one rendered sequence folder from ``initial_scale`` x its mean true fx.

    Returns:
        A JSON-ready row: the folder, its render config (when it has meta.json), the true
        per-frame fx and fy, the :class:`ColmapCalibration` fields and the
        :func:`score_focals` values.
    """
    root = Path(root)
    K_true = read_intrinsics(root / INTRINSICS_FILE)
    frames = sorted((root / "images").glob("*.png"))
    if len(frames) != len(K_true):
        raise DatasetLayoutError(
            f"{root}: {len(frames)} images but {len(K_true)} lines in {INTRINSICS_FILE}"
        )
    fx_true, fy_true = intrinsics_parameters(K_true)[:, :2].unbind(-1)
    initial_focal = initial_scale * float(fx_true.double().mean())
    result = self_calibrate(
        frames, initial_focal, camera=camera, matching=matching, prior_focal=prior_focal, seed=seed
    )
    return {
        "sequence": str(root),
        "config": read_meta(root)["config"] if (root / META_FILE).is_file() else None,
        "initial_scale": initial_scale,
        "fx_true": fx_true.tolist(),
        "fy_true": fy_true.tolist(),
        **asdict(result),
        **score_focals(result.focals, K_true),
    }


def _json_ready(value):
    """NaN becomes null: JSON has no NaN."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    return value


def write_json_atomic(data, path: Path) -> None:
    """Write ``data`` to ``path`` through a temporary sibling renamed into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(
        "w", dir=path.parent, prefix=f".{path.name}.", suffix=".tmp", delete=False
    ) as f:
        json.dump(_json_ready(data), f, indent=2, allow_nan=False)
        f.write("\n")
    os.replace(f.name, path)


def _progress_line(row: dict) -> str:
    focal = "none" if row["focal"] is None else f"{row['focal']:.1f} px"
    fx_true = row["fx_true"]
    truth = f"true fx {min(fx_true):.1f}-{max(fx_true):.1f} px"
    return (
        f"{Path(row['sequence']).name}: {row['num_registered']}/{row['num_frames']} frames "
        f"registered ({row['num_models']} models), focal {focal} from "
        f"{row['initial_focal']:.1f} px ({truth}); fx error median "
        f"{row['fx_err_median']:.2f} % max {row['fx_err_max']:.2f} % mean "
        f"{row['fx_err_mean']:.2f} %, fx r {row['fx_corr']:.3f}; {row['wall_time']:.1f} s"
    )


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m endosfm3d.baselines.colmap",
        description="COLMAP self-calibration baseline on rendered synthetic sequences.",
    )
    parser.add_argument(
        "sequences",
        nargs="+",
        type=Path,
        metavar="SEQUENCE_DIR",
        help="rendered sequence folders (images/*.png, intrinsics.txt)",
    )
    parser.add_argument(
        "--initial-scale",
        type=float,
        default=0.65,
        help="COLMAP starts from this times the sequence's mean true fx (default 0.65)",
    )
    parser.add_argument("--camera", choices=CAMERAS, default="single")
    parser.add_argument("--matching", choices=MATCHINGS, default="sequential")
    parser.add_argument(
        "--no-prior-focal",
        dest="prior_focal",
        action="store_false",
        help="let COLMAP estimate each new camera's focal at registration (see self_calibrate)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results.json"))
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    try:
        pycolmap = import_pycolmap()
    except ImportError as error:
        sys.exit(f"error: {error}")
    results = {
        "pycolmap": pycolmap.__version__,
        "initial_scale": args.initial_scale,
        "camera": args.camera,
        "matching": args.matching,
        "prior_focal": args.prior_focal,
        "seed": args.seed,
        "sequences": [],
    }
    for number, root in enumerate(args.sequences, 1):
        row = calibrate_sequence(
            root, args.initial_scale, args.camera, args.matching, args.prior_focal, args.seed
        )
        results["sequences"].append(row)
        write_json_atomic(results, args.out)
        print(f"[{number}/{len(args.sequences)}] {_progress_line(row)}", flush=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
