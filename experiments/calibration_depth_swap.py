"""Which part of a checkpoint's depth moves the calibrated focal length?

Calibrates (``endosfm3d.calibration.calibrate_video``) the fixed-K videos of one scene of the
synthetic benchmark, from 0.65x and 1.25x the true focal, with the true motion (in image
units at the starting focal, as a pose net trained on the video's flow predicts it) and a
depth made of the checkpoint's and the truth's, one region each (:data:`DEPTHS`): the
truth everywhere, the checkpoint's (median-scaled to the truth per frame) everywhere, or the
checkpoint's only in its too-far region R (over 1.5x the truth, the lumen's rim), only in a
band along the image's edge, or only inside that band. Prints the focal error reached, the
report's tolerance and pair spread, the pairs at the search edge and whether the report
counts the result as determined; first, what a 5 % focal error costs each video with its
exact geometry (``synthetic_bench.exact_identifiability``) at each gap.

    python experiments/calibration_depth_swap.py CKPT [--split test] [--scene colon]
        [--depths truth,model,...] [--border 16] [--gaps 1] [--threads 2]   # 14 s a fit at 2

The stand-in motion is the test suite's (``tests/calibration_oracles.py``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from hydra.utils import instantiate
from torch import Tensor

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

from endosfm3d.calibration import calibrate_video  # noqa: E402
from endosfm3d.checkpoint import load_model  # noqa: E402
from endosfm3d.data.synthetic.datamodule import scene_label  # noqa: E402
from endosfm3d.data.synthetic.storage import ensure_sequence, read_sequence  # noqa: E402
from endosfm3d.lit_module import SfMLitModule  # noqa: E402
from endosfm3d.losses import Objective, PhotometricReprojection  # noqa: E402

# where the checkpoint's depth is used; the truth elsewhere
DEPTHS = ("truth", "model", "model in R", "model in the border", "model inside the border")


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
        valid = gt > 0
        scale = torch.stack([g[m].median() / d[m].median() for g, d, m in zip(gt, depth, valid)])
        depth = composite_depth(depth * scale[:, None, None, None], gt, self.depth, self.border)
        return [as_disparity(depth)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--scene", default="colon", help="colon, abdomen or colon-rotating")
    parser.add_argument("--depths", default=",".join(DEPTHS), help="comma-separated DEPTHS")
    parser.add_argument("--border", type=int, default=16, help="the edge band's width (px)")
    parser.add_argument("--gaps", default="1", help="calibration frame gaps")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    depths = args.depths.split(",")
    for depth in depths:
        if depth not in DEPTHS:
            parser.error(f"--depths: unknown {depth!r}; one of {', '.join(DEPTHS)}")
    torch.set_num_threads(args.threads)
    trained, config = load_model(args.ckpt)
    data = instantiate(config["data"], _convert_="partial")
    videos = [
        read_sequence(ensure_sequence(sequence, data.cache_dir))
        for sequence in data.sequence_configs(args.split)
        if sequence.intrinsics == "fixed" and scene_label(sequence) == args.scene
    ]
    if not videos:
        raise SystemExit(f"no fixed-K {args.scene} video in the {args.split} split")
    gaps = [int(g) for g in args.gaps.split(",")]
    print(f"exact-geometry identifiability of the fixed-K {args.split} {args.scene} videos")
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
    columns = ["depth", "video (seed)", "start", "f error", "tolerance", "pair spread"]
    columns += ["at edge", "determined", "time"]
    print(f"calibration of the fixed-K {args.split} {args.scene} videos, true motion, gaps {gaps}")
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for depth in depths:
        for video in videos:
            true_focal = float(video.intrinsics[0, 0, 0])
            width = video.images.shape[-1]
            for factor in START_FACTORS:
                start = time.perf_counter()
                initial = factor * true_focal / width
                model = SfMLitModule(
                    SwappedDepth(video, trained, depth, args.border),
                    ObservedMotion(video, initial),
                    objective=Objective({"photometric": PhotometricReprojection()}),
                ).eval()
                fit = calibrate_video(model, video.images, initial, gaps=gaps)
                report = fit.identifiability
                print(
                    f"| {depth} | {video.config.seed} | {factor:.2f}x "
                    f"| {100 * (float(fit.K[0, 0]) / true_focal - 1):+.1f} % "
                    f"| {report.focal_tolerance:.1f} % | {report.pair_spread:.1f} % "
                    f"| {report.pairs_at_edge}/{report.num_fitted_pairs} | {report.determined} "
                    f"| {time.perf_counter() - start:.0f} s |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
