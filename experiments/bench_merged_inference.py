"""Depth inference of the full method with its adapter merged vs plain DA2-S, in one process.

python experiments/bench_merged_inference.py [--rounds 3] [--repeats 15] [--threads 2]

Separate processes differ by several percent in speed on a shared machine, more than the
difference being measured; so both networks are built here (random weights, 256x320, the
nets' memory format), the adapter of ``+experiment=dora_mha_predK`` is merged, and their
timings are interleaved round by round. Prints one JSON line: the module count of each network
(merged, the encoder has peft's layers replaced by plain linears), the per-round median
milliseconds per frame, and the largest output difference merged vs unmerged.
"""

from __future__ import annotations

import argparse
import json
import warnings

import torch
from bench_train import benchmark_config, inference_ms
from hydra.utils import instantiate


def build(name: str, args: argparse.Namespace):
    """The LightningModule of a bench_train configuration."""
    ns = argparse.Namespace(
        height=args.height,
        width=args.width,
        batch=1,
        warmup=0,
        iters=1,
        overrides=[],
        profile=False,
    )
    cfg = benchmark_config(name, ns)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return instantiate(cfg.model, _convert_="partial"), cfg


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=320)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    adapted, cfg = build("dora_mha_predK", args)
    plain, _ = build("da2_vits_plain", args)
    # a fresh adapter is zero (B = 0): give it weights, so that merging has something to fold in
    with torch.no_grad():
        for name, parameter in adapted.depth.named_parameters():
            if "lora_B" in name:
                parameter.normal_(0.0, 0.02)
    image = adapted.net_input(torch.rand(1, 3, args.height, args.width))
    with torch.inference_mode():
        before = adapted.depth(image)
    instantiate(cfg.model.adapter).merge(adapted.depth)
    with torch.inference_mode():
        after = adapted.depth(image)
    rounds = {"merged_dora": [], "plain_da2_vits": []}
    for _ in range(args.rounds):
        rounds["merged_dora"].append(round(inference_ms(adapted.depth, image, args.repeats), 1))
        rounds["plain_da2_vits"].append(round(inference_ms(plain.depth, image, args.repeats), 1))
    print(
        json.dumps(
            {
                "threads": args.threads,
                "size": [args.height, args.width],
                "modules": {
                    "merged_dora": sum(1 for _ in adapted.depth.modules()),
                    "plain_da2_vits": sum(1 for _ in plain.depth.modules()),
                },
                "ms_per_frame": rounds,
                "merge_max_abs_diff": max(
                    (a - b).abs().max().item() for a, b in zip(after, before)
                ),
            }
        )
    )


if __name__ == "__main__":
    main()
