"""Does the test-time calibration depend on where it starts, and does a second pass remove that?

Calibrates the fixed-K test videos of a synthetic-benchmark checkpoint as ``endosfm3d.eval``
does (``calibrate_video`` with the networks frozen, ``--unexplained-fraction`` as the eval's
default), from each of ``--starts`` (f / W; the benchmark's 0.65x and 1.25x by default), with
``passes=--passes``: each pass starts from the focal the one before ended at. Prints every
pass's focal error per video and start, then per scene and pass the mean error from each
start and the mean gap between the starts' results (0: the fit does not depend on its start).

    python experiments/calibration_passes.py CKPT [--scenes colon-rotating,colon,abdomen]
        [--starts 0.533,1.025] [--passes 2] [--unexplained-fraction 0.3] [--threads 1]
    # 60-90 s a pass and video on one thread
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from endosfm3d.calibration import TEST_TIME_UNEXPLAINED_FRACTION, calibrate_video
from endosfm3d.checkpoint import load_model
from endosfm3d.eval import trajectory_frames

# the benchmark's wrong starts: 0.65x and 1.25x its true focal, 0.82 W
STARTS = (0.533, 1.025)


def summarise(errors: dict[tuple[str, str, float], list[float]]) -> list[str]:
    """Per scene and pass: the mean |error| (%) from each start, and the mean over the videos
    of the largest minus the smallest error the starts reached.

    Args:
        errors: (scene, video, start) -> the focal error (%) after each pass.
    """
    by_scene: dict[str, dict[str, dict[float, list[float]]]] = defaultdict(
        lambda: defaultdict(dict)
    )
    for (scene, video, start), per_pass in errors.items():
        by_scene[scene][video][start] = per_pass
    lines = []
    for scene, videos in by_scene.items():
        starts = sorted({start for per_start in videos.values() for start in per_start})
        passes = min(len(p) for per_start in videos.values() for p in per_start.values())
        for k in range(passes):
            means = [sum(abs(videos[v][s][k]) for v in videos) / len(videos) for s in starts]
            gaps = [
                max(per_start[s][k] for s in starts) - min(per_start[s][k] for s in starts)
                for per_start in videos.values()
            ]
            lines.append(
                f"{scene} pass {k + 1}: mean |error| "
                + ", ".join(f"{m:.2f} % from {s:g}" for m, s in zip(means, starts, strict=True))
                + f"; between the starts {sum(gaps) / len(gaps):.2f} points"
                f" ({len(videos)} videos)"
            )
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--scenes", default="colon-rotating,colon,abdomen")
    parser.add_argument("--starts", default=",".join(f"{s:g}" for s in STARTS))
    parser.add_argument("--passes", type=int, default=2)
    parser.add_argument(
        "--unexplained-fraction", type=float, default=TEST_TIME_UNEXPLAINED_FRACTION
    )
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    scenes = args.scenes.split(",")
    starts = [float(s) for s in args.starts.split(",")]
    model, config = load_model(args.ckpt)
    model.eval()
    datamodule = instantiate(OmegaConf.create(config["data"]))
    datamodule.setup("test")
    errors: dict[tuple[str, str, float], list[float]] = {}
    for trajectory in datamodule.trajectories():
        # names are test{i}_{scene}_{fixed|zoom}; a zooming video has no one true focal
        _, scene, kind = trajectory.name.split("_")
        if kind != "fixed" or scene not in scenes:
            continue
        frames, K = trajectory_frames(trajectory)
        true = float(K[0, 0, 0])
        for start in starts:
            started = time.perf_counter()
            fit = calibrate_video(
                model,
                frames,
                start,
                unexplained_fraction=args.unexplained_fraction,
                passes=args.passes,
            )
            per_pass = [100 * (f / true - 1) for f in fit.pass_focals]
            errors[(scene, trajectory.name, start)] = per_pass
            print(
                f"{trajectory.name} from {start:g}: "
                + " -> ".join(f"{e:+.2f}" for e in per_pass)
                + f" % (tolerance {fit.identifiability.focal_tolerance:.1f} %, "
                f"{time.perf_counter() - started:.0f} s)",
                flush=True,
            )
    for line in summarise(errors):
        print(line)


if __name__ == "__main__":
    main()
