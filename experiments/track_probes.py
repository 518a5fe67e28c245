"""Two measurements behind the track calibration's choices (README, "Affine tracks").

``python experiments/track_probes.py steps [--window 15] [--template 15]``: on every fixed-K
test video of ``+experiment=synthetic_bench`` (128x160), corners of every other frame are
tracked one frame on by pyramidal Lucas-Kanade (forward-backward checked, as the tracker
does) and then refined by the affine alignment of their patch
(:func:`endosfm3d.track_calibration._align_affine`); both are compared with where the
renderer's depth, pose and K put the point. Prints the median error, the share over 1 px and
the seconds the refinement took.

``python experiments/track_probes.py offcentre``: three rendered 40-frame videos whose
principal point is off centre (the renderer's ``intrinsics="offcentre"``), calibrated from
the renderer's depth and 0.8x the focal with the principal point held at the image centre
and fitted (``calibrate_from_tracks(fit_principal_point=True)``). Prints the focal's and the
point's errors.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from synthetic_bench import benchmark_data, scene_of  # noqa: E402

from endosfm3d.data.synthetic.storage import frame_name  # noqa: E402
from endosfm3d.track_calibration import (  # noqa: E402
    _align_affine,
    _sample,
    calibrate_from_tracks,
    normalise_illumination,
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
                warp = np.float32([[1, 0, start[i, 0, 0] - half], [0, 1, start[i, 0, 1] - half]])
                aligned = _align_affine(patch, target, warp, moved[i, 0])
                if aligned is None:
                    continue
                centre = aligned @ np.array([half, half, 1.0], np.float32)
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    steps = commands.add_parser("steps")
    steps.add_argument("--window", type=int, default=15, help="Lucas-Kanade window (px)")
    steps.add_argument("--template", type=int, default=15, help="affine patch (px)")
    commands.add_parser("offcentre")
    args = parser.parse_args(argv)
    if args.command == "steps":
        step_errors(args.window, args.template)
    else:
        off_centre()


if __name__ == "__main__":
    main()
