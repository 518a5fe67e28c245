"""Has a checkpoint's relative-zoom head learned the zoom?

    python experiments/zoom_probe.py CKPT [--splits train,test]

For every zooming video of the checkpoint's own synthetic data (its run config's ``data``),
the pose net's relative zoom ``log(f_{k+1} / f_k)`` of each consecutive pair against the
truth: their Pearson r, the least-squares slope of the prediction on the truth through 0
(1: the zoom learned; 0: none of it; below 0: the wrong way) and the mean |log zoom| of both.
One row per video, then one per split over all its pairs.

The per-frame focal that ``endosfm3d.eval`` scores on a zooming video is this head's relative
zoom integrated along the video (:func:`endosfm3d.calibration.frame_zoom`) about the
calibrated focal, so with ``eval.calibration.zoom_knots=0`` (the default) a head that has not
learned the zoom cannot track it, whatever the calibration. Runs on the CPU in a minute.
"""

from __future__ import annotations

import argparse
import math

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torch import Tensor

from endosfm3d.checkpoint import load_model
from endosfm3d.data.synthetic.datamodule import scene_label
from endosfm3d.data.synthetic.storage import ensure_sequence, read_sequence


def zoom_agreement(predicted: Tensor, true: Tensor) -> dict[str, float]:
    """How a predicted log zoom (P,) agrees with the true one (P,): ``r`` (NaN where either is
    constant), ``slope`` (least squares through 0; NaN where the truth is all 0), and the mean
    absolute values ``true_abs`` and ``predicted_abs``."""
    predicted, true = predicted.double(), true.double()
    p, t = predicted - predicted.mean(), true - true.mean()
    spread = float(p.norm() * t.norm())
    energy = float(true @ true)
    return {
        "r": float(p @ t) / spread if spread > 0 else math.nan,
        "slope": float(predicted @ true) / energy if energy > 0 else math.nan,
        "true_abs": float(true.abs().mean()),
        "predicted_abs": float(predicted.abs().mean()),
    }


@torch.no_grad()
def consecutive_log_zoom(model, frames: Tensor, batch_size: int = 16) -> Tensor:
    """The pose net's ``log(f_{k+1} / f_k)`` (N - 1,) for consecutive frames (N, 3, H, W)."""
    zooms = []
    for start in range(0, len(frames) - 1, batch_size):
        stop = min(start + batch_size, len(frames) - 1)
        out = model.pose(
            model.net_input(frames[start:stop]), model.net_input(frames[start + 1 : stop + 1])
        )
        zooms.append(out.log_zoom)
    return torch.cat(zooms)


def _row(name: str, agreement: dict[str, float]) -> str:
    a = agreement
    return (
        f"| {name} | {a['r']:+.2f} | {a['slope']:+.2f} | {100 * a['true_abs']:.2f} | "
        f"{100 * a['predicted_abs']:.2f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--splits", default="train,test")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, train_cfg = load_model(args.ckpt)
    model.eval()
    if getattr(model.pose, "zoom_head", None) is None:
        raise SystemExit(f"{args.ckpt}: the pose net has no relative-zoom head (predict_zoom)")
    datamodule = instantiate(OmegaConf.create(train_cfg["data"]))
    print("| video | r | slope | mean \\|true\\| (%) | mean \\|predicted\\| (%) |")
    print("|---|---|---|---|---|")
    for split in args.splits.split(","):
        predicted, true = [], []
        for index, config in enumerate(datamodule.sequence_configs(split)):
            if config.intrinsics != "zoom":
                continue
            sequence = read_sequence(ensure_sequence(config, datamodule.cache_dir))
            focal = sequence.intrinsics[:, 0, 0].double()
            predicted.append(consecutive_log_zoom(model, sequence.images))
            true.append((focal[1:] / focal[:-1]).log())
            name = f"{split}{index} {scene_label(config)}"
            print(_row(name, zoom_agreement(predicted[-1], true[-1])), flush=True)
        if predicted:
            print(
                _row(
                    f"**{split}, all pairs**", zoom_agreement(torch.cat(predicted), torch.cat(true))
                )
            )


if __name__ == "__main__":
    main()
