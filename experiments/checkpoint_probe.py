"""Is a synthetic-data checkpoint's depth good enough to calibrate against?

    python experiments/checkpoint_probe.py CKPT [--split val|train|test] [--gaps 1,3] [--every 7]
        [--depth-panels PNG] [--far-profile] [--refine-motion] [--fit-depth-contrast]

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
  the focal error reached, the depth contrast fitted with ``--fit-depth-contrast`` (1.00
  without) and the identifiability report (tolerance, pair spread, pairs at the search edge,
  determined or not).

With ``--depth-panels PNG``, one row per scene (its first video's middle frame): the image,
the true log depth, the median-scaled predicted log depth on the truth's colour range, and
the log ratio of the two (white: right; red: too far; blue: too near; black: no ground
truth), for looking at where a depth goes wrong.

With ``--far-profile``, per scene, the region R where the model's median-scaled depth is over
1.5x the truth: R's photometric error with its depth multiplied by 0.25-1.4 or replaced by the
truth, under the motion the depth learns from (the pose net's, refined when the model refines)
and under the true motion; the whole image's error with R changed, as it is and with the
depth held at the model's scale again (as training holds it); the gradient on R's depth with
and without the scale's gradient (``model.detach_depth_scale``); how far the model's motion is
from the truth, and how far R lies from the lumen's hole (the pixels without a surface).
Whether the objective wants R where the model put it, and why.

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
from endosfm3d.losses import min_reprojection, photometric_error
from endosfm3d.losses.objective import DisparitySmoothness
from endosfm3d.losses.smoothness import edge_aware_smoothness
from endosfm3d.metrics import align_depth, depth_errors
from endosfm3d.metrics.pose import rotation_angles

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
        # each frame with its own K where the model takes the dataset's, as in training
        (pair,) = model.predict_motions(
            target, [source], [gap], intrinsics[i : i + 1], K_sources=[intrinsics[j : j + 1]]
        )
        T_model, K_model, K_model_source = pair.T_source_from_target, pair.K_target, pair.K_source
        T_true = relative_pose(poses[j], poses[i])[None]
        scale = true_depth[has_depth].median() / model_depth[has_depth].median()
        T_scaled = T_model.clone()
        T_scaled[:, :3, 3] *= scale
        K_true, K_true_source = intrinsics[i : i + 1], intrinsics[j : j + 1]
        warps = {
            "model": (model_depth, T_model, K_model, K_model_source),
            "model depth, true motion": (model_depth * scale, T_true, K_true, K_true_source),
            "true depth, model motion": (true_depth, T_scaled, K_model, K_model_source),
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


# the depth factors of --far-profile, and how much too far (after median scaling) a pixel must
# be to count in the model's too-far region
FAR_PROFILE_FACTORS = (0.25, 0.5, 0.7, 1.0, 1.4)
TOO_FAR_RATIO = 1.5


def hole_distances(has_depth: Tensor, region: Tensor) -> tuple[float, float] | None:
    """Median distance (pixels) to the nearest pixel without true depth (the lumen's hole,
    where no surface lies within the render's range) over ``region`` and over every pixel
    with true depth, both (1, 1, H, W) bool; None when the frame has no such pixel."""
    if bool(has_depth.all()):
        return None
    # distance of every non-zero pixel to the nearest zero one
    distance = cv2.distanceTransform(has_depth[0, 0].numpy().astype(np.uint8), cv2.DIST_L2, 5)
    distance = torch.from_numpy(distance)
    return (
        float(distance[region[0, 0]].median()),
        float(distance[has_depth[0, 0]].median()),
    )


def region_gradient(model, target, depth, pairs, pixels, region, detached: bool) -> float:
    """d(loss) / d(log depth) of the network's depth summed over ``region`` (positive: a
    farther region costs), at the motions of ``pairs`` held fixed, as a training step sees
    it: the loss is the mean over ``pixels`` of the minimum over sources of the photometric
    error, and the depth is held at the model's scale (:meth:`normalized_depth`) with that
    scale's gradient (``detached`` False, the default) or without it
    (``model.detach_depth_scale``)."""
    saved = model.detach_depth_scale
    model.detach_depth_scale = detached
    try:
        with torch.enable_grad():
            log_depth = depth.log().detach().requires_grad_(True)
            held = model.normalized_depth(log_depth.exp())
            errors = [
                photometric_error(warp_image(source, held, T, K, K_source)[0], target)
                for source, T, K, K_source, _ in pairs
            ]
            loss = torch.cat(errors, 1).min(1, keepdim=True)[0][pixels].mean()
            (grad,) = torch.autograd.grad(loss, log_depth)
    finally:
        model.detach_depth_scale = saved
    return float(grad[region].sum())


def trial_depth(
    depth: Tensor, gt: Tensor, scale: Tensor, region: Tensor, factor: float | None, unit: float
) -> Tensor:
    """The model's ``depth`` in a motion's unit (1: its own; ``scale``, the median ratio of
    ``gt`` to it: the truth's), with ``region``'s multiplied by ``factor`` (None: replaced by
    the truth, ``gt``), the rest kept."""
    base = depth * unit
    changed = gt * (unit / scale) if factor is None else base * factor
    return torch.where(region, changed, base)


@torch.no_grad()
def far_profile(model, video, every: int) -> dict[str, list[float]] | None:
    """Does the objective want the model's too-far region where the model put it?

    For every ``every``-th target frame with sources -1 and +1 (the benchmark's), the region R
    is the pixels whose median-scaled depth is over :data:`TOO_FAR_RATIO` times the truth. Its
    depth is multiplied by each :data:`FAR_PROFILE_FACTORS` (and, last, replaced by the truth),
    the rest kept; the mean over R of the minimum over sources of the photometric error is
    recorded with the motion the depth learns from in training (the pose net's, refined by
    direct alignment when the model refines) and with the true motion (the depth median-scaled
    to the truth); and with the model's motion, the mean over every pixel with true depth, as
    it is and with the changed depth held at the model's scale again, as training holds it
    (``... image`` and ``... image, rescaled``), and the weighted smoothness term at scale 0
    (``smoothness, weighted``, with such a term). Returns per row the mean over frames of each
    column; ``automask``: the fraction of R that Monodepth2's automask drops at the model's
    depth and motion; ``region gradient``: :func:`region_gradient` with the scale's gradient
    and without it, each as its mean over frames and the fraction of frames where it is
    positive; ``share``: R's fraction of the valid pixels and the number of frames with an R;
    ``motion error``: the mean angle (degrees) of the model's rotation error, of the true
    rotation, and between the model's and the true translation; and ``hole distance``:
    :func:`hole_distances` averaged
    over the frames with a hole (empty without one); None when no frame has an R."""
    frames, depths, poses, Ks = video.images, video.depths, video.poses, video.intrinsics
    columns: dict[str, list[list[float]]] = {
        name: []
        for name in (
            "model motion",
            "true motion",
            "model motion, image",
            "model motion, image, rescaled",
        )
    }
    smoothness_weight = sum(
        term.weight
        for term in model.objective.terms.values()
        if isinstance(term, DisparitySmoothness)
    )
    if smoothness_weight:
        columns["smoothness, weighted"] = []
    gradients: dict[bool, list[float]] = {False: [], True: []}
    automasked: list[float] = []
    shares, rotation_errors, direction_errors, true_rotations = [], [], [], []
    distances = []
    for i in range(1, len(frames) - 1, every):
        target, gt = frames[i : i + 1], depths[i : i + 1]
        has_depth = gt > 0
        depth = model.predict_depth(target)[1][0]
        scale = gt[has_depth].median() / depth[has_depth].median()
        region = has_depth & (depth * scale > TOO_FAR_RATIO * gt)
        if region.sum() < 20:
            continue
        shares.append(float(region.sum() / has_depth.sum()))
        distance = hole_distances(has_depth, region)
        if distance is not None:
            distances.append(distance)
        motions = {"model motion": [], "true motion": []}
        for j in (i - 1, i + 1):
            source = frames[j : j + 1]
            (pair,) = model.predict_motions(
                target, [source], [j - i], Ks[i : i + 1], K_sources=[Ks[j : j + 1]]
            )
            T, K, K_source = pair.T_source_from_target, pair.K_target, pair.K_source
            if model.motion_refinement is not None:
                T = model.motion_refinement(target, source, depth, T, K, K_source)
            motions["model motion"].append((source, T, K, K_source, 1.0))
            T_true = relative_pose(poses[j], poses[i])[None]
            rotation_errors.append(float(rotation_angles(T_true, T).rad2deg()))
            direction = F.cosine_similarity(T[:, :3, 3], T_true[:, :3, 3]).clamp(-1, 1)
            direction_errors.append(float(direction.acos().rad2deg()))
            true_rotations.append(float(rotation_angles(T_true, torch.eye(4)[None]).rad2deg()))
            motions["true motion"].append((source, T_true, Ks[i : i + 1], Ks[j : j + 1], scale))

        # per (motion, trial depth re-held at the model's scale) and factor: each source's
        # error map, one warp per source and trial depth for every row that averages it
        source_errors: dict[tuple[str, bool], list[list[Tensor]]] = {}
        for motion, rescale in (
            ("model motion", False),
            ("true motion", False),
            ("model motion", True),
        ):
            per_factor = []
            for factor in (*FAR_PROFILE_FACTORS, None):
                errors = []
                for source, T, K, K_source, unit in motions[motion]:
                    trial = trial_depth(depth, gt, scale, region, factor, unit)
                    if rescale:
                        # as training sees it: the network's depth of R changed, then held at
                        # the model's scale, which moves every other pixel a little
                        trial = model.normalized_depth(trial)
                    warped, _ = warp_image(source, trial.clamp_min(1e-6), T, K, K_source)
                    errors.append(photometric_error(warped, target))
                per_factor.append(errors)
            source_errors[motion, rescale] = per_factor
        # (row, motion, the trial depth re-held, pixels averaged)
        for name, motion, rescale, pixels in (
            ("model motion", "model motion", False, region),
            ("true motion", "true motion", False, region),
            ("model motion, image", "model motion", False, has_depth),
            ("model motion, image, rescaled", "model motion", True, has_depth),
        ):
            columns[name].append(
                [
                    float(min_reprojection(errors)[0][pixels].mean())
                    for errors in source_errors[motion, rescale]
                ]
            )
        if smoothness_weight:
            # the smoothness term at scale 0 for each trial depth, as the objective weights it
            columns["smoothness, weighted"].append(
                [
                    smoothness_weight
                    * float(
                        edge_aware_smoothness(
                            trial_depth(depth, gt, scale, region, factor, 1.0).reciprocal(), target
                        )
                    )
                    for factor in (*FAR_PROFILE_FACTORS, None)
                ]
            )
        # Monodepth2's automask, as the objective computes it, at the model's depth (the x1
        # column) and motion: it drops the pixels whose unwarped source is closer
        at_model_depth = source_errors["model motion", False][FAR_PROFILE_FACTORS.index(1.0)]
        identity = [photometric_error(source, target) for source, *_ in motions["model motion"]]
        kept = min_reprojection(at_model_depth, identity)[1] > 0
        automasked.append(float((~kept)[region].float().mean()))
        for detached in (False, True):
            gradients[detached].append(
                region_gradient(
                    model, target, depth, motions["model motion"], has_depth, region, detached
                )
            )
    if not shares:
        return None
    profile = {name: torch.tensor(rows).mean(0).tolist() for name, rows in columns.items()}
    profile["share"] = [sum(shares) / len(shares), len(shares)]
    profile["motion error"] = [
        sum(x) / len(x) for x in (rotation_errors, true_rotations, direction_errors)
    ]
    profile["hole distance"] = torch.tensor(distances).mean(0).tolist() if distances else []
    profile["automask"] = [sum(automasked) / len(automasked)]
    # per scale treatment: the mean gradient and the fraction of frames where it is positive
    profile["region gradient"] = [
        value
        for detached in (False, True)
        for value in (
            sum(gradients[detached]) / len(gradients[detached]),
            sum(g > 0 for g in gradients[detached]) / len(gradients[detached]),
        )
    ]
    return profile


def far_profile_table(model, videos, every: int) -> list[str]:
    """Markdown rows of :func:`far_profile` per scene (the first video of each that has a
    too-far region)."""
    head = " | ".join(f"x{f:g}" for f in FAR_PROFILE_FACTORS)
    lines = [
        f"| scene | frames | R share | motion | {head} | truth in R |",
        "|---|---|---|---|" + "---|" * (len(FAR_PROFILE_FACTORS) + 1),
    ]
    notes, seen = [], set()
    for video in videos:
        name = scene_label(video.config)
        if name in seen or video.config.intrinsics != "fixed":
            continue
        profile = far_profile(model, video, every)
        if profile is None:
            continue
        seen.add(name)
        share, count = profile.pop("share")
        rotation, true_rotation, direction = profile.pop("motion error")
        distance = profile.pop("hole distance")
        attached, attached_positive, detached, detached_positive = profile.pop("region gradient")
        (automasked,) = profile.pop("automask")
        for motion, row in profile.items():
            lines.append(
                f"| {name} | {count} | {100 * share:.0f} % | {motion} | "
                + " | ".join(f"{1e3 * v:.2f}" for v in row)
                + " |"
            )
        notes.append(
            f"{name}: the model's motion is off by {rotation:.2f} deg of rotation (the true "
            f"rotation: {true_rotation:.2f} deg) and {direction:.1f} deg of translation direction"
        )
        if distance:
            notes.append(
                f"{name}: R lies a median {distance[0]:.1f} px from the nearest pixel without a "
                f"surface (the lumen's hole), the pixels with one {distance[1]:.1f} px"
            )
        notes.append(f"{name}: the automask drops {100 * automasked:.1f} % of R")
        notes.append(
            f"{name}: d loss / d log depth summed over R x 1e3 (positive: a farther R costs), "
            f"with the depth scale's gradient (as trained) {1e3 * attached:+.3f} (positive on "
            f"{100 * attached_positive:.0f} % of the frames), without it (detach_depth_scale) "
            f"{1e3 * detached:+.3f} ({100 * detached_positive:.0f} %)"
        )
    return lines + [""] + notes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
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
        "--far-profile",
        action="store_true",
        help="the photometric error of the model's too-far region against its depth factor",
    )
    parser.add_argument(
        "--refine-motion",
        action="store_true",
        help="start the calibration's pair motions by direct alignment (MOTION_REFINEMENT)",
    )
    parser.add_argument(
        "--fit-depth-contrast",
        action="store_true",
        help="fit the depth's contrast too (calibrate_video(fit_depth_contrast=True))",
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

    if args.far_profile:
        print(
            f"\nphotometric error x 1e3 of the too-far region R (> {TOO_FAR_RATIO}x the truth) "
            f"against its depth factor ({args.split}, sources -1 and +1, "
            f"every {args.every}th frame)"
        )
        print("\n".join(far_profile_table(model, videos, args.every)))

    if args.skip_calibration:
        return
    print(f"\ncalibration of the fixed-K {args.split} videos (gaps {gaps or 'of the model'})")
    print(
        "| scene | start | f error | depth contrast | tolerance | pair spread | at edge "
        "| determined | time |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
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
                fit_depth_contrast=args.fit_depth_contrast,
            )
            report = fit.identifiability
            error = 100 * (float(fit.K[0, 0]) / true_focal - 1)
            print(
                f"| {scene_label(video.config)} | {factor:.2f}x | {error:+.1f} % | "
                f"{fit.depth_contrast:.2f} | {report.focal_tolerance:.1f} % | "
                f"{report.pair_spread:.1f} % | "
                f"{report.pairs_at_edge}/{report.num_fitted_pairs} | {report.determined} | "
                f"{time.perf_counter() - start:.0f} s |",
                flush=True,
            )


if __name__ == "__main__":
    main()
