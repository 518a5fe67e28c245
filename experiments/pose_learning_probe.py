"""Can the benchmark's pose net learn the motion at all? It is trained alone, at the true depth.

    python experiments/pose_learning_probe.py [--mode photometric|supervised] [--lr 2e-4]
        [--steps 300] [--every 50] [--threads 1] [overrides of +experiment=synthetic_bench]

A fresh ResNet-18 pose net (``model/pose=resnet``, no attention) sees the benchmark's
training pairs (frames 0 and +-1) and learns either

* ``photometric``: from the benchmark's own photometric loss (SSIM + L1, per-pixel minimum
  over the sources with automasking) with the *true* depth (divided by its mean, as
  ``model.normalize_depth=true`` does; the benchmark now uses ``disparity``) and the true
  K: the best case for self-supervision, the depth problem removed; or
* ``supervised``: from the true motion itself (L1 on rotation vector and translation, the
  translation in units of the mean depth): whether the net can represent the motion.

Every ``every`` steps it prints, on 8 validation batches, the photometric error at the net's
motion (per-pixel minimum over the sources; no motion scores about 0.10 and the truth about
0.015 on this data), the translation error relative to the true translation, and the
fraction of pixels a warped source wins over the unwarped ones. Pixels without true depth
(0.6 % of the benchmark's) are kept at a depth of 1e-3, a small error common to every
motion. CPU, minutes.
"""

from __future__ import annotations

import argparse
import time

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from kornia.geometry.conversions import rotation_matrix_to_axis_angle

from endosfm3d.batch import Batch
from endosfm3d.geometry import invert_pose, pose_from_axis_angle, relative_pose, warp_image
from endosfm3d.losses.photometric import min_reprojection, photometric_error
from endosfm3d.models.pose import PoseIntrinsicsNet
from endosfm3d.train import CONFIG_DIR


def pair_terms(net, batch: Batch, frame_ids, mode: str):
    """The training loss of a batch and its figures: (loss, photometric, t error, won)."""
    depth = batch.depth_gt.float().clamp_min(1e-3)
    mean = depth.mean((2, 3), keepdim=True)
    errors, identity, t_errors, supervised = [], [], [], []
    for i, offset in enumerate(frame_ids[1:], start=1):
        T_true = relative_pose(batch.pose_gt[:, i], batch.pose_gt[:, 0]).float()
        T_true[:, :3, 3] /= mean.view(-1, 1)
        # the earlier frame first, as SfMLitModule.predict_motions does
        earlier_first = offset < 0
        a, b = (
            (batch.frames[:, i], batch.frames[:, 0])
            if earlier_first
            else (
                batch.frames[:, 0],
                batch.frames[:, i],
            )
        )
        out = net(a, b)
        T = pose_from_axis_angle(out.axis_angle, out.translation, invert=earlier_first)
        warped, _ = warp_image(batch.frames[:, i], depth / mean, T, batch.K[:, 0])
        errors.append(photometric_error(warped, batch.frames[:, 0]))
        identity.append(photometric_error(batch.frames[:, i], batch.frames[:, 0]))
        t_true = T_true[:, :3, 3]
        t_errors.append(((T[:, :3, 3] - t_true).norm(dim=1) / t_true.norm(dim=1)).mean())
        # the net's own output predicts the motion of (a, b): the inverse for earlier sources
        target = invert_pose(T_true) if earlier_first else T_true
        supervised.append(
            (out.axis_angle - rotation_matrix_to_axis_angle(target[:, :3, :3])).abs().sum(1)
            + (out.translation - target[:, :3, 3]).abs().sum(1)
        )
    error, won = min_reprojection(errors, identity)
    photometric = (error * won).sum() / won.sum().clamp_min(1.0)
    loss = photometric if mode == "photometric" else torch.cat(supervised).mean()
    plain_min = torch.cat(errors, 1).min(1)[0].mean()
    return loss, plain_min, sum(t_errors) / len(t_errors), won.mean()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=("photometric", "supervised"), default="photometric")
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--every", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["+experiment=synthetic_bench", *args.overrides])
    data = instantiate(cfg.data, _convert_="partial")
    data.prepare_data()
    data.setup("fit")
    frame_ids = list(cfg.data.frame_ids)
    net = PoseIntrinsicsNet(attention_after=[])
    optimizer = torch.optim.Adam(net.parameters(), lr=args.lr)

    def validate() -> str:
        net.eval()
        rows = []
        with torch.no_grad():
            for k, sample in enumerate(data.val_dataloader()):
                if k >= 8:
                    break
                rows.append(pair_terms(net, Batch.from_dict(sample), frame_ids, args.mode)[1:])
        net.train()
        means = [sum(float(r[c]) for r in rows) / len(rows) for c in range(3)]
        return f"val photometric {means[0]:.4f}, t error {means[1]:.3f}, warp wins {means[2]:.2f}"

    print(f"{args.mode}, lr {args.lr:g}: step 0: {validate()}", flush=True)
    step, start = 0, time.perf_counter()
    while step < args.steps:
        for sample in data.train_dataloader():
            loss = pair_terms(net, Batch.from_dict(sample), frame_ids, args.mode)[0]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            step += 1
            if step % args.every == 0:
                elapsed = time.perf_counter() - start
                print(f"step {step}: {validate()} ({elapsed:.0f} s)", flush=True)
            if step >= args.steps:
                break


if __name__ == "__main__":
    main()
