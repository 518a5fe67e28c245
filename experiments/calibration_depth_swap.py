"""Which part of a checkpoint's depth, or its motion, moves the calibrated focal length?

Calibrates (``endosfm3d.calibration.calibrate_video``) the videos of one scene and kind of K
(``--intrinsics fixed`` or ``zoom``) of the synthetic benchmark, from 0.65x and 1.25x the true
focal (a zooming video's mean), with a depth made of the checkpoint's and the truth's, one
region each (:data:`DEPTHS`): the truth everywhere, the checkpoint's (median-scaled to the
truth per frame) everywhere, or the checkpoint's only in its too-far region R (over 1.5x the
truth, the lumen's rim), only in a band along the image's edge, or only inside that band.
The motion the fit starts from (:data:`MOTIONS`) is the true one (in image units at the
starting focal, as a pose net trained on the video's flow predicts it), the checkpoint's
pose net's (its translation scaled by the same per-frame median ratio, so that it is in the
truth's units), or the pose net's with the true forward translation. Prints the focal error
reached, the report's tolerance and pair spread, the pairs at the search edge and whether
the report counts the result as determined; on a zooming video also the per-frame focal's
correlation r with the truth, its mean per-frame error and the error of its relative
profile (each frame's focal over the video's mean, which r and ``--zoom-knots`` are about).
First, what a 5 % focal error costs each video with its exact geometry
(``synthetic_bench.exact_identifiability``) at each gap.

    python experiments/calibration_depth_swap.py CKPT [--split test] [--scene colon]
        [--intrinsics fixed|zoom] [--depths truth,model,...] [--motions true,model,...]
        [--zoom-knots 4] [--unexplained-fraction 0.3] [--zoom-flow-compensation]
        [--refine-motion] [--border 16] [--gaps 1] [--threads 2]
    # 15-25 s a fit at 2 threads, 20-60 s with --refine-motion

The stand-in motion is the test suite's (``tests/calibration_oracles.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch
from hydra.utils import instantiate
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from calibration_oracles import (  # noqa: E402
    MAX_DEPTH,
    MIN_DEPTH,
    GroundTruthDepth,
    ObservedMotion,
    as_disparity,
    frame_index,
)
from checkpoint_probe import START_FACTORS, TOO_FAR_RATIO  # noqa: E402
from synthetic_bench import exact_identifiability  # noqa: E402

from endosfm3d.calibration import MOTION_REFINEMENT, calibrate_video  # noqa: E402
from endosfm3d.checkpoint import load_model  # noqa: E402
from endosfm3d.data.synthetic.datamodule import scene_label  # noqa: E402
from endosfm3d.data.synthetic.storage import ensure_sequence, read_sequence  # noqa: E402
from endosfm3d.lit_module import SfMLitModule  # noqa: E402
from endosfm3d.losses import Objective, PhotometricReprojection  # noqa: E402

# where the checkpoint's depth is used; the truth elsewhere
DEPTHS = ("truth", "model", "model in R", "model in the border", "model inside the border")
# where the motion the fit starts from comes from
MOTIONS = ("true", "model", "model with true t_z")


def composite_depth(model_depth: Tensor, gt: Tensor, depth: str, border: int) -> Tensor:
    """The depth (B, 1, H, W) of ``depth`` (one of :data:`DEPTHS`): ``model_depth`` (already
    median-scaled to ``gt``) in its region, ``gt`` elsewhere; pixels without true depth (the
    lumen's hole) keep the model's depth where the model's region covers them, ``MAX_DEPTH``
    otherwise, as :class:`GroundTruthDepth` gives them."""
    if depth not in DEPTHS:
        raise ValueError(f"unknown depth {depth!r}: one of {', '.join(DEPTHS)}")
    if not 1 <= border < min(gt.shape[-2:]) / 2:
        raise ValueError(f"border {border} px: at least 1 and under half of {tuple(gt.shape[-2:])}")
    valid = gt > 0
    truth = torch.where(valid, gt.clamp(MIN_DEPTH, MAX_DEPTH), torch.full_like(gt, MAX_DEPTH))
    band = torch.ones_like(valid)
    band[..., border:-border, border:-border] = False
    region = {
        "truth": torch.zeros_like(valid),
        "model": torch.ones_like(valid),
        "model in R": valid & (model_depth > TOO_FAR_RATIO * gt),
        "model in the border": band,
        "model inside the border": ~band,
    }[depth]
    return torch.where(region, model_depth.clamp(MIN_DEPTH, MAX_DEPTH), truth)


class SwappedDepth(GroundTruthDepth):
    """A depth net whose ``disp_to_depth`` is :func:`composite_depth` of a trained model's
    depth and the frame's truth."""

    def __init__(self, sequence, trained: SfMLitModule, depth: str, border: int):
        super().__init__(sequence)
        self.trained, self.depth, self.border = trained, depth, border

    @torch.no_grad()
    def forward(self, images):
        gt = self.sequence.depths[frame_index(self.sequence, images)]
        depth = self.trained.predict_depth(images)[1][0]
        scale = median_ratio(gt, depth)
        depth = composite_depth(depth * scale[:, None, None, None], gt, self.depth, self.border)
        return [as_disparity(depth)]


def median_ratio(gt: Tensor, depth: Tensor) -> Tensor:
    """(B,) per frame, median(gt) / median(depth) over the pixels with true depth: the factor
    that puts ``depth`` (B, 1, H, W) in the truth's units."""
    valid = gt > 0
    return torch.stack([g[m].median() / d[m].median() for g, d, m in zip(gt, depth, valid)])


class ModelMotion(nn.Module):
    """A trained model's pose net, its translation put in the truth's units: times the target
    frame's :func:`median_ratio` of the true depth to the model's (the pose net's translation
    is in the units of the model's depth). With ``true_forward`` (an :class:`ObservedMotion`),
    its forward translation ``t_z`` is replaced by the true one (in image units ``t_z`` is
    metric, so no focal enters): whether the pose net's error that matters is its forward
    motion, which a one-camera training makes take up a zoom."""

    def __init__(self, sequence, trained: SfMLitModule, true_forward: ObservedMotion | None = None):
        super().__init__()
        self.sequence, self.trained, self.true_forward = sequence, trained, true_forward
        self.motion_in_image_units = getattr(trained.pose, "motion_in_image_units", False)

    def metric_motion(self, axis_angle, translation, K, width):
        return self.trained.pose.metric_motion(axis_angle, translation, K, width)

    @torch.no_grad()
    def forward(self, a, b):
        out = self.trained.pose(self.trained.net_input(a), self.trained.net_input(b))
        gt = self.sequence.depths[frame_index(self.sequence, a)]
        scale = median_ratio(gt, self.trained.predict_depth(a)[1][0])
        translation = out.translation * scale[:, None]
        if self.true_forward is not None:
            translation[:, 2] = self.true_forward(a, b).translation[:, 2]
        return dataclasses.replace(out, translation=translation)


def zoom_scores(focal_per_frame: Tensor, true_focal: Tensor) -> tuple[float, float, float]:
    """A zooming video's per-frame focal against the truth (N,): Pearson r, mean per-frame
    |error| (%) and mean |error| (%) of the relative profile (each over its video's mean)."""
    fitted, true = focal_per_frame.double(), true_focal.double()
    r = float(torch.corrcoef(torch.stack([fitted, true]))[0, 1])
    error = 100 * float((fitted / true - 1).abs().mean())
    profile = 100 * float(((fitted / fitted.mean()) / (true / true.mean()) - 1).abs().mean())
    return r, error, profile


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--scene", default="colon", help="colon, abdomen or colon-rotating")
    parser.add_argument("--intrinsics", default="fixed", choices=("fixed", "zoom"))
    parser.add_argument("--depths", default=",".join(DEPTHS), help="comma-separated DEPTHS")
    parser.add_argument("--motions", default="true", help="comma-separated MOTIONS")
    parser.add_argument("--zoom-knots", type=int, default=0, help="calibrate_video(zoom_knots=)")
    parser.add_argument(
        "--unexplained-fraction",
        type=float,
        default=0.0,
        help="calibrate_video(unexplained_fraction=)",
    )
    parser.add_argument(
        "--zoom-flow-compensation",
        action="store_true",
        help="calibrate_video(zoom_flow_compensation=True): t_z moves with the zoom profile",
    )
    parser.add_argument(
        "--refine-motion",
        action="store_true",
        help="refine every pair's motion by direct alignment first (MOTION_REFINEMENT)",
    )
    parser.add_argument("--border", type=int, default=16, help="the edge band's width (px)")
    parser.add_argument("--gaps", default="1", help="calibration frame gaps")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    depths, motions = args.depths.split(","), args.motions.split(",")
    for depth in depths:
        if depth not in DEPTHS:
            parser.error(f"--depths: unknown {depth!r}; one of {', '.join(DEPTHS)}")
    for motion in motions:
        if motion not in MOTIONS:
            parser.error(f"--motions: unknown {motion!r}; one of {', '.join(MOTIONS)}")
    torch.set_num_threads(args.threads)
    trained, config = load_model(args.ckpt)
    data = instantiate(config["data"], _convert_="partial")
    kind = args.intrinsics
    videos = [
        read_sequence(ensure_sequence(sequence, data.cache_dir))
        for sequence in data.sequence_configs(args.split)
        if sequence.intrinsics == kind and scene_label(sequence) == args.scene
    ]
    if not videos:
        raise SystemExit(f"no {kind}-K {args.scene} video in the {args.split} split")
    gaps = [int(g) for g in args.gaps.split(",")]
    print(f"exact-geometry identifiability of the {kind}-K {args.split} {args.scene} videos")
    print("| video (seed) | gap | rotation per pair | residual of a 5 % focal error | tolerance |")
    print("|---|---|---|---|---|")
    for video in videos:
        for gap in gaps:
            report = exact_identifiability(
                lambda t, video=video: video.depths[t][0], video.poses, video.intrinsics, gap
            )
            print(
                f"| {video.config.seed} | {gap} | {report.rotation_deg:.2f} deg "
                f"| {report.residual_px:.4f} px | {report.focal_tolerance:.1f} % |"
            )
    print()
    columns = ["depth", "motion", "video (seed)", "start", "f error"]
    columns += ["zoom r", "per-frame error", "profile error"] if kind == "zoom" else []
    columns += ["tolerance", "pair spread", "at edge", "determined", "time"]
    print(
        f"calibration of the {kind}-K {args.split} {args.scene} videos, gaps {gaps}, "
        f"zoom knots {args.zoom_knots}, unexplained fraction {args.unexplained_fraction}, "
        f"zoom flow compensation {args.zoom_flow_compensation}, "
        f"motion refined {args.refine_motion}"
    )
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for depth in depths:
        for motion in motions:
            for video in videos:
                true_focals = video.intrinsics[:, 0, 0]
                true_focal = float(true_focals.mean())
                width = video.images.shape[-1]
                for factor in START_FACTORS:
                    start = time.perf_counter()
                    initial = factor * true_focal / width
                    observed = ObservedMotion(video, initial)
                    pose = {
                        "true": observed,
                        "model": ModelMotion(video, trained),
                        "model with true t_z": ModelMotion(video, trained, true_forward=observed),
                    }[motion]
                    model = SfMLitModule(
                        SwappedDepth(video, trained, depth, args.border),
                        pose,
                        objective=Objective({"photometric": PhotometricReprojection()}),
                    ).eval()
                    fit = calibrate_video(
                        model,
                        video.images,
                        initial,
                        gaps=gaps,
                        zoom_knots=args.zoom_knots,
                        unexplained_fraction=args.unexplained_fraction,
                        zoom_flow_compensation=args.zoom_flow_compensation,
                        refinement=MOTION_REFINEMENT if args.refine_motion else None,
                    )
                    report = fit.identifiability
                    cells = [depth, motion, str(video.config.seed), f"{factor:.2f}x"]
                    cells.append(f"{100 * (float(fit.K[0, 0]) / true_focal - 1):+.1f} %")
                    if kind == "zoom":
                        r, error, profile = zoom_scores(fit.focal_per_frame, true_focals)
                        cells += [f"{r:+.2f}", f"{error:.1f} %", f"{profile:.1f} %"]
                    cells += [
                        f"{report.focal_tolerance:.1f} %",
                        f"{report.pair_spread:.1f} %",
                        f"{report.pairs_at_edge}/{report.num_fitted_pairs}",
                        str(report.determined),
                        f"{time.perf_counter() - start:.0f} s",
                    ]
                    print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
