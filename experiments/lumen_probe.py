"""Does the photometric loss see the depth of the colon's far lumen? No network involved.

    python experiments/lumen_probe.py [--sequences 2] [--row colon|abdomen|rotating]
        [--factors 0.5,0.7,1,1.4,2,3,5]

Trained on the synthetic benchmark, the depth of the colon's far, dark lumen drifts to several
times its true distance while the walls stay right (README, "The far lumen"). This probe asks
the objective directly, at the ground truth: for each target frame of a few benchmark training
videos (its own renders, at the benchmark's size and sampling), with the true motion and K,
the depth of the far region (the farthest tenth of the valid pixels) is multiplied by a factor
and the rest kept true; the table gives the objective's per-pixel photometric error (SSIM +
L1, the minimum over the sources -1 and +1) averaged over the far region, for

* the rendered image, and
* the albedo alone (the same surface without the light's 1/d^2 fall-off and cosine),

and how often Monodepth2's automask drops a far pixel at the true depth (its unwarped source
explains it better). A minimum at a factor above 1 means the loss rewards a farther lumen; a
flat row means it cannot tell; the albedo row tells whether the darkness is the reason.
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F

from endosfm3d.data.synthetic.datamodule import sequence_seed
from endosfm3d.data.synthetic.renderer import SequenceConfig, render_sequence
from endosfm3d.geometry import relative_pose, warp_image
from endosfm3d.losses import photometric_error

FAR_QUANTILE = 0.9
HOLE_BAND = 3
HOLE_AT_INFINITY = 1e4
# the benchmark's training sequence i shows scene/motion row i % 3 with a fixed K when i % 6 < 3
BENCHMARK_ROWS = {
    "colon": ("colon", "default", 0),
    "abdomen": ("abdomen", "default", 1),
    "rotating": ("colon", "rotating", 2),
}


def far_region(depth: torch.Tensor) -> torch.Tensor:
    """(1, 1, H, W) bool: the valid pixels at or beyond the frame's 90th depth percentile."""
    valid = depth > 0
    threshold = torch.quantile(depth[valid], FAR_QUANTILE)
    return valid & (depth >= threshold)


def hole_band(depth: torch.Tensor, width: int = HOLE_BAND) -> torch.Tensor:
    """(1, 1, H, W) bool: valid pixels within ``width`` pixels of an invalid one (the rim of the
    lumen's black hole, where no surface lies within the renderer's MAX_DEPTH)."""
    invalid = (depth <= 0).float()
    near_hole = F.max_pool2d(invalid, 2 * width + 1, stride=1, padding=width) > 0
    return (depth > 0) & near_hole


def frame_errors(images, depths, poses, Ks, t: int, factors, region=far_region, hole=None):
    """Region mean min-reprojection error per factor, and the automask's drop rate; the
    invalid pixels get depth ``hole`` (None: the frame's largest valid depth)."""
    target, depth = images[t : t + 1], depths[t : t + 1]
    far = region(depth)
    if not far.any():
        return None
    hole_depth = depth.max() if hole is None else hole
    errors = []
    true_index = list(factors).index(1.0)
    for factor in factors:
        scaled = torch.where(far, depth * factor, depth)
        # invalid pixels (no surface) keep a depth so the warp is defined; they are not scored
        scaled = torch.where(depth > 0, scaled, hole_depth)
        per_source = []
        for s in (t - 1, t + 1):
            T = relative_pose(poses[s : s + 1], poses[t : t + 1])
            warped, _ = warp_image(images[s : s + 1], scaled, T, Ks[t : t + 1], Ks[s : s + 1])
            per_source.append(photometric_error(warped, target))
        min_error = torch.cat(per_source, 1).min(1, keepdim=True)[0]
        if factor == 1.0:
            # the error at the true depth per pixel, for the automask comparison
            at_truth = min_error
        errors.append(min_error[far].mean().item())
    identity = torch.cat(
        [photometric_error(images[s : s + 1], target) for s in (t - 1, t + 1)], 1
    ).min(1, keepdim=True)[0]
    dropped = (identity < at_truth)[far].float().mean().item()
    near_dropped = (identity < at_truth)[(depth > 0) & ~far].float().mean().item()
    return {
        "errors": errors,
        "dropped": dropped,
        "near_dropped": near_dropped,
        "truth": errors[true_index],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=2)
    parser.add_argument("--row", choices=tuple(BENCHMARK_ROWS), default="colon")
    parser.add_argument("--factors", default="0.5,0.7,1,1.4,2,3,5")
    args = parser.parse_args()
    factors = [float(f) for f in args.factors.split(",")]
    if 1.0 not in factors:
        raise SystemExit("--factors must include 1 (the truth)")
    torch.manual_seed(0)
    # the benchmark's training videos of this scene and motion with a fixed K
    scene, motion, offset = BENCHMARK_ROWS[args.row]
    configs = [
        SequenceConfig(
            scene=scene,
            motion=motion,
            intrinsics="fixed",
            height=128,
            width=160,
            specular=False,
            vignetting=False,
            supersampling=3,
            seed=sequence_seed(0, "train", 6 * index + offset),
        )
        for index in range(args.sequences)
    ]
    # (region, hole depth) -> image kind -> per-frame error rows
    cases = {
        ("far tenth", "hole at 150 mm"): (far_region, None),
        ("hole rim", "hole at 150 mm"): (hole_band, None),
        ("hole rim", "hole at 1e4 mm"): (hole_band, HOLE_AT_INFINITY),
    }
    rows = {case: {"image": [], "albedo": []} for case in cases}
    dropped = {case: [] for case in cases}
    rest_dropped = {case: [] for case in cases}
    for config in configs:
        sequence = render_sequence(config)
        depths, poses, Ks = sequence.depths, sequence.poses, sequence.intrinsics
        middle = depths[config.num_frames // 2 : config.num_frames // 2 + 1]
        valid = middle > 0
        print(
            f"{config.scene}/{config.motion} seed {config.seed}, middle frame: far tenth from "
            f"{middle[far_region(middle)].min():.1f} mm, median valid depth "
            f"{middle[valid].median():.1f} mm, {100 * (~valid).float().mean():.1f} % of the "
            f"pixels without a surface, {100 * hole_band(middle).float().mean():.1f} % on its rim"
        )
        brightness = sequence.images[config.num_frames // 2].mean(0)[None, None]
        far = far_region(middle)
        print(
            f"  mean brightness: far tenth {brightness[far].mean():.3f}, the other valid pixels "
            f"{brightness[valid & ~far].mean():.3f}"
        )
        for case, (region, hole) in cases.items():
            for name, images in (("image", sequence.images), ("albedo", sequence.albedos)):
                for t in range(1, config.num_frames - 1):
                    result = frame_errors(images, depths, poses, Ks, t, factors, region, hole)
                    if result is None:
                        continue
                    rows[case][name].append(result["errors"])
                    if name == "image":
                        dropped[case].append(result["dropped"])
                        rest_dropped[case].append(result["near_dropped"])
    print("\nregion photometric error (min over sources -1, +1) x 1e3, region depth x factor")
    print(f"{'':<36}" + "".join(f"{f:>8g}" for f in factors) + "  automask drop (other pixels)")
    for case, by_image in rows.items():
        for name, values in by_image.items():
            if not values:
                continue
            mean = torch.tensor(values).mean(0) * 1e3
            label = f"{case[0]}, {case[1]}, {name} ({len(values)})"
            drop = (
                f"{100 * sum(dropped[case]) / len(dropped[case]):10.1f} %"
                f" ({100 * sum(rest_dropped[case]) / len(rest_dropped[case]):.1f} %)"
                if name == "image"
                else ""
            )
            print(f"{label:<36}" + "".join(f"{v:8.2f}" for v in mean.tolist()) + drop)


if __name__ == "__main__":
    main()
