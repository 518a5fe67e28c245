"""How well do frames further apart determine the focal length? Exact geometry, per frame gap.

For every fixed-K test video of the synthetic benchmark, the identifiability report
(``endosfm3d.calibration.focal_identifiability``) at the video's true depth, motion and K, on
every third frame pair ``gap`` apart (``synthetic_bench.trajectory_identifiability``, as the
benchmark's ``identifiability.md`` does at the data's own gap), for each of ``--gaps``: the
focal tolerance (the focal error that costs 0.05 px) and the rotation per pair. Then each
scene's mean. No model: this is what the video allows, whatever fits it.

    python experiments/identifiability_gaps.py [--experiment synthetic_bench] [--gaps 1,3,6,10]
    # 2 min at 128x160 on one thread
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from synthetic_bench import benchmark_data, scene_of, trajectory_identifiability  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--experiment", default="synthetic_bench")
    parser.add_argument("--gaps", default="1,3,6,10")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    gaps = [int(g) for g in args.gaps.split(",")]
    if not gaps or min(gaps) < 1:
        parser.error(f"--gaps: frame gaps of at least 1, got {args.gaps!r}")
    datamodule, _ = benchmark_data(args.experiment)
    datamodule.setup("test")
    by_scene: dict[str, dict[int, list]] = defaultdict(lambda: defaultdict(list))
    for trajectory in datamodule.trajectories():
        scene, kind = scene_of(trajectory.name)
        if kind != "fixed":
            continue
        cells = []
        for gap in gaps:
            report = trajectory_identifiability(trajectory, gap)
            by_scene[scene][gap].append(report)
            cells.append(
                f"gap {gap}: tolerance {report.focal_tolerance:.1f} %, "
                f"{report.rotation_deg:.1f} deg per pair"
            )
        print(f"{trajectory.name}: " + " | ".join(cells), flush=True)
    print("| scene | " + " | ".join(f"tolerance, gap {g}" for g in gaps) + " | rotation per pair |")
    print("|---|" + "---|" * (len(gaps) + 1))
    for scene, reports in by_scene.items():
        tolerances = [statistics.fmean(r.focal_tolerance for r in reports[g]) for g in gaps]
        rotations = [statistics.fmean(r.rotation_deg for r in reports[g]) for g in gaps]
        print(
            f"| {scene} | "
            + " | ".join(f"{t:.1f} %" for t in tolerances)
            + " | "
            + " / ".join(f"{r:.1f}" for r in rotations)
            + " deg |"
        )


if __name__ == "__main__":
    main()
