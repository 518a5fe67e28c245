"""Test-time calibration of a new camera: ``python experiments/new_camera.py CKPT [--out DIR]``.

Renders synthetic videos whose focal length is 30 % shorter and 30 % longer than every
training video of the synthetic benchmark (its cameras are the SCARED average, fx = 0.82 W),
from scenes and seeds no benchmark sequence uses, writes them as PNG folders, reconstructs each
with the checkpoint (``endosfm3d.recon.reconstruct``: the camera calibrated on the video with
the networks frozen, from the model's learned camera) and prints the true and the calibrated
focal length, its error and the video's identifiability report. A model without a learnable
camera is reconstructed the same way (its own estimate, or the default guess).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from endosfm3d.calibration import CALIBRATION_METHODS
from endosfm3d.checkpoint import load_model
from endosfm3d.data.synthetic.renderer import draw_intrinsics, render_frames
from endosfm3d.data.synthetic.scenes import make_scene
from endosfm3d.geometry import scale_intrinsics
from endosfm3d.recon import FrameSource, NetworkPredictor, ReconstructOptions, reconstruct

SUPERSAMPLING = 3


def render_video(
    folder: Path, scene: str, motion: str, focal_scale: float, seed: int, size, frames: int
):
    """Render a sequence with the benchmark's camera scaled by ``focal_scale`` into PNGs;
    returns its true K (3, 3) at ``size``."""
    height, width = size
    generator = torch.Generator().manual_seed(seed)
    world = make_scene(scene, generator)
    poses = world.camera_path(frames, generator, motion).float()
    K = draw_intrinsics("fixed", frames, height, width, generator)
    K[:, :2, :2] *= focal_scale
    s = SUPERSAMPLING
    rendered = render_frames(
        world,
        poses,
        scale_intrinsics(K, s, s),
        height * s,
        width * s,
        specular=False,
        vignetting=False,
    )
    images = F.avg_pool2d(rendered.image, s)
    folder.mkdir(parents=True, exist_ok=True)
    for i, image in enumerate(images):
        rgb = (image.permute(1, 2, 0).clamp(0, 1) * 255).round().byte().numpy()
        cv2.imwrite(str(folder / f"{i:06d}.png"), np.ascontiguousarray(rgb[..., ::-1]))
    return K[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt", type=Path)
    parser.add_argument("--out", type=Path, default=Path("runs/new_camera"))
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=9000)
    parser.add_argument(
        "--calibration-method",
        default=ReconstructOptions().calibration_method,
        choices=CALIBRATION_METHODS,
        help="reconstruct's calibration_method (default: reconstruct's own)",
    )
    args = parser.parse_args(argv)
    model, config = load_model(str(args.ckpt))
    size = (int(config["data"]["height"]), int(config["data"]["width"]))
    rows = []
    for scene, motion in (("colon", "rotating"), ("colon", "default"), ("abdomen", "default")):
        for focal_scale in (0.7, 1.3):
            name = f"{scene}-{motion}-f{focal_scale}"
            video = args.out / "videos" / name
            K_true = render_video(video, scene, motion, focal_scale, args.seed, size, args.frames)
            options = ReconstructOptions(
                size=size,
                progress=False,
                overwrite=True,
                consistency_views=0,
                calibration_method=args.calibration_method,
            )
            out = args.out / "reconstructions" / name
            reconstruct(FrameSource(video, fps=10.0), NetworkPredictor(model), out, options)
            intrinsics = json.loads((out / "intrinsics.json").read_text())
            fx = intrinsics["K"]["fx"]
            report = intrinsics["identifiability"]
            row = {
                "video": name,
                "true_fx": float(K_true[0, 0]),
                "fx": fx,
                "fx_err": 100 * abs(fx / float(K_true[0, 0]) - 1),
                "fy_err": 100 * abs(intrinsics["K"]["fy"] / float(K_true[1, 1]) - 1),
                "source": intrinsics["source"],
                "focal_tolerance": report["focal_tolerance"],
                "pair_spread": report["pair_spread"],
                "determined": report["determined"],
                # the calibration's own verdict (with --calibration-method tracks, the
                # tracks' profile; the report above is the frame pairs')
                "calibration_tolerance": intrinsics.get("calibration", {}).get("focal_tolerance"),
                "calibration_determined": intrinsics.get("calibration", {}).get("determined"),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    (args.out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    median = np.median([r["fx_err"] for r in rows])
    print(f"median fx error {median:.2f} %; wrote {args.out / 'results.json'}")


if __name__ == "__main__":
    main()
