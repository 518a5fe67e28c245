"""Time forward+backward of the DA2 depth net with an adapter, and report peak RSS.

python experiments/bench_depth_net.py --encoder vits --adapter dora --batch 2 --threads 2
"""

import argparse
import resource
import time
import warnings
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from endosfm3d.models.adapters import trainable_parameter_count
from endosfm3d.models.depth.depth_anything import DepthAnythingDepthNet, RandomWeightsWarning

ADAPTER_CONF = Path(__file__).resolve().parents[1] / "conf" / "model" / "adapter"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--encoder", default="vits")
    parser.add_argument("--adapter", default="dora", help="a conf/model/adapter name")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomWeightsWarning)
        net = DepthAnythingDepthNet(args.encoder).train()
    adapter_config = OmegaConf.load(ADAPTER_CONF / f"{args.adapter}.yaml")
    # none.yaml holds `adapter: null`: full fine-tuning, nothing to apply.
    if "_target_" in adapter_config:
        instantiate(adapter_config).apply(net)
    images = torch.rand(args.batch, 3, args.height, args.width)

    times = []
    for _ in range(args.steps + 1):
        start = time.perf_counter()
        disparities = net(images)
        sum(d.mean() for d in disparities).backward()
        times.append(time.perf_counter() - start)
        net.zero_grad(set_to_none=True)
    steady = times[1:]
    peak_rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"{args.encoder} + {args.adapter}, batch {args.batch}, {args.height}x{args.width}, "
        f"{args.threads} threads: trainable {trainable_parameter_count(net):,}; "
        f"first step {times[0]:.2f} s, then mean {sum(steady) / len(steady):.2f} s "
        f"(min {min(steady):.2f}, max {max(steady):.2f}); peak RSS {peak_rss_mib:.0f} MiB"
    )


if __name__ == "__main__":
    main()
