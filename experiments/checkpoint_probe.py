"""Is a synthetic-data checkpoint's depth good enough to calibrate against?

    python experiments/checkpoint_probe.py CKPT [--split val] [--gaps 1,3] [--every 7]
        [--depth-panels PNG]

Two tables for the checkpoint's own synthetic data (its run config's ``data``):

* **depth per scene**: median-scaled AbsRel, and how the predicted log depth relates to the
  true one per image: the slope of log(pred) on log(gt) (1: the right contrast; below 1
  compressed, above 1 exaggerated, below 0 inverted), their correlation, and the 1-99 %
  depth range (max / min) of prediction and truth;
* **geometry per scene**: which network fails. The photometric error (SSIM + L1, the
  objective's) of frame pairs at the model's gap, warped with each mix of the checkpoint's
  and the true depth and motion: no motion, model depth and motion, model depth with the true
  motion, the true depth with the model's motion, and the truth (the data's floor). A depth
  that explains the pair with the true motion while the model's own motion explains it no
  better than no motion points at the pose net;
* **calibration**: :func:`endosfm3d.calibration.calibrate_video` on every fixed-K video of
  the split with the checkpoint's depth and motion, from 0.65x and from 1.25x the true focal:
  the focal error reached and the identifiability report (tolerance, pair spread, pairs at
  the search edge, determined or not).

With ``--depth-panels PNG``, one row per scene (its first video's middle frame): the image,
the true log depth, the median-scaled predicted log depth on the truth's colour range, and
the log ratio of the two (white: right; red: too far; blue: too near; black: no ground
truth), for looking at where a depth goes wrong.

A model of any intrinsics row works (the fit replaces its K). Runs on the CPU in minutes.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from hydra.utils import instantiate
from torch import Tensor

from endosfm3d.calibration import MOTION_REFINEMENT, calibrate_video
from endosfm3d.checkpoint import load_model
from endosfm3d.data.synthetic.datamodule import scene_label
from endosfm3d.data.synthetic.storage import ensure_sequence, read_sequence
from endosfm3d.geometry import relative_pose, warp_image
from endosfm3d.losses import photometric_error
from endosfm3d.metrics import align_depth, depth_errors

START_FACTORS = (0.65, 1.25)
# the log ratio pred / gt at which depth_panel's ratio column saturates (a factor of e)
PANEL_RATIO_LIMIT = 1.0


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


@torch.no_grad()
def depth_table(model, videos, every: int) -> list[str]:
    """Markdown rows of :func:`log_depth_agreement` per scene (medians over images) for
    ``videos``, each a :class:`~endosfm3d.data.synthetic.SyntheticSequence`."""
    by_scene: dict[str, list[dict]] = {}
    for video in videos:
        for index in range(0, len(video.images), every):
            pred = model.predict_depth(video.images[index : index + 1])[1][0][0, 0]
            gt = video.depths[index, 0]
            valid = gt > 0
            by_scene.setdefault(scene_label(video.config), []).append(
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


def _colour(values: np.ndarray, lo: float, hi: float, colormap: int) -> np.ndarray:
    unit = np.clip((values - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return cv2.applyColorMap((unit * 255).round().astype(np.uint8), colormap)


def depth_panel(image: Tensor, pred: Tensor, gt: Tensor) -> np.ndarray:
    """One row of ``--depth-panels`` (H, 4 W, 3) uint8 BGR: the image (3, H, W) in [0, 1],
    the true log depth, the predicted log depth scaled by median(gt) / median(pred) on the
    truth's colour range, and log(pred / gt) on a diverging scale (white 0, red pred too far,
    blue too near, saturating at +-:data:`PANEL_RATIO_LIMIT`). Pixels without ground truth
    (gt <= 0) are black in the last three."""
    valid = (gt > 0).numpy()
    scaled = pred * (gt[gt > 0].median() / pred[gt > 0].median())
    log_gt = gt.clamp_min(1e-12).log().numpy()
    log_pred = scaled.clamp_min(1e-12).log().numpy()
    lo, hi = float(log_gt[valid].min()), float(log_gt[valid].max())
    ratio = np.clip((log_pred - log_gt) / PANEL_RATIO_LIMIT, -1.0, 1.0)
    # diverging blue-white-red in BGR: |ratio| takes the other two channels down to 0
    diverging = np.full(ratio.shape + (3,), 255.0)
    diverging[..., 1] *= 1 - np.abs(ratio)
    diverging[..., 0] *= 1 - np.clip(ratio, 0, 1)
    diverging[..., 2] *= 1 - np.clip(-ratio, 0, 1)
    columns = [
        _colour(log_gt, lo, hi, cv2.COLORMAP_VIRIDIS),
        _colour(log_pred, lo, hi, cv2.COLORMAP_VIRIDIS),
        diverging.round().astype(np.uint8),
    ]
    for column in columns:
        column[~valid] = 0
    rgb = (image.permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8)
    return np.concatenate([rgb[..., ::-1], *columns], axis=1)


@torch.no_grad()
def write_depth_panels(model, videos, path: str) -> None:
    """``--depth-panels``: one :func:`depth_panel` row per scene, its first video's middle
    frame, written to ``path`` as an image."""
    rows, seen = [], set()
    for video in videos:
        name = scene_label(video.config)
        if name in seen:
            continue
        seen.add(name)
        index = len(video.images) // 2
        pred = model.predict_depth(video.images[index : index + 1])[1][0][0, 0]
        rows.append(depth_panel(video.images[index], pred, video.depths[index, 0]))
    if not cv2.imwrite(path, np.concatenate(rows, axis=0)):
        raise OSError(f"could not write the depth panels to {path}")
    print(f"depth panels ({', '.join(sorted(seen))}): {path}")


GEOMETRY_COLUMNS = (
    "no motion",
    "model",
    "model depth, true motion",
    "true depth, model motion",
    "truth",
)


@torch.no_grad()
def geometry_errors(
    model, frames: Tensor, depths: Tensor, poses: Tensor, intrinsics: Tensor, gap: int, every: int
) -> list[dict[str, float]]:
    """Per frame pair (i, i + gap), every ``every``-th i: the photometric error of the source
    warped into the target with each :data:`GEOMETRY_COLUMNS` mix of model and truth.

    The model's depth and motion share one arbitrary scale, the truth another: a mix brings
    the model's part to the truth's by the medians of the two depths. Pixels without true
    depth, or whose warp falls outside the source, are left out of every column.

    Args:
        frames: (N, 3, H, W) video; depths: (N, 1, H, W) true depth (0: none);
        poses: (N, 4, 4) true camera-to-world; intrinsics: (N, 3, 3) true K per frame.
    """
    rows = []
    for i in range(0, len(frames) - gap, every):
        j = i + gap
        target, source = frames[i : i + 1], frames[j : j + 1]
        has_depth = depths[i : i + 1] > 0
        # pixels without true depth (a lumen past the render's range) are far: filled with
        # the farthest true depth so that their warp is defined
        true_depth = torch.where(has_depth, depths[i : i + 1], depths[i][has_depth[0]].max())
        model_depth = model.predict_depth(target)[1][0]
        T_model, K_model = model.predict_motion(target, source, gap, K=intrinsics[i : i + 1])
        T_true = relative_pose(poses[j], poses[i])[None]
        scale = true_depth[has_depth].median() / model_depth[has_depth].median()
        T_scaled = T_model.clone()
        T_scaled[:, :3, 3] *= scale
        K_true, K_true_source = intrinsics[i : i + 1], intrinsics[j : j + 1]
        warps = {
            "model": (model_depth, T_model, K_model, K_model),
            "model depth, true motion": (model_depth * scale, T_true, K_true, K_true_source),
            "true depth, model motion": (true_depth, T_scaled, K_model, K_model),
            "truth": (true_depth, T_true, K_true, K_true_source),
        }
        warped, valid = {}, has_depth.clone()
        for name, (depth, T, K, K_source) in warps.items():
            warped[name], seen = warp_image(source, depth.clamp_min(1e-6), T, K, K_source)
            valid &= seen > 0
        warped["no motion"] = source
        # SSIM's 3 x 3 window: a pixel next to a left-out one is left out too
        valid = -F.max_pool2d(-valid.float(), 3, stride=1, padding=1) > 0

        rows.append(
            {
                name: float(photometric_error(warped[name], target)[valid].mean())
                for name in GEOMETRY_COLUMNS
            }
        )
    return rows


def geometry_table(model, videos, gap: int, every: int) -> list[str]:
    """Markdown rows of :func:`geometry_errors` per scene (medians over pairs)."""
    by_scene: dict[str, list[dict]] = {}
    for video in videos:
        by_scene.setdefault(scene_label(video.config), []).extend(
            geometry_errors(
                model, video.images, video.depths, video.poses, video.intrinsics, gap, every
            )
        )
    lines = [
        "| scene | pairs | " + " | ".join(GEOMETRY_COLUMNS) + " |",
        "|---|---|" + "---|" * len(GEOMETRY_COLUMNS),
    ]
    for name, rows in by_scene.items():
        medians = [float(torch.tensor([r[c] for r in rows]).median()) for c in GEOMETRY_COLUMNS]
        lines.append(f"| {name} | {len(rows)} | " + " | ".join(f"{m:.4f}" for m in medians) + " |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("val", "test"))
    parser.add_argument("--gaps", default=None, help="calibration frame gaps (default: model's)")
    parser.add_argument("--every", type=int, default=7, help="depth: every this many frames")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--skip-calibration", action="store_true", help="only the depth and geometry tables"
    )
    parser.add_argument(
        "--depth-panels", metavar="PNG", help="also write image / gt / pred / ratio panels"
    )
    parser.add_argument(
        "--refine-motion",
        action="store_true",
        help="start the calibration's pair motions by direct alignment (MOTION_REFINEMENT)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    model, config = load_model(args.ckpt)
    data = instantiate(config["data"], _convert_="partial")
    data.prepare_data()
    gaps = None if args.gaps is None else [int(g) for g in args.gaps.split(",")]
    # each video read once (frames, depth, poses, K) for all three tables
    videos = [
        read_sequence(ensure_sequence(sequence, data.cache_dir))
        for sequence in data.sequence_configs(args.split)
    ]

    print(f"depth per scene ({args.split}, every {args.every}th frame)")
    print("\n".join(depth_table(model, videos, args.every)))
    if args.depth_panels:
        write_depth_panels(model, videos, args.depth_panels)

    gap = min(abs(int(o)) for o in model.frame_ids[1:])
    print(f"\nphotometric error by geometry ({args.split}, gap {gap}, every {args.every}th pair)")
    print("\n".join(geometry_table(model, videos, gap, args.every)))

    if args.skip_calibration:
        return
    print(f"\ncalibration of the fixed-K {args.split} videos (gaps {gaps or 'of the model'})")
    print("| scene | start | f error | tolerance | pair spread | at edge | determined | time |")
    print("|---|---|---|---|---|---|---|---|")
    for video in videos:
        if video.config.intrinsics != "fixed":
            continue
        frames = video.images
        true_focal = float(video.intrinsics[0, 0, 0])
        width = frames.shape[-1]
        for factor in START_FACTORS:
            start = time.perf_counter()
            fit = calibrate_video(
                model,
                frames,
                factor * true_focal / width,
                gaps=gaps,
                refinement=MOTION_REFINEMENT if args.refine_motion else None,
            )
            report = fit.identifiability
            error = 100 * (float(fit.K[0, 0]) / true_focal - 1)
            print(
                f"| {scene_label(video.config)} | {factor:.2f}x | {error:+.1f} % | "
                f"{report.focal_tolerance:.1f} % | {report.pair_spread:.1f} % | "
                f"{report.pairs_at_edge}/{report.num_fitted_pairs} | {report.determined} | "
                f"{time.perf_counter() - start:.0f} s |",
                flush=True,
            )


if __name__ == "__main__":
    main()
