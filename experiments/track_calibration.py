"""The focal length from feature tracks on the synthetic benchmark's fixed-K test videos.

``python experiments/track_calibration.py CKPT [--inits 0.533,1.025] [--out DIR]
[--kinds fixed,zoom --zoom-knots 4] [--sequences A,B] [--fit JSON] [--true-depth | --flat-depth]``

For every fixed-K test sequence of ``+experiment=synthetic_bench`` (the colon, abdomen and
rotating colon videos, 40 frames at 128x160) and every starting focal (f / W; the defaults are
0.65x and 1.25x the true 0.82), runs :func:`endosfm3d.track_calibration.calibrate_from_tracks`
with the checkpoint's depth network as the start, and prints each fit's focal error, its
reported tolerance and verdict, and per scene and start the mean absolute error: the
counterpart of ``experiments/synthetic_bench.py colmap`` for our own tracks. ``--true-depth``
starts from the renderer's depth instead of the network's (what the tracks alone give);
``--flat-depth`` starts every point at one depth (what a training has before its depth net
has learned anything).
``--kinds fixed,zoom --zoom-knots K`` adds the zooming test videos and fits a zoom profile of
K knots on every video: each fit is then scored per frame (mean error, and the correlation r
with the true focal, as the COLMAP row is). Writes ``DIR/track_calibration.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from synthetic_bench import SCENES, benchmark_data, scene_of  # noqa: E402

from endosfm3d.baselines.colmap import score_focals  # noqa: E402
from endosfm3d.calibration import frame_depths  # noqa: E402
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
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--true-depth", action="store_true")
    start.add_argument("--flat-depth", action="store_true")
    parser.add_argument(
        "--sequences", default=None, help="comma-separated test sequences (default: all fixed-K)"
    )
    parser.add_argument(
        "--fit",
        default="{}",
        help="keywords of calibrate_from_tracks as JSON, e.g. '{\"max_track_length\": 10}'",
    )
    parser.add_argument("--kinds", default="fixed", help="fixed, zoom or fixed,zoom")
    parser.add_argument("--zoom-knots", type=int, default=0)
    args = parser.parse_args(argv)
    fit_options = json.loads(args.fit) | {"zoom_knots": args.zoom_knots}
    kinds = set(args.kinds.split(","))
    chosen = set(args.sequences.split(",")) if args.sequences else None
    inits = [float(v) for v in args.inits.split(",")]
    model, _ = load_model(str(args.ckpt))
    model.eval()
    datamodule, _ = benchmark_data(args.experiment)
    rows = []
    for trajectory in datamodule.trajectories():
        scene, kind = scene_of(trajectory.name)
        if kind not in kinds or (chosen and trajectory.name not in chosen):
            continue
        dataset = trajectory.dataset
        K_true = dataset.intrinsics[0]  # (frames, 3, 3)
        # the dataset's samples stop one frame short of the video's end (frame pairs)
        n = len(dataset) if args.true_depth else len(K_true)
        root = dataset.roots[0]
        frames = torch.stack([read_image(root / "images" / frame_name(i)) for i in range(n)])
        if args.true_depth:
            depths = true_depths(dataset, n)
        elif args.flat_depth:
            depths = torch.ones(n, *frames.shape[-2:])
        else:
            depths = frame_depths(model, frames, 8)
        width = frames.shape[-1]
        true = float(K_true[0, 0, 0])
        for init in inits:
            started = time.perf_counter()
            fit = calibrate_from_tracks(frames, depths, init * width, **fit_options)
            per_frame = score_focals(fit.focal_per_frame.tolist(), K_true[:n])
            row = {
                "sequence": trajectory.name,
                "scene": scene,
                "kind": kind,
                "fx_err_mean": per_frame["fx_err_mean"],
                "fx_corr": per_frame["fx_corr"],
                "initial_focal": init,
                "fx_err_init": 100 * (init * width / true - 1),
                "fx_err": 100 * (fit.focal / true - 1),
                "fy_err": 100 * (float(fit.K[1, 1] / K_true[0, 1, 1]) - 1),
                # the principal point's error, % of W and H (0 where it is held at the centre
                # and the truth is centred, as on the benchmark)
                "cx_err": 100 * float(fit.K[0, 2] - K_true[0, 0, 2]) / width,
                "cy_err": 100 * float(fit.K[1, 2] - K_true[0, 1, 2]) / frames.shape[-2],
                "focal_tolerance": fit.focal_tolerance,
                "determined": fit.determined,
                "num_tracks": fit.num_tracks,
                "num_outliers": fit.num_outliers,
                "rms_px": fit.rms_px,
                "seconds": time.perf_counter() - started,
            }
            rows.append(row)
            zoom = (
                f", per frame {row['fx_err_mean']:.2f} % (r {row['fx_corr']:+.3f})"
                if args.zoom_knots
                else ""
            )
            if fit.log_aspect is not None:
                zoom += f", fy {row['fy_err']:+.2f} %"
            if fit.principal_point is not None:
                zoom += f", principal point {row['cx_err']:+.2f} / {row['cy_err']:+.2f} % of W / H"
            print(
                f"{trajectory.name} from f/W {init}: error {row['fx_err']:+.2f} %{zoom} "
                f"(tolerance {fit.focal_tolerance:.1f} %, "
                f"{'determined' if fit.determined else 'NOT determined'}), "
                f"{row['seconds']:.0f} s",
                flush=True,
            )
    # per frame: a fixed-K video's mean error is its one focal's absolute error
    summary = defaultdict(dict)
    print(
        "\n| video | "
        + " | ".join(f"from f/W {i}: mean abs error per frame (%), mean r" for i in inits)
        + " |"
    )
    print("|---|" + "---|" * len(inits))
    for kind in ("fixed", "zoom"):
        for scene in SCENES:
            cells = []
            label = scene if kind == "fixed" else f"{scene} zoom"
            for init in inits:
                chosen_rows = [
                    r
                    for r in rows
                    if (r["scene"], r["kind"], r["initial_focal"]) == (scene, kind, init)
                ]
                if not chosen_rows:
                    continue
                errors = [r["fx_err_mean"] for r in chosen_rows]
                mean = sum(errors) / len(errors)
                summary[label][str(init)] = mean
                cell = f"{mean:.2f} (max {max(errors):.2f})"
                if kind == "zoom":
                    r_mean = sum(r["fx_corr"] for r in chosen_rows) / len(chosen_rows)
                    summary[label][f"{init} r"] = r_mean
                    cell += f", r {r_mean:+.3f}"
                cells.append(cell)
            if cells:
                print(f"| {label} | " + " | ".join(cells) + " |")
    args.out.mkdir(parents=True, exist_ok=True)
    target = args.out / "track_calibration.json"
    target.write_text(
        json.dumps(
            {
                "checkpoint": str(args.ckpt),
                "true_depth": args.true_depth,
                "flat_depth": args.flat_depth,
                "fit_options": fit_options,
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
