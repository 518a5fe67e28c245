"""Is a synthetic-data checkpoint's depth good enough to calibrate against?

    python experiments/checkpoint_probe.py CKPT [--split val] [--gaps 1,3] [--every 7]

Two tables for the checkpoint's own synthetic data (its run config's ``data``):

* **depth per scene**: median-scaled AbsRel, and how the predicted log depth relates to the
  true one per image: the slope of log(pred) on log(gt) (1: the right contrast; below 1
  compressed, above 1 exaggerated, below 0 inverted), their correlation, and the 1-99 %
  depth range (max / min) of prediction and truth;
* **calibration**: :func:`endosfm3d.calibration.calibrate_video` on every fixed-K video of
  the split with the checkpoint's depth and motion, from 0.65x and from 1.25x the true focal:
  the focal error reached and the identifiability report (tolerance, pair spread, pairs at
  the search edge, determined or not).

A model of any intrinsics row works (the fit replaces its K). Runs on the CPU in minutes.
"""

from __future__ import annotations

import argparse
import time

import torch
from hydra.utils import instantiate

from endosfm3d.calibration import calibrate_video
from endosfm3d.checkpoint import load_model
from endosfm3d.data.base import read_image
from endosfm3d.data.synthetic.datamodule import scene_label
from endosfm3d.data.synthetic.storage import (
    INTRINSICS_FILE,
    ensure_sequence,
    frame_name,
    read_depth,
    read_intrinsics,
)
from endosfm3d.metrics import align_depth, depth_errors

START_FACTORS = (0.65, 1.25)


def log_depth_agreement(pred: torch.Tensor, gt: torch.Tensor) -> dict[str, float]:
    """How the predicted depth ``pred`` relates to the true ``gt`` (both (N,) valid pixels):
    AbsRel after the protocol's median scaling, the least-squares slope of log(pred) on
    log(gt), the correlation of the two, and each one's 1-99 % range (the ratio of the 99th
    to the 1st percentile)."""
    scaled, _ = align_depth(pred[None], gt[None], torch.ones_like(gt, dtype=torch.bool)[None])
    log_gt = gt.log() - gt.log().mean()
    log_pred = pred.log() - pred.log().mean()
    q = torch.tensor([0.01, 0.99], dtype=pred.dtype)

    def spread(x: torch.Tensor) -> float:
        low, high = torch.quantile(x, q)
        return float(high / low)

    return {
        "abs_rel": float(depth_errors(gt, scaled[0])["abs_rel"]),
        "slope": float((log_gt * log_pred).sum() / (log_gt * log_gt).sum()),
        "correlation": float((log_gt * log_pred).sum() / (log_gt.norm() * log_pred.norm())),
        "range_pred": spread(pred),
        "range_gt": spread(gt),
    }


def read_video(root, num_frames: int) -> torch.Tensor:
    """The frames (N, 3, H, W) of a rendered sequence folder."""
    return torch.stack([read_image(root / "images" / frame_name(i)) for i in range(num_frames)])


@torch.no_grad()
def depth_table(model, sequences, every: int) -> list[str]:
    """Markdown rows of :func:`log_depth_agreement` per scene (medians over images)."""
    by_scene: dict[str, list[dict]] = {}
    for sequence, root, frames in sequences:
        for index in range(0, len(frames), every):
            pred = model.predict_depth(frames[index : index + 1])[1][0][0, 0]
            gt = read_depth(root / "depth" / frame_name(index)).squeeze()
            valid = gt > 0
            by_scene.setdefault(scene_label(sequence), []).append(
                log_depth_agreement(pred[valid].double(), gt[valid].double())
            )
    lines = [
        "| scene | images | AbsRel | log slope | log correlation | range pred / gt |",
        "|---|---|---|---|---|---|",
    ]
    for name, rows in by_scene.items():
        median = {k: float(torch.tensor([r[k] for r in rows]).median()) for k in rows[0]}
        lines.append(
            f"| {name} | {len(rows)} | {median['abs_rel']:.3f} | {median['slope']:.2f} | "
            f"{median['correlation']:.2f} | {median['range_pred']:.1f} / "
            f"{median['range_gt']:.1f} |"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("val", "test"))
    parser.add_argument("--gaps", default=None, help="calibration frame gaps (default: model's)")
    parser.add_argument("--every", type=int, default=7, help="depth: every this many frames")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    model, config = load_model(args.ckpt)
    data = instantiate(config["data"], _convert_="partial")
    data.prepare_data()
    gaps = None if args.gaps is None else [int(g) for g in args.gaps.split(",")]
    sequences = []
    for sequence in data.sequence_configs(args.split):
        root = ensure_sequence(sequence, data.cache_dir)
        sequences.append((sequence, root, read_video(root, sequence.num_frames)))

    print(f"depth per scene ({args.split}, every {args.every}th frame)")
    print("\n".join(depth_table(model, sequences, args.every)))

    print(f"\ncalibration of the fixed-K {args.split} videos (gaps {gaps or 'of the model'})")
    print("| scene | start | f error | tolerance | pair spread | at edge | determined | time |")
    print("|---|---|---|---|---|---|---|---|")
    for sequence, root, frames in sequences:
        if sequence.intrinsics != "fixed":
            continue
        true_focal = float(read_intrinsics(root / INTRINSICS_FILE)[0, 0, 0])
        width = frames.shape[-1]
        for factor in START_FACTORS:
            start = time.perf_counter()
            fit = calibrate_video(model, frames, factor * true_focal / width, gaps=gaps)
            report = fit.identifiability
            error = 100 * (float(fit.K[0, 0]) / true_focal - 1)
            print(
                f"| {scene_label(sequence)} | {factor:.2f}x | {error:+.1f} % | "
                f"{report.focal_tolerance:.1f} % | {report.pair_spread:.1f} % | "
                f"{report.pairs_at_edge}/{report.num_fitted_pairs} | {report.determined} | "
                f"{time.perf_counter() - start:.0f} s |",
                flush=True,
            )


if __name__ == "__main__":
    main()
