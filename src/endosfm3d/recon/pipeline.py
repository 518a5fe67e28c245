"""The reconstruction pipeline: video -> depth maps, intrinsics, trajectory, point cloud.

:func:`reconstruct` streams the selected frames twice and keeps only small per-frame
results in memory:

1. (optional) test-time refinement on a pool of frame samples (:mod:`endosfm3d.recon.refine`);
2. inference in batches: depth of every frame (written at once as 16-bit PNG and as a
   colour map), the relative motion of consecutive frames (and of frames two apart for
   the consistency check), and the per-pair K;
3. trajectory: chained relative poses, optionally checked against the skip-one
   predictions (:mod:`endosfm3d.recon.trajectory`);
4. fusion: the depth PNGs are read back with the frames' colours, filtered by multi-view
   consistency and accumulated in a voxel grid (:mod:`endosfm3d.recon.fusion`); optional
   TSDF mesh;
5. the preview sheet and the JSON summaries.

Everything is written into a temporary folder next to ``out_dir`` that replaces it at the
end; on any error or SIGTERM it is removed and nothing is left behind, and only an empty
folder or an earlier reconstruction is ever replaced (:mod:`endosfm3d.recon.output`). Every
option is checked before any work (:func:`check_options`), and a run whose point cloud comes
out empty is an error, not a result.

Output folder:

=========================== ============================================================
``depth/NNNNNN.png``        uint16 depth, 0.01 mm per count (:data:`io.DEPTH_UNIT_MM`),
                            0 = invalid; at the network's input size; NNNNNN = frame index
``depth_color/NNNNNN.png``  colour-mapped depth (inverse depth, fixed scale per video)
``frames/NNNNNN.jpg``       the RGB frame the network saw (its input size), for the viewer
``mask.png``                the endoscope mask used (255 = tissue), network input size
``intrinsics.json``         K used, per-pair predictions, robust per-sequence estimate
``trajectory_tum.txt``      ``timestamp tx ty tz qx qy qz qw`` camera-to-world per frame
``trajectory_c2w.txt``      the same poses as 16 row-major numbers per line
``cloud.ply``               fused coloured point cloud
``mesh.ply``                TSDF mesh (``mesh=True``, needs Open3D)
``preview.png``             frames, depths, top view of the trajectory, cloud rendering
``reconstruction.json``     options, units, frame selection, timings, refinement and
                            trajectory-consistency reports, cloud statistics
=========================== ============================================================

A hidden marker file, ``.endosfm3d-reconstruction`` (:data:`endosfm3d.recon.output.MARKER`),
says the folder is a reconstruction: ``overwrite=true`` replaces only such folders.

Units: depth, trajectory and cloud share the depth network's units (mm under the
``disp_to_depth`` convention); monocular SfM recovers them only up to an unknown scale.
The trajectory and the cloud are expressed in the first selected frame's camera
(x right, y down, z forward).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from endosfm3d.calibration import (
    CALIBRATION_METHODS,
    MOTION_REFINEMENT,
    TEST_TIME_UNEXPLAINED_FRACTION,
    IdentifiabilityReport,
    check_flag,
    check_passes,
    check_unexplained_fraction,
    check_zoom_knots,
    focal_identifiability,
    parse_gaps,
)
from endosfm3d.callbacks.images import to_uint8
from endosfm3d.data.base import resize_image
from endosfm3d.data.folder import folder_intrinsics
from endosfm3d.geometry import MAX_DEPTH, MIN_DEPTH, invert_pose, scale_intrinsics
from endosfm3d.metrics import accumulate_trajectory, intrinsics_dict, intrinsics_parameters
from endosfm3d.models.pose.intrinsics_estimate import aggregate_intrinsics
from endosfm3d.progress import progress_bar
from endosfm3d.recon import io
from endosfm3d.recon.fusion import (
    TSDFMesh,
    VoxelCloud,
    consistent_pixels,
    frame_points,
    remove_statistical_outliers,
    require_open3d,
)
from endosfm3d.recon.output import check_output, staged_output
from endosfm3d.recon.predictor import Predictor, resolve_device
from endosfm3d.recon.preview import colorize_depth, depth_range, write_preview
from endosfm3d.recon.refine import refine
from endosfm3d.recon.source import (
    MASK_SAMPLES,
    FrameSource,
    detect_endoscope_mask,
    read_mask,
    select_frames,
)
from endosfm3d.recon.trajectory import consistent_relative_poses
from endosfm3d.track_calibration import TooFewTracks, TrackCalibration

log = logging.getLogger(__name__)

MASK_CHOICES = ("auto", "none")
# automatic voxel size: this fraction of the median depth of the first inference batch
AUTO_VOXEL_FRACTION = 0.005


@dataclass
class ReconstructOptions:
    """Settings of :func:`reconstruct`, and the schema of ``conf/reconstruct.yaml``: each
    default is written here only (``python -m endosfm3d.reconstruct`` takes every field but
    ``size`` as ``key=value``; an unknown key is an error).

    Attributes:
        size: (H, W) the predictor expects; frames are resized to it. None: native size.
        stride, start, end: frame selection, every stride-th frame in [start, end); ints are
            frames, strings like "12.5s" seconds (:func:`endosfm3d.recon.source.select_frames`).
        batch_size: frames per inference batch.
        K: [fx, fy, cx, cy] in pixels of the input frames, used instead of predictions
            (finite, fx, fy > 0, principal point inside the frame); None: the model's
            prediction, or fx = fy = 0.8 W centred when it predicts none.
        mask: "auto" (detected endoscope disc), "none", or a mask image (white = tissue).
        mask_threshold: brightness threshold of the mask detection.
        min_depth, max_depth: depths outside the open interval are invalid (depth-network
            units, mm); None: the predictor's ``depth_range``, for a trained network its
            ``disp_to_depth`` range (the checkpoint's ``model.min_depth``, ``model.max_depth``),
            else :data:`endosfm3d.geometry.MIN_DEPTH` / :data:`~endosfm3d.geometry.MAX_DEPTH`.
        consistency_tol, consistency_views: multi-view check, relative depth tolerance and
            neighbours that must agree (0 views disables it).
        voxel_size, max_points: voxel grid of the cloud (depth units); voxel_size None is
            ``AUTO_VOXEL_FRACTION`` of the median depth (monocular depth has no fixed scale).
        outlier_neighbours, outlier_std: statistical outlier removal, threshold in standard
            deviations (None disables).
        trajectory_refine: skip-one consistency check of the relative poses (flags and
            averages outliers).
        rot_tol_deg, trans_tol: its agreement tolerances.
        refine_steps, refine_lr, refine_batch_size, refine_pool: test-time refinement of
            pose, intrinsics and depth adapters (0 steps = off).
        calibrate: for a model with a learnable camera (``model.intrinsics=global``) and no
            ``K`` given, fit this video's camera before inference, networks frozen
            (:func:`endosfm3d.calibration.calibrate_video`): a new endoscope, or a zoom, gets
            its own focal length.
        calibration_initial_focal: where that fit starts: "learned" (the model's cameras,
            their mean), "prior" (the training's initial focal) or f / W.
        calibration_frames: the fit uses at most this many consecutive selected frames (the
            middle of the selection).
        calibration_undetermined: where the identifiability report says the video does not
            determine the focal length: "keep" the model's camera (its prior for an unseen
            video; the fit is recorded, not used) or "use" the fit anyway.
        calibration_zoom_knots: a zooming video's per-frame focal (``intrinsics.json``): 0
            takes the zoom head's relative zoom (none without one), K >= 2 also fits a
            piecewise-linear correction between K knots (``calibrate_video(zoom_knots=)``);
            with ``calibration_method=tracks``, 0 fits one focal (no zoom head is read) and
            K >= 2 a piecewise-linear zoom between K knots in the tracks' bundle adjustment
            (``calibrate_from_tracks(zoom_knots=)``), relative to the calibration's first
            frame; that per-frame focal is recorded, not applied: the reconstruction uses the
            fit's one K (the first calibration frame's).
        calibration_fit_depth_contrast: also fit one contrast exponent of the depth
            (``calibrate_video(fit_depth_contrast=)``), for a depth net whose depth is
            compressed or exaggerated about the right median. It serves the focal fit only
            (recorded in ``intrinsics.json``); the depth maps and the point cloud are the
            network's.
        calibration_gaps: the frame gaps of the fitted pairs (None: the model's frame gaps).
        calibration_compose_motion: a pair wider than one frame starts from the product of the
            consecutive pairs' motions (``calibrate_video(compose_motion=)``).
        calibration_unexplained_fraction: leave out of the fit, per frame pair, this fraction
            of its pixels, those no focal of the search explains
            (``calibrate_video(unexplained_fraction=)``; 0 keeps every pixel).
        calibration_refine_motion: refine every frame pair's motion by direct alignment before
            the fit (``calibrate_video(refinement=MOTION_REFINEMENT)``).
        calibration_passes: run the fit this many times, each from the focal the one before
            ended at (``calibrate_video(passes=)``): a result that does not depend on the start.
        calibration_method: "photometric" (the default,
            :func:`endosfm3d.calibration.calibrate_video`, frame pairs, the options above) or
            "tracks" (:func:`endosfm3d.track_calibration.calibrate_from_tracks`: a bundle
            adjustment over feature tracks, the network's depth as its start; its own
            identifiability verdict decides whether the fit is used; a video with too little
            texture for it falls back to the frame pairs, with a warning, ``reconstruction.json``
            saying why). The tracks reach what frame pairs cannot on the benchmark's 40-frame
            128x160 videos (README, "Feature tracks", "The aspect", and the eval's default);
            on a 16-frame 64x80 decoded video they were 11 % off with the aspect fitted where
            the frame pairs were within 3 % (README, "The tracks by default"), so reconstruct,
            which takes any video at any size, keeps the frame pairs by default. The options
            above that name the photometric fit's stages do not apply to the tracks.
        calibration_fit_aspect: with ``calibration_method=tracks``, fit the aspect fy / fx
            too (one for the video; ``calibrate_from_tracks(fit_aspect=)``); None (the
            default) fits it with the tracks, false holds square pixels. The photometric fit
            holds the model's aspect: true is refused there.
        calibration_fit_principal_point: with ``calibration_method=tracks``, also fit the
            principal point (one for the video), else held at the image centre. Where a
            track fit is used, the model's camera takes its whole K.
        colmap_check: also run COLMAP's self-calibration (:mod:`endosfm3d.baselines.colmap`,
            ``pip install -e ".[colmap]"``) on the calibration's frames at their native size,
            from the focal the reconstruction started from, and record its focal beside the
            one used (``intrinsics.json`` ``colmap``), with a warning where they differ by
            more than the identifiability report's tolerance (the tracks' own with
            ``calibration_method=tracks``). COLMAP's feature tracks span
            many frames, so it can determine f where consecutive pairs cannot (README,
            "COLMAP at the benchmark's resolution").
        identifiability_gap: frame gap of the pairs the identifiability report is computed on
            (see :func:`endosfm3d.calibration.focal_identifiability`).
        viewer: open the interactive viewer (``endosfm3d.view``) on the result when done.
        viewer_port: its port.
        mesh, mesh_voxel_size: TSDF mesh via Open3D (``pip install 'endosfm3d[mesh]'``) and
            its voxel size (None: twice the point-cloud voxel).
        preview_frames: frames in the preview strip.
        device: "auto", "cpu" or "cuda" (where the frames go; the predictor owns its model).
        overwrite: replace an existing earlier reconstruction (or empty folder) at ``out``.
        binary_ply: binary (else ascii) PLY.
        seed: refinement batch draws.
        progress: progress bars (tqdm on a terminal, plain lines in a log).
    """

    size: tuple[int, int] | None = None
    stride: int = 1
    start: int | str | None = None
    end: int | str | None = None
    batch_size: int = 8
    K: Sequence[float] | None = None
    mask: str = "auto"
    mask_threshold: float = 0.08
    min_depth: float | None = None
    max_depth: float | None = None
    consistency_tol: float = 0.05
    consistency_views: int = 1
    voxel_size: float | None = None
    max_points: int = 1_000_000
    outlier_neighbours: int = 16
    outlier_std: float | None = 2.0
    trajectory_refine: bool = False
    rot_tol_deg: float = 2.0
    trans_tol: float = 0.5
    refine_steps: int = 0
    refine_lr: float = 1e-4
    refine_batch_size: int = 4
    refine_pool: int = 64
    calibrate: bool = True
    calibration_initial_focal: str = "learned"
    calibration_frames: int = 60
    calibration_undetermined: str = "keep"
    calibration_zoom_knots: int = 0
    calibration_fit_depth_contrast: bool = False
    calibration_gaps: Sequence[int] | None = None
    calibration_compose_motion: bool = False
    calibration_unexplained_fraction: float = TEST_TIME_UNEXPLAINED_FRACTION
    calibration_refine_motion: bool = False
    calibration_passes: int = 1
    calibration_method: str = "photometric"
    calibration_fit_aspect: bool | None = None
    calibration_fit_principal_point: bool = False
    colmap_check: bool = False
    identifiability_gap: int = 3
    viewer: bool = False
    viewer_port: int = 8080
    mesh: bool = False
    mesh_voxel_size: float | None = None
    preview_frames: int = 6
    device: str = "auto"
    overwrite: bool = False
    binary_ply: bool = True
    seed: int = 0
    progress: bool = True


def _resize_mask(mask: Tensor, size: tuple[int, int]) -> Tensor:
    if tuple(mask.shape) == tuple(size):
        return mask
    return F.interpolate(mask[None, None].float(), size=size, mode="nearest")[0, 0] > 0.5


def build_mask(
    source: FrameSource, indices: list[int], size: tuple[int, int], options: ReconstructOptions
) -> Tensor:
    """The (H, W) bool mask at the network size: detected, given, or all true."""
    if options.mask == "none":
        return torch.ones(size, dtype=torch.bool)
    if options.mask == "auto":
        positions = np.unique(
            np.linspace(0, len(indices) - 1, min(len(indices), MASK_SAMPLES)).round().astype(int)
        )
        mask = detect_endoscope_mask(
            (source[indices[p]] for p in positions), options.mask_threshold
        )
    else:
        mask = read_mask(options.mask)
        if tuple(mask.shape) not in (tuple(source.native_size), tuple(size)):
            raise ValueError(
                f"mask {options.mask} is {tuple(mask.shape)}; expected the frame size "
                f"{tuple(source.native_size)} or the network size {tuple(size)}"
            )
    return _resize_mask(mask, size)


def check_K(K: Sequence[float], native_size: tuple[int, int]) -> None:
    """Refuse a user K that would give a wrong (mirrored, empty, singular) reconstruction.

    Args:
        K: [fx, fy, cx, cy] in pixels of the input frames.
        native_size: (H, W) of the input frames.
    """
    height, width = native_size
    if len(K) != 4:
        raise ValueError(f"K must be [fx, fy, cx, cy] in pixels of the input video, got {list(K)}")
    fx, fy, cx, cy = (float(v) for v in K)
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise ValueError(f"K={list(K)} has a value that is not finite")
    if fx <= 0 or fy <= 0:
        raise ValueError(
            f"K={list(K)}: focal lengths fx, fy must be > 0 pixels (a negative one mirrors the "
            "reconstruction, zero makes it singular)"
        )
    if not (0 < cx < width and 0 < cy < height):
        raise ValueError(
            f"K={list(K)}: principal point (cx, cy) = ({cx}, {cy}) lies outside the "
            f"{width}x{height} input frames"
        )


def with_depth_range(options: ReconstructOptions, predictor) -> ReconstructOptions:
    """``options`` with ``min_depth`` / ``max_depth`` set: a None takes the predictor's
    ``depth_range`` (a network's ``disp_to_depth`` range), or the geometry's default range for
    a predictor without one."""
    low, high = getattr(predictor, "depth_range", (MIN_DEPTH, MAX_DEPTH))
    return replace(
        options,
        min_depth=low if options.min_depth is None else options.min_depth,
        max_depth=high if options.max_depth is None else options.max_depth,
    )


CALIBRATION_UNDETERMINED = ("keep", "use")


def check_options(
    options: ReconstructOptions, native_size: tuple[int, int], predictor=None
) -> None:
    """Fail before any work on options that cannot give a correct reconstruction.

    Args:
        options: the settings.
        native_size: (H, W) of the input frames.
        predictor: when given, checked to support what the options ask of it.
    """
    if options.mask not in MASK_CHOICES and not Path(options.mask).is_file():
        raise FileNotFoundError(
            f"mask={options.mask!r} is neither one of {MASK_CHOICES} nor an image file"
        )
    if options.K is not None:
        check_K(options.K, native_size)
    if options.batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {options.batch_size}")
    if None not in (options.min_depth, options.max_depth) and not (
        0 < options.min_depth < options.max_depth
    ):
        raise ValueError(
            f"need 0 < min_depth < max_depth, got {options.min_depth}, {options.max_depth}"
        )
    if predictor is not None and options.refine_steps > 0 and not hasattr(predictor, "refining"):
        raise TypeError(
            f"refine_steps > 0 needs a predictor with refining() / refinement_loss(); "
            f"{type(predictor).__name__} has none"
        )
    if options.calibration_undetermined not in CALIBRATION_UNDETERMINED:
        raise ValueError(
            f"calibration_undetermined={options.calibration_undetermined!r}; expected one of "
            f"{CALIBRATION_UNDETERMINED}"
        )
    check_zoom_knots(options.calibration_zoom_knots, "calibration_zoom_knots")
    parse_gaps(options.calibration_gaps, "calibration_gaps")
    check_unexplained_fraction(
        options.calibration_unexplained_fraction, "calibration_unexplained_fraction"
    )
    check_flag(options.calibration_refine_motion, "calibration_refine_motion")
    check_passes(options.calibration_passes, "calibration_passes")
    check_flag(options.calibration_fit_principal_point, "calibration_fit_principal_point")
    if options.calibration_fit_aspect is not None:  # None: the method's default
        check_flag(options.calibration_fit_aspect, "calibration_fit_aspect")
    for key in ("calibration_fit_aspect", "calibration_fit_principal_point"):
        if getattr(options, key) and options.calibration_method != "tracks":
            raise ValueError(
                f"{key}=true applies to calibration_method=tracks only (the frame pairs' fit "
                f"holds the model's aspect and principal point); got calibration_method="
                f"{options.calibration_method!r}"
            )
    if options.calibration_method not in CALIBRATION_METHODS:
        raise ValueError(
            f"calibration_method={options.calibration_method!r}; expected one of "
            f"{CALIBRATION_METHODS}"
        )
    if check_flag(options.colmap_check, "colmap_check"):
        from endosfm3d.baselines.colmap import import_pycolmap

        try:
            import_pycolmap()
        except ImportError as error:
            raise ImportError(f"colmap_check=true: {error}") from error
    if options.mesh:
        require_open3d()


def reconstruct(
    source: FrameSource,
    predictor: Predictor,
    out_dir: str | os.PathLike,
    options: ReconstructOptions | None = None,
    protected: Sequence = (),
) -> dict:
    """Reconstruct one video into ``out_dir`` (layout in the module docs).

    The predictor's model comes back as it went in (see ``NetworkPredictor.restoring``):
    the camera this video calibrates and the weights it refines are used for this video only.

    Args:
        source: the frames (:class:`FrameSource` or anything with ``path``, ``fps``,
            ``native_size``, ``timestamp(i)``, ``len`` and ``[i] -> (3, H, W)``).
        predictor: depth and motion (:class:`Predictor`), e.g. a
            :class:`~endosfm3d.recon.predictor.NetworkPredictor` or ground truth.
        out_dir: output folder.
        options: settings.
        protected: more paths the run reads (e.g. the checkpoint), kept out of ``out_dir``.

    Returns:
        the summary also written to ``reconstruction.json``.
    """
    options = with_depth_range(options or ReconstructOptions(), predictor)
    out_dir = check_output(out_dir, options.overwrite, [source.path, *protected])
    check_options(options, source.native_size, predictor)
    indices = select_frames(len(source), options.start, options.end, options.stride, source.fps)
    if len(indices) < 2:
        raise ValueError(f"the selection has {len(indices)} frame; reconstruction needs at least 2")
    device = resolve_device(options.device)
    native_h, native_w = source.native_size
    height, width = options.size or source.native_size
    sx, sy = width / native_w, height / native_h
    if options.K is not None:
        K_native, K_origin = folder_intrinsics(native_h, native_w, options.K), "user"
    else:
        K_native, K_origin = folder_intrinsics(native_h, native_w), "default"
    mask = build_mask(source, indices, (height, width), options).to(device)

    def read(position: int) -> Tensor:
        return resize_image(source[indices[position]], height, width)

    summary: dict = {"input": str(source.path), "options": asdict(options)}
    # the calibration and refinement below are this video's: the predictor's model is left
    # as it came (a predictor without the method keeps nothing of one video for the next)
    restoring = getattr(predictor, "restoring", None)
    kept = restoring(options.refine_steps > 0) if restoring is not None else nullcontext()
    with kept, staged_output(out_dir, options.overwrite) as stage:
        if options.refine_steps > 0:
            started = time.perf_counter()
            report = refine(
                predictor,
                read,
                len(indices),
                scale_intrinsics(K_native, sx, sy),
                options.refine_steps,
                fixed_K=options.K is not None,
                lr=options.refine_lr,
                batch_size=options.refine_batch_size,
                pool_size=options.refine_pool,
                device=device,
                seed=options.seed,
                progress=options.progress,
            )
            summary["refinement"] = report.to_dict() | {"seconds": time.perf_counter() - started}
        calibration = None
        learns_camera = getattr(predictor, "learns_camera", False)
        if options.K is None and learns_camera:
            # the camera the model's motion is metric in, also for the point cloud
            camera_K = predictor.camera_intrinsics(height, width)
            K_native, K_origin = scale_intrinsics(camera_K, 1 / sx, 1 / sy), "model camera"
        # the calibration's frames (also COLMAP's): at most calibration_frames, centred
        count = min(len(indices), options.calibration_frames)
        first = (len(indices) - count) // 2
        # where the focal starts before this video says anything (COLMAP starts there too)
        start_fx = float(K_native[0, 0])
        if options.K is None and options.calibrate and learns_camera:
            started = time.perf_counter()
            frames = torch.stack([read(p) for p in range(first, first + count)]).to(device)
            method, fallback = options.calibration_method, None
            if method == "tracks":
                try:
                    calibration = predictor.calibrate_from_tracks(
                        frames,
                        options.calibration_initial_focal,
                        options.batch_size,
                        zoom_knots=options.calibration_zoom_knots,
                        fit_aspect=options.calibration_fit_aspect is not False,
                        fit_principal_point=options.calibration_fit_principal_point,
                    )
                    (log.info if calibration.determined else log.warning)(
                        "%s: %s", source.path, calibration.message
                    )
                except TooFewTracks as error:
                    # the frame pairs need no texture to follow
                    fallback = str(error)
                    method = "photometric"
                    log.warning("%s: %s; calibrated on its frame pairs instead", source.path, error)
            if method == "photometric":
                calibration = predictor.calibrate(
                    frames,
                    options.calibration_initial_focal,
                    zoom_knots=options.calibration_zoom_knots,
                    fit_depth_contrast=options.calibration_fit_depth_contrast,
                    gaps=options.calibration_gaps,
                    compose_motion=options.calibration_compose_motion,
                    unexplained_fraction=options.calibration_unexplained_fraction,
                    refinement=MOTION_REFINEMENT if options.calibration_refine_motion else None,
                    passes=options.calibration_passes,
                )
            start_fx = calibration.initial_focal * native_w / width
            used = calibration.determined or options.calibration_undetermined == "use"
            if used:
                predictor.use_calibration(calibration, height, width)
                K_native = scale_intrinsics(calibration.K, 1 / sx, 1 / sy)
                K_origin = "calibrated"
            else:
                log.warning(
                    "%s: the video does not determine the focal length, so the reconstruction "
                    "keeps the model's camera (fx %.2f px at %dx%d) and not the fit (%.2f px, "
                    "in intrinsics.json); calibration_undetermined=use takes the fit",
                    source.path,
                    float(camera_K[0, 0]),
                    width,
                    height,
                    float(intrinsics_parameters(calibration.K)[0]),
                )
                K_origin = "model camera (calibration not determined)"
            summary["calibration"] = {
                # the fit that ran ("photometric" where the tracks fell back, "fallback" why)
                "method": method,
                "fallback": fallback,
                "frames": [indices[first], indices[first + count - 1]],
                "seconds": time.perf_counter() - started,
                "used": used,
            }
        K_guess = scale_intrinsics(K_native, sx, sy).to(device)
        inference = _infer(predictor, read, indices, mask, stage, options, device, K_guess)
        summary["inference"] = inference.timing

        K_pairs = scale_intrinsics(inference.K_pairs, 1 / sx, 1 / sy)
        intrinsics = {
            "units": (
                "pixels of the input frames, continuous coordinates "
                "(centre of column j at u = j + 0.5)"
            ),
            "input_size": [native_h, native_w],
            "model_size": [height, width],
            "per_pair": [],
            "sequence_estimate": None,
        }
        if predictor.predicts_intrinsics:
            K_estimate, spread = aggregate_intrinsics(K_pairs)
            intrinsics["per_pair"] = [
                {"frames": [indices[k], indices[k + 1]], **intrinsics_dict(K)}
                for k, K in enumerate(K_pairs)
            ]
            intrinsics["sequence_estimate"] = intrinsics_dict(K_estimate) | {
                "method": "median over the frame pairs",
                "spread": spread,
                "spread_units": (
                    "p_mad_std = 1.4826 x median absolute deviation, p_iqr = 75th - 25th percentile"
                ),
            }
            if options.K is None:
                K_native, K_origin = K_estimate, "predicted"
        if K_origin == "default":
            log.warning(
                "no K given and the model does not predict K: using fx = fy = 0.8 W, centred"
            )
        K_model = scale_intrinsics(K_native, sx, sy)
        intrinsics |= {
            "source": K_origin,
            "K": intrinsics_dict(K_native),
            "K_model": intrinsics_dict(K_model),
        }
        if calibration is not None:
            scale = native_w / width
            intrinsics["calibration"] = calibration.to_dict() | {
                "units": "pixels of the network input (model_size)",
                "focal_per_frame_input_px": [float(f) * scale for f in calibration.focal_per_frame],
            }
        # the photometric fit carries the frame pairs' report; the tracks' verdict is their own
        # (in intrinsics.json "calibration"), beside the pairs' report computed here
        report = getattr(calibration, "identifiability", None)
        if report is None:
            report = _identifiability(stage, indices, inference, K_model, options)
        intrinsics["identifiability"] = report.to_dict() | {"computed_on": "network input size"}
        summary["identifiability"] = {
            "determined": report.determined,
            "focal_tolerance_percent": report.focal_tolerance,
            "pair_spread_percent": report.pair_spread,
            "message": report.message,
        }
        (log.info if report.determined else log.warning)("%s: %s", source.path, report.message)
        if options.colmap_check:
            # COLMAP is compared with the verdict that decided the focal: the tracks' own where
            # they fitted it (its determined and focal_tolerance), else the frame pairs' report
            verdict = calibration if isinstance(calibration, TrackCalibration) else report
            intrinsics["colmap"] = _colmap_check(
                source, indices[first : first + count], start_fx, K_native, verdict
            )
            summary["colmap"] = intrinsics["colmap"]
        io.write_json(stage / "intrinsics.json", intrinsics)

        rel = invert_pose(inference.T_next_from_this.double())
        if options.trajectory_refine:
            rel, report = consistent_relative_poses(
                rel, invert_pose(inference.T_skip.double()), options.rot_tol_deg, options.trans_tol
            )
            summary["trajectory_consistency"] = report.to_dict()
        c2w = accumulate_trajectory(rel)
        timestamps = [source.timestamp(i) for i in indices]
        io.write_tum(stage / "trajectory_tum.txt", timestamps, c2w)
        io.write_matrices(stage / "trajectory_c2w.txt", c2w)

        voxel_size = options.voxel_size or AUTO_VOXEL_FRACTION * inference.median_depth
        points, colours, cloud_info = _fuse(
            read, len(indices), stage, indices, c2w, K_model, voxel_size, options
        )
        if len(points) == 0:
            raise ValueError(
                f"the fused point cloud of {source.path} is empty ({cloud_info['valid_pixels']} "
                f"pixels in ({options.min_depth}, {options.max_depth}) inside the mask, "
                f"{cloud_info['consistent_pixels']} consistent); check min_depth / max_depth, "
                "mask, consistency_tol and K; nothing was written"
            )
        io.write_ply(stage / "cloud.ply", points, colours, binary=options.binary_ply)
        summary["cloud"] = cloud_info

        labels = [f"frame {indices[p]}" for p in inference.preview_positions]
        write_preview(
            stage / "preview.png",
            inference.preview_frames,
            inference.preview_depths,
            labels,
            c2w,
            points,
            colours,
            inference.depth_limits,
            title=f"{Path(source.path).name}: {len(indices)} frames, K {K_origin}",
        )
        cv2.imwrite(str(stage / "mask.png"), mask.cpu().numpy().astype(np.uint8) * 255)
        summary |= {
            "frames": {
                "count": len(indices),
                "first": indices[0],
                "last": indices[-1],
                "stride": options.stride,
                "fps": source.fps,
            },
            "units": {
                "depth_png": f"{io.DEPTH_UNIT_MM} mm per count, 0 = invalid",
                "geometry": "depth-network units (mm under disp_to_depth), up to the unknown "
                "monocular scale; frame: first selected camera, x right, y down, z forward",
                "timestamps": "seconds" if source.fps else "frame index",
            },
            "intrinsics_source": K_origin,
        }
        io.write_json(stage / "reconstruction.json", summary)
    log.info("reconstruction written to %s", out_dir)
    return summary


def _colmap_check(
    source, frame_indices: Sequence[int], start_fx: float, K_used: Tensor, report
) -> dict:
    """COLMAP's self-calibration on ``frame_indices`` of ``source`` at its native size, from
    ``start_fx`` (pixels of the input), beside the focal the reconstruction used
    (``K_used``, input pixels); logged, and a warning where the two differ by more than the
    identifiability report's tolerance or COLMAP registered no frame."""
    from endosfm3d.baselines.colmap import self_calibrate

    frames = [to_uint8(source[i]) for i in frame_indices]
    used = float(K_used[0, 0])
    try:
        fit = self_calibrate(frames, start_fx, camera="single")
    except Exception as error:  # noqa: BLE001 - a failed cross-check must not lose the video
        log.warning(
            "%s: COLMAP's cross-check failed (%s); the reconstruction stands", source.path, error
        )
        return {"error": f"{type(error).__name__}: {error}", "used_fx": used}
    result = {
        "fx": fit.focal,
        "registered": fit.num_registered,
        "frames": [frame_indices[0], frame_indices[-1]],
        "num_frames": fit.num_frames,
        "initial_focal": start_fx,
        "seconds": fit.wall_time,
        "used_fx": used,
        "difference_percent": None if fit.focal is None else 100 * (used / fit.focal - 1),
        "units": "pixels of the input frames",
    }
    if fit.focal is None:
        log.warning(
            "%s: COLMAP registered none of frames %d-%d; no cross-check of the focal length",
            source.path,
            *result["frames"],
        )
        return result
    line = (
        f"COLMAP's self-calibration on frames {result['frames'][0]}-{result['frames'][1]}: fx "
        f"{fit.focal:.2f} px ({fit.num_registered} of {fit.num_frames} frames registered); the "
        f"reconstruction's fx {used:.2f} px is {result['difference_percent']:+.1f} % from it"
    )
    agrees = abs(result["difference_percent"]) <= report.focal_tolerance
    result["within_tolerance"] = agrees
    result["tolerance_percent"] = report.focal_tolerance
    result["reconstruction_determined"] = report.determined
    height, width = source.native_size
    suggestion = f"K=[{fit.focal:.2f},{fit.focal:.2f},{width / 2:g},{height / 2:g}]"
    if not report.determined:
        # the case the check is for: the frame pairs left f open, COLMAP's tracks may not
        log.warning(
            "%s: %s; the reconstruction's focal length is not determined by its frame pairs, "
            "COLMAP's comes from tracks over many frames: to reconstruct with it, %s",
            source.path,
            line,
            suggestion,
        )
    elif agrees:
        log.info(
            "%s: %s, within the report's tolerance (%.1f %%)",
            source.path,
            line,
            report.focal_tolerance,
        )
    else:
        log.warning(
            "%s: %s, more than the report's tolerance (%.1f %%): one of the two is wrong "
            "(COLMAP's: %s)",
            source.path,
            line,
            report.focal_tolerance,
            suggestion,
        )
    return result


def _identifiability(stage: Path, indices, inference, K_model: Tensor, options: ReconstructOptions):
    """The focal identifiability of the reconstructed geometry: depth maps read back, motion
    chained over ``options.identifiability_gap`` frames, on up to 12 pairs spread over the
    video."""
    gap = max(1, min(options.identifiability_gap, len(indices) - 1))
    firsts = range(len(indices) - gap)
    chosen = sorted(
        {firsts[round(k)] for k in np.linspace(0, len(firsts) - 1, min(12, len(firsts)))}
    )
    motions = inference.T_next_from_this.double()
    depths, transforms = [], []
    for position in chosen:
        T = torch.eye(4, dtype=torch.float64)
        for k in range(position, position + gap):
            T = motions[k] @ T
        depths.append(io.read_depth_png(stage / "depth" / _frame_name(indices[position])))
        transforms.append(T)
    K = K_model.double()
    try:
        return focal_identifiability(depths, transforms, [K] * len(depths))
    except ValueError as error:
        return IdentifiabilityReport.undetermined(f"focal length NOT determined: {error}")


@dataclass
class _Inference:
    T_next_from_this: Tensor
    T_skip: Tensor
    K_pairs: Tensor
    preview_positions: list[int]
    preview_frames: list[Tensor]
    preview_depths: list[Tensor]
    depth_limits: tuple[float, float]
    median_depth: float
    timing: dict


def _frame_name(index: int) -> str:
    return f"{index:06d}.png"


@torch.no_grad()
def _infer(
    predictor, read, indices, mask, stage: Path, options: ReconstructOptions, device, K: Tensor
) -> _Inference:
    """Depth maps to disk; relative motion, K and preview thumbnails in memory.

    ``K`` (3, 3): the given or default K at the network size, for models that predict none.
    """
    (stage / "depth").mkdir()
    (stage / "depth_color").mkdir()
    (stage / "frames").mkdir()
    n = len(indices)
    preview = sorted(
        set(np.linspace(0, n - 1, min(options.preview_frames, n)).round().astype(int).tolist())
    )
    motions, skips, Ks = [], [], []
    frames_shown, depths_shown = [], []
    limits = median_depth = None
    tail = None
    started = time.perf_counter()
    bar = progress_bar(total=n, desc="depth + motion", unit="frame", disable=not options.progress)
    for start in range(0, n, options.batch_size):
        positions = list(range(start, min(start + options.batch_size, n)))
        images = torch.stack([read(p) for p in positions]).to(device)
        depth = predictor.depth(images).float()
        valid = (depth > options.min_depth) & (depth < options.max_depth) & mask
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        if limits is None:
            limits = depth_range(depth)
            valid_depths = depth[depth > 0]
            median_depth = float(valid_depths.median()) if len(valid_depths) else options.max_depth
        for p, d in zip(positions, depth):
            io.write_depth_png(stage / "depth" / _frame_name(indices[p]), d)
            colour = colorize_depth(d, *limits)
            cv2.imwrite(str(stage / "depth_color" / _frame_name(indices[p])), colour[..., ::-1])
            rgb = to_uint8(images[p - start])
            cv2.imwrite(str(stage / "frames" / f"{indices[p]:06d}.jpg"), rgb[..., ::-1])
            if p in preview:
                frames_shown.append(images[p - start].cpu())
                depths_shown.append(d.cpu())
        sequence = images if tail is None else torch.cat([tail, images])
        carried = len(sequence) - len(images)
        second = torch.arange(max(carried, 1), len(sequence))
        if len(second):
            T, K_pair = predictor.motion(
                sequence[second - 1], sequence[second], K.expand(len(second), 3, 3)
            )
            motions.append(T.double().cpu())
            Ks.append(K_pair.float().cpu())
        second = torch.arange(max(carried, 2), len(sequence))
        if options.trajectory_refine and len(second):
            T_skip, _ = predictor.motion(
                sequence[second - 2], sequence[second], K.expand(len(second), 3, 3)
            )
            skips.append(T_skip.double().cpu())
        tail = sequence[-2:]
        bar.update(len(positions))
    bar.close()
    seconds = time.perf_counter() - started
    empty = torch.zeros(0, 4, 4, dtype=torch.float64)
    return _Inference(
        T_next_from_this=torch.cat(motions),
        T_skip=torch.cat(skips) if skips else empty,
        K_pairs=torch.cat(Ks),
        preview_positions=preview,
        preview_frames=frames_shown,
        preview_depths=depths_shown,
        depth_limits=limits,
        median_depth=median_depth,
        timing={"seconds": seconds, "frames_per_second": n / seconds, "device": str(device)},
    )


def _fuse(
    read,
    n: int,
    stage: Path,
    indices,
    c2w: Tensor,
    K: Tensor,
    voxel_size: float,
    options: ReconstructOptions,
):
    """Read the depth maps back, filter, accumulate; returns points, colours and statistics."""
    cloud = VoxelCloud(voxel_size, options.max_points)
    mesh = None
    if options.mesh:
        mesh = TSDFMesh(options.mesh_voxel_size or 2 * voxel_size, max_depth=options.max_depth)
    depths: dict[int, Tensor] = {}

    def depth_at(position: int) -> Tensor:
        if position not in depths:
            depths[position] = io.read_depth_png(stage / "depth" / _frame_name(indices[position]))
        return depths[position]

    K = K.float()
    kept = total = 0
    for p in progress_bar(range(n), desc="fusion", unit="frame", disable=not options.progress):
        neighbours = (
            [q for q in (p - 1, p + 1) if 0 <= q < n] if options.consistency_views > 0 else []
        )
        depth = depth_at(p)
        keep = consistent_pixels(
            depth,
            c2w[p],
            K,
            [depth_at(q) for q in neighbours],
            [c2w[q] for q in neighbours],
            options.consistency_tol,
            options.consistency_views,
        )
        image = read(p)
        points, colours = frame_points(depth, image, c2w[p], K, keep)
        cloud.add(points, colours)
        if mesh is not None:
            mesh.integrate(image, depth * keep, c2w[p], K)
        total += int((depth > 0).sum())
        kept += int(keep.sum())
        depths.pop(p - 1, None)
    points, colours, _ = cloud.result()
    info = {
        "valid_pixels": total,
        "consistent_pixels": kept,
        "voxels": len(points),
        "voxel_size": cloud.voxel_size,
    }
    if options.outlier_std is not None:
        inlier = remove_statistical_outliers(
            points, options.outlier_neighbours, options.outlier_std
        )
        points, colours = points[inlier], colours[inlier]
        info["outliers_removed"] = int((~inlier).sum())
    info["points"] = len(points)
    if mesh is not None:
        info["mesh_vertices"] = mesh.write(stage / "mesh.ply")
    return points, colours, info
