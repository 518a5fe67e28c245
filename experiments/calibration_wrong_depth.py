"""Does the calibration know when its depth is wrong?

Runs ``endosfm3d.calibration.calibrate_video`` on 16-frame synthetic colon videos (rotating and
default motion, 64x80) with exact motion and three depth maps: the ground truth, and the
ground truth raised to the power 0.5 or 2 about its median (the scene's shape wrong, its scale
right). Prints, per case, the focal error reached, the geometry's focal tolerance, the spread
of the frame pairs' own focal lengths, how many of them lie at the search edge and whether the
report counts the result as determined; each case twice, without and with the depth's contrast
fitted (``calibrate_video(fit_depth_contrast=True)``, whose fitted exponent is printed).

    python experiments/calibration_wrong_depth.py        # about 5 minutes on one core

The stand-in networks are the test suite's (``tests/calibration_oracles.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from calibration_oracles import (  # noqa: E402
    DistortedDepth,
    GroundTruthDepth,
    ObservedMotion,
    render_clean,
)

from endosfm3d.calibration import calibrate_video  # noqa: E402
from endosfm3d.lit_module import SfMLitModule  # noqa: E402
from endosfm3d.losses import Objective, PhotometricReprojection  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    columns = ["video", "depth", "start", "contrast fitted", "f error %", "tolerance %"]
    columns += ["pair spread %", "at edge", "determined"]
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for motion in ("rotating", "default"):
        sequence = render_clean("colon", motion, seed=5)
        true = float(sequence.intrinsics[0, 0, 0])
        for depth_name, exponent in (("exact", None), ("depth^0.5", 0.5), ("depth^2", 2.0)):
            for factor in (0.7, 1.3):
                depth = (
                    GroundTruthDepth(sequence)
                    if exponent is None
                    else DistortedDepth(sequence, exponent)
                )
                start = true / 80 * factor
                model = SfMLitModule(
                    depth,
                    ObservedMotion(sequence, start),
                    objective=Objective({"photometric": PhotometricReprojection()}),
                ).eval()
                for fit_contrast in (False, True):
                    fit = calibrate_video(
                        model,
                        sequence.images,
                        start,
                        gaps=[1, 3],
                        max_pairs=16,
                        fit_depth_contrast=fit_contrast,
                    )
                    report = fit.identifiability
                    contrast = f"{fit.depth_contrast:.2f}" if fit_contrast else "no"
                    print(
                        f"| colon {motion} | {depth_name} | {factor}x | {contrast} "
                        f"| {100 * (float(fit.K[0, 0]) / true - 1):+.1f} "
                        f"| {report.focal_tolerance:.1f} | {report.pair_spread:.1f} "
                        f"| {report.pairs_at_edge} of {report.num_fitted_pairs} "
                        f"| {'yes' if report.determined else 'no'} |",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
