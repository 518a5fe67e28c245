"""Training-iteration time, depth inference time and peak memory of each experiment config.

python experiments/bench_train.py [--experiments NAME ...] [--iters 5] [--warmup 2]
                                  [--threads 2] [--device cpu|cuda] [--overrides KEY=VALUE ...]
                                  [--profile]

Every configuration runs in a fresh subprocess (so peak RSS is its own) built by Hydra from
``conf/train.yaml`` with ``+experiment=NAME data=synthetic data.height=256 data.width=320``
and random weights, and prints one JSON line:

- ``train_iter_s``: median wall time of a full ``SfMLitModule.training_step`` (forward, losses,
  both alternating optimiser steps) inside ``Trainer.fit``, after ``--warmup`` iterations;
  data loading is outside the timed span. ``train_iter_cpu_s``: the process CPU time of the
  same span (all threads), a check on how much of the cores the run got on a shared machine.
- ``infer_ms_per_frame``: the depth net alone, eval mode, no grad, one 256x320 frame per call,
  with the adapter merged into the base weights where the adapter supports it;
  ``infer_ms_per_frame_unmerged``: the same before merging.
- ``peak_rss_mb``: peak resident memory of the subprocess (``ru_maxrss``); on CUDA also
  ``peak_cuda_mb`` (``torch.cuda.max_memory_allocated``).
- ``params_trainable``, ``params_total``: of the whole module (depth, pose, flow nets).

Subprocesses run with ``OMP_WAIT_POLICY=PASSIVE`` unless the variable is set: on shared
cores, spinning OpenMP threads slow every step by an order of magnitude.

``--profile`` also prints, for each configuration, the operators that took the most time in
one extra iteration after the timed ones (``torch.profiler``; not in the timings; sorted by
device time on CUDA).

``da2_vits_plain`` is the full method with ``model/adapter=none``: plain DA2-S, the baseline
for merged-adapter inference.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

import lightning as L
import torch
from hydra.utils import instantiate

from endosfm3d.train import compose_config

EXPERIMENTS = (
    "monodepth2",
    "af_sfmlearner",
    "dares",
    "endodac",
    "lora_resnet_fixedK",
    "lora_resnet_predK",
    "lora_mha_fixedK",
    "dora_mha_fixedK",
    "dora_mha_predK",
)
BASELINES = {"da2_vits_plain": ["+experiment=dora_mha_predK", "model/adapter=none"]}
FRAME_IDS = (0, -1, 1)
# environment variables that change speed or memory, reported with every result
TUNING_VARIABLES = ("OMP_", "MKL_", "MALLOC_")


def config_overrides(name: str, args: argparse.Namespace) -> list[str]:
    """Hydra overrides of one benchmarked configuration."""
    chosen = BASELINES.get(name, [f"+experiment={name}"])
    batches = args.warmup + args.iters + int(args.profile)
    return [
        *chosen,
        "data=synthetic",
        f"data.height={args.height}",
        f"data.width={args.width}",
        f"data.batch_size={args.batch}",
        "data.num_workers=0",
        "data.num_train_sequences=1",
        "data.num_val_sequences=0",
        "data.num_test_sequences=0",
        # one sample per target, plus the neighbours of the first and last target
        f"data.frames_per_sequence={args.batch * batches + len(FRAME_IDS) - 1}",
        *args.overrides,
    ]


def benchmark_config(name: str, args: argparse.Namespace):
    """The resolved training config of one benchmarked configuration."""
    return compose_config("train", config_overrides(name, args))


class StepTimer(L.Callback):
    """Wall and process CPU time of every training batch, from batch start to batch end.

    With ``profile_batch`` set, that batch runs under ``torch.profiler`` instead of being
    timed, and :attr:`profile` holds its operator table.
    """

    def __init__(self, device: torch.device, profile_batch: int | None = None):
        self.device = device
        self.times: list[float] = []
        self.cpu_times: list[float] = []
        self._start = self._cpu_start = 0.0
        self.profile_batch = profile_batch
        self.profile = ""
        self._profiler = None

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._sync()
        if batch_idx == self.profile_batch:
            activities = [torch.profiler.ProfilerActivity.CPU]
            if self.device.type == "cuda":
                activities.append(torch.profiler.ProfilerActivity.CUDA)
            self._profiler = torch.profiler.profile(activities=activities)
            self._profiler.__enter__()
            return
        self._start = time.perf_counter()
        self._cpu_start = time.process_time()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._sync()
        if batch_idx == self.profile_batch:
            self._profiler.__exit__(None, None, None)
            key = "self_device_time_total" if self.device.type == "cuda" else "self_cpu_time_total"
            self.profile = self._profiler.key_averages().table(sort_by=key, row_limit=25)
            return
        self.times.append(time.perf_counter() - self._start)
        self.cpu_times.append(time.process_time() - self._cpu_start)


@torch.inference_mode()
def inference_ms(depth_net: torch.nn.Module, image: torch.Tensor, repeats: int) -> float:
    """Median milliseconds of one depth-net forward pass (after one warm-up pass)."""
    depth_net.eval()
    times = []
    for _ in range(repeats + 1):
        if image.is_cuda:
            torch.cuda.synchronize(image.device)
        start = time.perf_counter()
        depth_net(image)
        if image.is_cuda:
            torch.cuda.synchronize(image.device)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times[1:]) / image.shape[0]


def run_worker(name: str, args: argparse.Namespace) -> dict:
    """Train ``warmup + iters`` batches of one config, then time its depth net."""
    torch.set_num_threads(args.threads)
    torch.set_float32_matmul_precision("high")
    device = torch.device(args.device)
    cfg = benchmark_config(name, args)
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = instantiate(cfg.model, _convert_="partial")
    datamodule = instantiate(cfg.data)
    params_total = sum(p.numel() for p in model.parameters())
    params_trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)

    batches = args.warmup + args.iters
    timer = StepTimer(device, profile_batch=batches if args.profile else None)
    with tempfile.TemporaryDirectory() as root:
        trainer = L.Trainer(
            accelerator="gpu" if device.type == "cuda" else "cpu",
            devices=1,
            precision=cfg.trainer.precision,
            max_epochs=1,
            limit_train_batches=batches + int(args.profile),
            limit_val_batches=0,
            num_sanity_val_steps=0,
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            callbacks=[timer],
            default_root_dir=root,
        )
        trainer.fit(model, datamodule)
    if len(timer.times) != batches:
        raise RuntimeError(f"{name}: timed {len(timer.times)} batches, expected {batches}")
    if timer.profile:
        print(f"{name}: operators of one training iteration\n{timer.profile}", file=sys.stderr)

    depth_net = model.depth.to(device)
    # in the memory format the training feeds it (channels-last by default)
    image = model.net_input(torch.rand(1, 3, args.height, args.width, device=device))
    unmerged = inference_ms(depth_net, image, args.infer_repeats)
    merged = unmerged
    merge_error = None
    adapter_cfg = cfg.model.get("adapter")
    if adapter_cfg is not None:
        with torch.inference_mode():
            before = depth_net(image)
        instantiate(adapter_cfg).merge(depth_net)
        with torch.inference_mode():
            after = depth_net(image)
        merge_error = max((a - b).abs().max().item() for a, b in zip(after, before))
        merged = inference_ms(depth_net, image, args.infer_repeats)

    result = {
        "experiment": name,
        "device": args.device,
        "batch": args.batch,
        "height": args.height,
        "width": args.width,
        "threads": args.threads,
        "iters": args.iters,
        "train_iter_s": round(statistics.median(timer.times[args.warmup :]), 3),
        "train_iter_s_min": round(min(timer.times[args.warmup :]), 3),
        "train_iter_cpu_s": round(statistics.median(timer.cpu_times[args.warmup :]), 3),
        "infer_ms_per_frame": round(merged, 1),
        "infer_ms_per_frame_unmerged": round(unmerged, 1),
        "merge_max_abs_diff": merge_error,
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "params_trainable": params_trainable,
        "params_total": params_total,
        "loadavg_1m": round(os.getloadavg()[0], 2),
        "env": {k: v for k, v in os.environ.items() if k.startswith(TUNING_VARIABLES)},
    }
    if device.type == "cuda":
        result["device_name"] = torch.cuda.get_device_name(device)
        result["peak_cuda_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20)
    return result


def render_data(name: str, args: argparse.Namespace) -> None:
    """Render the synthetic sequences (the same for every config) into the cache once.

    No benchmark subprocess then pays for rendering or counts its memory.
    """
    instantiate(benchmark_config(name, args).data).prepare_data()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    known = [*EXPERIMENTS, *BASELINES]
    parser.add_argument("--experiments", nargs="+", default=known, choices=known, metavar="NAME")
    parser.add_argument("--iters", type=int, default=5, help="timed training iterations")
    parser.add_argument("--warmup", type=int, default=2, help="untimed iterations first")
    parser.add_argument("--infer-repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument(
        "--overrides", nargs="*", default=[], help="extra Hydra overrides for every config"
    )
    parser.add_argument(
        "--profile", action="store_true", help="print an operator profile per config"
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.iters < 1 or args.warmup < 0:
        parser.error("need --iters >= 1 and --warmup >= 0")
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda but torch sees no CUDA device")

    if args.worker:
        print(json.dumps(run_worker(args.worker, args)), flush=True)
        return

    render_data(args.experiments[0], args)
    # Spinning OpenMP threads collapse when the cores are shared (a pose-net step on 2
    # threads took 2.1 s instead of 0.15 s next to another job); waiting threads must yield.
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    failed = []
    for name in args.experiments:
        command = [sys.executable, __file__, *sys.argv[1:], "--worker", name]
        done = subprocess.run(command, capture_output=True, text=True, env=env)
        lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
        if done.returncode != 0 or not lines:
            failed.append(name)
            print(
                f"{name}: failed (exit {done.returncode})\n{done.stderr[-4000:]}", file=sys.stderr
            )
            continue
        start = done.stderr.find(f"{name}: operators")
        if args.profile and start >= 0:
            print(done.stderr[start:], file=sys.stderr)
        print(lines[-1], flush=True)
    if failed:
        sys.exit(f"failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
