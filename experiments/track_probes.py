"""Three measurements behind the track calibration's choices (README, "Affine tracks" and
"The aspect").

``python experiments/track_probes.py steps [--window 15] [--template 15]``: on every fixed-K
test video of ``+experiment=synthetic_bench`` (128x160), corners of every other frame are
tracked one frame on by pyramidal Lucas-Kanade (forward-backward checked, as the tracker
does) and then refined by the affine alignment of their patch
(:func:`endosfm3d.track_calibration._align_template`); both are compared with where the
renderer's depth, pose and K put the point. Prints the median error, the share over 1 px and
the seconds the refinement took.

``python experiments/track_probes.py offcentre``: three rendered 40-frame videos whose
principal point is off centre (the renderer's ``intrinsics="offcentre"``), calibrated from
the renderer's depth and 0.8x the focal with the principal point held at the image centre
and fitted (``calibrate_from_tracks(fit_principal_point=True)``). Prints the focal's and the
point's errors.

``python experiments/track_probes.py ideal [--sequences A,B] [--square]``: on the fixed-K test
videos, the tracker's own tracks (the same tracks, the same references) with every later
observation replaced by where the renderer's depth, pose and K put the reference's point:
tracks without tracking error. Each is calibrated from the renderer's depth and 0.65x the
focal with square pixels assumed and with the aspect fitted; prints fx's and fy's errors.
``--square`` projects them with a square K (fy = fx) instead, so that the assumption holds.
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from synthetic_bench import benchmark_data, scene_of  # noqa: E402
from track_calibration import true_depths  # noqa: E402

from endosfm3d.data.base import read_image  # noqa: E402
from endosfm3d.data.synthetic.storage import frame_name  # noqa: E402
from endosfm3d.track_calibration import (  # noqa: E402
    DEFAULT_AFFINE_TEMPLATE_PX,
    DEFAULT_MAX_TRACK_LENGTH,
    FeatureTracks,
    _align_template,
    _apply,
    _sample,
    calibrate_from_tracks,
    focal_profile,
    initial_geometry,
    normalise_illumination,
    track_features,
    tracking_images,
)


def step_errors(window: int, template: int) -> None:
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    lk = {"winSize": (window, window), "maxLevel": 3, "criteria": criteria}
    half = (template - 1) / 2
    datamodule, _ = benchmark_data("synthetic_bench")
    for trajectory in datamodule.trajectories():
        if scene_of(trajectory.name)[1] != "fixed":
            continue
        dataset = trajectory.dataset
        K = dataset.intrinsics[0][0].double().numpy()
        poses = dataset.poses[0].double().numpy()
        n = len(dataset.intrinsics[0])
        root = dataset.roots[0]
        gray = [
            normalise_illumination(
                cv2.imread(str(root / "images" / frame_name(i)), cv2.IMREAD_GRAYSCALE)
            )
            for i in range(n)
        ]
        translation, affine, seconds = [], [], 0.0
        for k in range(0, n - 2, 2):
            start = cv2.goodFeaturesToTrack(gray[k], 300, 0.01, 5)
            moved, ok_forward, _ = cv2.calcOpticalFlowPyrLK(gray[k], gray[k + 1], start, None, **lk)
            back, ok_back, _ = cv2.calcOpticalFlowPyrLK(gray[k + 1], gray[k], moved, None, **lk)
            depth = _sample(torch.nan_to_num(dataset.load_depth(k)[0].double()), start[:, 0])
            # the renderer's point, moved to frame k + 1 (K in continuous pixels: +-0.5)
            rays = np.c_[start[:, 0] + 0.5, np.ones(len(start))] @ np.linalg.inv(K).T
            world = (rays * depth[:, None]) @ poses[k][:3, :3].T + poses[k][:3, 3]
            to_next = np.linalg.inv(poses[k + 1])
            seen = (world @ to_next[:3, :3].T + to_next[:3, 3]) @ K.T
            truth = seen[:, :2] / seen[:, 2:] - 0.5
            forward_backward = np.linalg.norm((back - start)[:, 0], axis=1)
            ok = (ok_forward[:, 0] == 1) & (ok_back[:, 0] == 1) & (forward_backward < 0.5)
            ok &= depth > 0
            source, target = gray[k].astype(np.float32), gray[k + 1].astype(np.float32)
            started = time.perf_counter()
            for i in np.flatnonzero(ok):
                patch = cv2.getRectSubPix(
                    source, (template, template), tuple(map(float, start[i, 0]))
                )
                warp = np.eye(3, dtype=np.float32)
                warp[:2, 2] = start[i, 0] - half
                aligned = _align_template(patch, target, warp, moved[i, 0], "affine")
                if aligned is None:
                    continue
                centre = _apply(aligned, half)
                translation.append(np.linalg.norm(moved[i, 0] - truth[i]))
                affine.append(np.linalg.norm(centre - truth[i]))
            seconds += time.perf_counter() - started
        for name, errors in (("translation", translation), ("affine", affine)):
            errors = np.array(errors)
            print(
                f"{trajectory.name:28s} {name:12s} median {np.median(errors):.3f} px, "
                f"over 1 px {100 * np.mean(errors > 1):.1f} % ({len(errors)} steps)"
            )
        print(f"{'':28s} affine refinement {seconds:.1f} s", flush=True)


def off_centre() -> None:
    from calibration_oracles import render_clean

    for scene, motion, seed in (
        ("colon", "rotating", 3),
        ("abdomen", "default", 4),
        ("colon", "default", 5),
    ):
        sequence = render_clean(
            scene, motion, seed=seed, frames=40, size=(128, 160), intrinsics="offcentre"
        )
        K = sequence.intrinsics[0].double()
        height, width = sequence.images.shape[-2:]
        offset = (
            100 * (float(K[0, 2]) - width / 2) / width,
            100 * (float(K[1, 2]) - height / 2) / height,
        )
        for fitted in (False, True):
            fit = calibrate_from_tracks(
                sequence.images, sequence.depths, 0.8 * float(K[0, 0]), fit_principal_point=fitted
            )
            print(
                f"{scene}-{motion} seed {seed}, centre {offset[0]:+.2f} / {offset[1]:+.2f} % "
                f"of W / H off; principal point {'fitted' if fitted else 'held'}: focal "
                f"{100 * (fit.focal / float(K[0, 0]) - 1):+.2f} %, point "
                f"{100 * float(fit.K[0, 2] - K[0, 2]) / width:+.2f} / "
                f"{100 * float(fit.K[1, 2] - K[1, 2]) / height:+.2f} % of W / H",
                flush=True,
            )


def exact_observations(
    tracks: FeatureTracks, depths: torch.Tensor, poses: np.ndarray, K: np.ndarray
) -> FeatureTracks:
    """``tracks`` with every observation but each track's first moved to where the point on
    its first observation's ray, at the renderer's depth, is seen through ``K`` (continuous
    pixels; the tracks' are OpenCV's, half a pixel less) from the renderer's ``poses``
    (camera to world)."""
    reference = tracks.references()
    first = tracks.frame[reference]
    uv_ref = tracks.uv[reference].astype(np.float64)
    depth = np.array([_sample(depths[f], uv_ref[i : i + 1])[0] for i, f in enumerate(first)])
    rays = np.c_[uv_ref + 0.5, np.ones(len(uv_ref))] @ np.linalg.inv(K).T
    in_ref = rays * depth[:, None]
    world = np.einsum("tij,tj->ti", poses[first, :3, :3], in_ref) + poses[first, :3, 3]
    to_frame = np.linalg.inv(poses[tracks.frame])
    seen = np.einsum("mij,mj->mi", to_frame[:, :3, :3], world[tracks.track]) + to_frame[:, :3, 3]
    projected = seen @ K.T
    uv = projected[:, :2] / projected[:, 2:] - 0.5
    uv[reference] = uv_ref
    return FeatureTracks(tracks.track, tracks.frame, uv, tracks.num_frames)


def ideal_tracks(sequences: set[str] | None, square: bool, initial: float = 0.533) -> None:
    datamodule, _ = benchmark_data("synthetic_bench")
    for trajectory in datamodule.trajectories():
        if scene_of(trajectory.name)[1] != "fixed":
            continue
        if sequences and trajectory.name not in sequences:
            continue
        dataset = trajectory.dataset
        n = len(dataset)  # the samples stop one frame short of the video (frame pairs)
        K = dataset.intrinsics[0][0].double().numpy()
        if square:
            K[1, 1] = K[0, 0]
        poses = dataset.poses[0].double().numpy()[:n]
        root = dataset.roots[0]
        frames = torch.stack([read_image(root / "images" / frame_name(i)) for i in range(n)])
        gray = tracking_images(frames)
        depths = true_depths(dataset, n).double()
        tracked = track_features(
            gray,
            max_length=DEFAULT_MAX_TRACK_LENGTH,
            affine_template_px=DEFAULT_AFFINE_TEMPLATE_PX,
        )
        tracks = exact_observations(tracked, depths, poses, K)
        height, width = gray[0].shape
        centre = (width / 2 - 0.5, height / 2 - 0.5)
        for fit_aspect in (False, True):
            fit = focal_profile(
                tracks,
                partial(initial_geometry, tracks, depths, centre=centre),
                initial * width,
                centre,
                fit_aspect=fit_aspect,
            )
            print(
                f"{trajectory.name:28s} fx / fy {K[0, 0]:.2f} / {K[1, 1]:.2f}, "
                f"{tracks.num_tracks} tracks; aspect {'fitted' if fit_aspect else 'square'}: "
                f"fx {100 * (fit.focal / K[0, 0] - 1):+.2f} %, "
                f"fy {100 * (float(fit.K[1, 1]) / K[1, 1] - 1):+.2f} %, rms {fit.rms_px:.3f} px",
                flush=True,
            )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    steps = commands.add_parser("steps")
    steps.add_argument("--window", type=int, default=15, help="Lucas-Kanade window (px)")
    steps.add_argument("--template", type=int, default=15, help="affine patch (px)")
    commands.add_parser("offcentre")
    ideal = commands.add_parser("ideal")
    ideal.add_argument("--sequences", default=None, help="comma-separated (default: all)")
    ideal.add_argument("--square", action="store_true", help="project with fy = fx")
    args = parser.parse_args(argv)
    if args.command == "steps":
        step_errors(args.window, args.template)
    elif args.command == "ideal":
        chosen = set(args.sequences.split(",")) if args.sequences else None
        ideal_tracks(chosen, args.square)
    else:
        off_centre()


if __name__ == "__main__":
    main()
