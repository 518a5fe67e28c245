"""The focal length from feature tracks on the synthetic benchmark's fixed-K test videos.

``python experiments/track_calibration.py CKPT [--inits 0.533,1.025] [--out DIR]``

For every fixed-K test sequence of ``+experiment=synthetic_bench`` (the colon, abdomen and
rotating colon videos, 40 frames at 128x160) and every starting focal (f / W; the defaults are
0.65x and 1.25x the true 0.82), runs :func:`endosfm3d.track_calibration.calibrate_from_tracks`
with the checkpoint's depth network as the start, and prints each fit's focal error, its
reported tolerance and verdict, and per scene and start the mean absolute error: the
counterpart of ``experiments/synthetic_bench.py colmap`` for our own tracks. ``--true-depth``
starts from the renderer's depth instead of the network's (what the tracks alone give).
Writes ``DIR/track_calibration.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from synthetic_bench import SCENES, benchmark_data, scene_of  # noqa: E402

from endosfm3d.checkpoint import load_model  # noqa: E402
from endosfm3d.data.base import read_image  # noqa: E402
from endosfm3d.data.synthetic.storage import frame_name  # noqa: E402
from endosfm3d.track_calibration import calibrate_from_tracks  # noqa: E402


def true_depths(dataset, frames: int) -> torch.Tensor:
    """The renderer's depth of every frame, its invalid pixels (the lumen's far end) set to
    the farthest valid depth."""
    depth = torch.stack([dataset.load_depth(i)[0] for i in range(frames)]).float()
    valid = torch.isfinite(depth) & (depth > 0)
    return torch.where(valid, depth, depth[valid].max())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt", type=Path)
    parser.add_argument("--inits", default="0.533,1.025", help="starting f / W, comma-separated")
    parser.add_argument("--out", type=Path, default=Path("runs/track_calibration"))
    parser.add_argument("--experiment", default="synthetic_bench")
    parser.add_argument("--true-depth", action="store_true")
    args = parser.parse_args(argv)
    inits = [float(v) for v in args.inits.split(",")]
    model, _ = load_model(str(args.ckpt))
    model.eval()
    datamodule, _ = benchmark_data(args.experiment)
    rows = []
    for trajectory in datamodule.trajectories():
        scene, kind = scene_of(trajectory.name)
        if kind != "fixed":
            continue
        dataset = trajectory.dataset
        K_true = dataset.intrinsics[0]
        # the dataset's samples stop one frame short of the video's end (frame pairs)
        n = len(dataset) if args.true_depth else len(K_true)
        root = dataset.roots[0]
        frames = torch.stack([read_image(root / "images" / frame_name(i)) for i in range(n)])
        if args.true_depth:
            depths = true_depths(dataset, n)
        else:
            with torch.no_grad():
                depths = torch.cat(
                    [model.predict_depth(frames[i : i + 8])[1][0] for i in range(0, n, 8)]
                )
        width = frames.shape[-1]
        true = float(K_true[0, 0, 0])
        for init in inits:
            started = time.perf_counter()
            fit = calibrate_from_tracks(frames, depths, init * width)
            row = {
                "sequence": trajectory.name,
                "scene": scene,
                "initial_focal": init,
                "fx_err_init": 100 * (init * width / true - 1),
                "fx_err": 100 * (fit.focal / true - 1),
                "focal_tolerance": fit.focal_tolerance,
                "determined": fit.determined,
                "num_tracks": fit.num_tracks,
                "num_outliers": fit.num_outliers,
                "rms_px": fit.rms_px,
                "seconds": time.perf_counter() - started,
            }
            rows.append(row)
            print(
                f"{trajectory.name} from f/W {init}: error {row['fx_err']:+.2f} % "
                f"(tolerance {fit.focal_tolerance:.1f} %, "
                f"{'determined' if fit.determined else 'NOT determined'}), "
                f"{row['seconds']:.0f} s",
                flush=True,
            )
    summary = defaultdict(dict)
    print("\n| scene | " + " | ".join(f"from f/W {i}: mean abs error (%)" for i in inits) + " |")
    print("|---|" + "---|" * len(inits))
    for scene in SCENES:
        cells = []
        for init in inits:
            errors = [
                abs(r["fx_err"]) for r in rows if r["scene"] == scene and r["initial_focal"] == init
            ]
            mean = sum(errors) / len(errors) if errors else math.nan
            summary[scene][str(init)] = mean
            cells.append(f"{mean:.2f} (max {max(errors):.2f})" if errors else "-")
        print(f"| {scene} | " + " | ".join(cells) + " |")
    args.out.mkdir(parents=True, exist_ok=True)
    target = args.out / "track_calibration.json"
    target.write_text(
        json.dumps(
            {
                "checkpoint": str(args.ckpt),
                "true_depth": args.true_depth,
                "rows": rows,
                "mean_abs_error": summary,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
