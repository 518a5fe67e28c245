"""The synthetic self-calibration benchmark: ``python -m endosfm3d.synthetic_bench [--out DIR]``.

Trains every row of :data:`ROWS` (fixed vs predicted K x ResNet vs MHA-ResNet pose; ResNet-18
depth, no flow nets, ``conf/experiment/synthetic_bench*.yaml`` on ``data=synthetic_bench``) for
every seed, then scores the held-out test sequences of the benchmark data with
:func:`endosfm3d.eval.evaluate` (the last checkpoint; no selection on the test set):

* depth: the test protocol's median-scaled AbsRel (and the other depth columns);
* ``snippet_ate``: the 5-frame snippet ATE averaged over the test trajectories;
* ``fx_err`` .. ``cy_err``: % error of the median predicted fx, fy, cx, cy on the FIXED-K test
  sequences (predicted-K rows only);
* ``zoom/fx_corr``, ``zoom/fx_err`` (and fy): on the ZOOMING test sequences, the Pearson
  correlation of the per-frame-pair predicted focal with the true focal of the pair's first
  frame, and the mean per-frame % error, averaged over those sequences.

Every run writes ``DIR/<row>/seed=N/`` (the training run, ``eval/metrics.json`` and
``bench.json``, its flat results); a rerun skips runs that have ``bench.json``, scores again
runs whose training finished (``metrics.json`` and the last checkpoint) and trains the others
again from scratch in an emptied folder. The table (mean +- std over seeds, by
:mod:`endosfm3d.table`) goes to ``DIR/table.{md,tex,json,png}`` and the focal plot to
``DIR/focal.png``: (a) the predicted vs the true focal of the training batches over the
steps, (b) the per-frame predicted vs true focal over one zooming test sequence.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import multiprocessing
import shutil
import statistics
import sys
import time
import traceback
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, open_dict
from torch import Tensor
from torchmetrics.functional import pearson_corrcoef

from endosfm3d import batch as keys
from endosfm3d.checkpoint import load_model
from endosfm3d.eval import evaluate, predict_trajectory
from endosfm3d.metrics import (
    DEPTH_COLUMNS,
    INTRINSICS_COLUMNS,
    intrinsics_error,
    intrinsics_parameters,
)
from endosfm3d.table import Run, Table, build_table, to_markdown, write_table
from endosfm3d.train import compose_config, train

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchRow:
    """One row: its experiment config and its labels in the table."""

    experiment: str
    intrinsics: str
    pose: str


ROWS = {
    "fixedK_resnet": BenchRow("synthetic_bench_fixedK_resnet", "fixed", "ResNet"),
    "fixedK_mha": BenchRow("synthetic_bench_fixedK_mha", "fixed", "MHA-ResNet"),
    "predK_resnet": BenchRow("synthetic_bench_predK_resnet", "predicted", "ResNet"),
    "predK_mha": BenchRow("synthetic_bench_predK_mha", "predicted", "MHA-ResNet"),
}
SEEDS = (0, 1, 2)
FOCALS = INTRINSICS_COLUMNS[:2]
ZOOM_COLUMNS = tuple(f"zoom/{f}_{kind}" for kind in ("corr", "err") for f in FOCALS)
COLUMNS = (
    "abs_rel",
    "rmse",
    "a1",
    "snippet_ate",
    *(f"{k}_err" for k in INTRINSICS_COLUMNS),
    *ZOOM_COLUMNS,
)
# what a run adds to every training config: no image dumps; a line per run instead of a bar
RUN_OVERRIDES = ("~callbacks.images", "~callbacks.progress_bar")
RESULTS_FILE = "bench.json"


def focal_tracking(K_pred: Tensor, K_true: Tensor) -> dict[str, float]:
    """How well per-frame predicted focal lengths follow the true ones.

    Args:
        K_pred: (N, 3, 3) predicted intrinsics, one per frame (pair).
        K_true: (N, 3, 3) true intrinsics of the same frames, same resolution.

    Returns:
        ``{f}_corr``: Pearson correlation over the N frames (NaN when either series is
        constant) and ``{f}_err``: mean of ``100 |pred - true| / true``, for f in fx, fy.
    """
    if K_pred.ndim != 3 or K_pred.shape != K_true.shape or len(K_pred) < 2:
        raise ValueError(
            f"K_pred {tuple(K_pred.shape)} and K_true {tuple(K_true.shape)} must both be (N, 3, 3), N >= 2"
        )
    errors = intrinsics_error(K_pred.double(), K_true.double())
    out = {}
    preds, trues = intrinsics_parameters(K_pred.double()), intrinsics_parameters(K_true.double())
    for i, name in enumerate(FOCALS):
        pred, true = preds[:, i], trues[:, i]
        constant = bool(pred.std() == 0 or true.std() == 0)
        out[f"{name}_corr"] = math.nan if constant else float(pearson_corrcoef(pred, true))
        out[f"{name}_err"] = float(errors[name].mean())
    return out


def _with_output_dir(cfg: DictConfig, output_dir: Path) -> DictConfig:
    with open_dict(cfg):
        cfg.paths.output_dir = str(output_dir)
    return cfg


def read_training_trace(run_dir: Path) -> dict[str, list[float]]:
    """The logged batch means ``train/K_{fx,fy}`` and their GT, by step, from the newest CSV log.

    Returns:
        ``step``, ``fx``, ``fx_gt``, ``fy``, ``fy_gt`` lists (empty for fixed-K runs).
    """
    trace: dict[str, list[float]] = {"step": [], "fx": [], "fx_gt": [], "fy": [], "fy_gt": []}
    versions = sorted(
        run_dir.glob("csv/version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1])
    )
    for path in versions[-1:]:
        with open(path, newline="") as f:
            for line in csv.DictReader(f):
                if not line.get("train/K_fx"):
                    continue
                trace["step"].append(float(line["step"]))
                for name in FOCALS:
                    trace[name].append(float(line[f"train/K_{name}"]))
                    trace[f"{name}_gt"].append(float(line[f"train/K_{name}_gt"]))
    return trace


@torch.no_grad()
def zoom_tracking(model, datamodule) -> dict[str, dict]:
    """Per-frame focal tracking on every test trajectory whose K varies (zooming sequences).

    The pose net predicts one K per consecutive pair (k, k + 1); it is compared with the K of
    frame k, the pair's target in the pose protocol.

    Returns:
        per trajectory name: :func:`focal_tracking`'s values and the series ``{f}_pred``,
        ``{f}_true`` for f in fx, fy.
    """
    results = {}
    for trajectory in datamodule.trajectories():
        if trajectory.K is not None:
            continue
        _, K_pred = predict_trajectory(model, trajectory)
        dataset = trajectory.dataset
        K_true = torch.stack([dataset[i][keys.K][0] for i in range(len(dataset))])
        row: dict = focal_tracking(K_pred, K_true)
        for i, name in enumerate(FOCALS):
            row[f"{name}_pred"] = intrinsics_parameters(K_pred)[:, i].tolist()
            row[f"{name}_true"] = intrinsics_parameters(K_true)[:, i].tolist()
        results[trajectory.name] = row
    return results


def flat_metrics(eval_results: dict, zoom: dict[str, dict]) -> dict[str, float]:
    """The table's columns (see the module docstring) from one run's eval and zoom results."""
    metrics = {k: float(eval_results["depth"][k]) for k in DEPTH_COLUMNS}
    ates = [p["snippet_ate"] for p in eval_results["pose"].values()]
    metrics["snippet_ate"] = statistics.fmean(ates) if ates else math.nan
    fixed = eval_results.get("intrinsics", {})
    if fixed:
        for k in INTRINSICS_COLUMNS:
            metrics[f"{k}_err"] = statistics.fmean(v[f"{k}_err"] for v in fixed.values())
    if zoom:
        for column in ZOOM_COLUMNS:
            metrics[column] = statistics.fmean(v[column.split("/")[1]] for v in zoom.values())
    return metrics


def run_one(row: str, seed: int, out_dir: Path, overrides: Sequence[str] = ()) -> dict:
    """Train (unless its last checkpoint exists) and score one row and seed.

    Returns:
        the run's ``bench.json`` content: ``row``, ``seed``, ``metrics`` (flat columns),
        ``val_before`` / ``val_after`` (validation metrics of training), ``zoom`` (per-trajectory
        tracking with series), ``trace`` (:func:`read_training_trace`), ``seconds``.
    """
    run_dir = out_dir / row / f"seed={seed}"
    start = time.perf_counter()
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    if not (ckpt.is_file() and (run_dir / "metrics.json").is_file()):
        # an unfinished earlier attempt would mix its logs and checkpoints into this run's
        if run_dir.exists():
            shutil.rmtree(run_dir)
        overrides = [
            f"+experiment={ROWS[row].experiment}",
            f"seed={seed}",
            *RUN_OVERRIDES,
            *overrides,
        ]
        train(_with_output_dir(compose_config("train", overrides), run_dir))
    eval_cfg = _with_output_dir(compose_config("eval", []), run_dir / "eval")
    # set, not overridden: Hydra's override grammar rejects the "=" of seed=N in the path
    eval_cfg.ckpt_path = str(ckpt)
    eval_results = evaluate(eval_cfg)
    model, train_cfg = load_model(str(ckpt))
    zoom = {}
    if model.intrinsics == "predicted":
        zoom = zoom_tracking(model, instantiate(train_cfg["data"]))
    train_results = json.loads((run_dir / "metrics.json").read_text())
    results = {
        "row": row,
        "seed": seed,
        "metrics": flat_metrics(eval_results, zoom),
        "val_before": train_results.get("val_before", {}),
        "val_after": train_results["val_after"],
        "zoom": zoom,
        "trace": read_training_trace(run_dir),
        "seconds": time.perf_counter() - start,
    }
    (run_dir / RESULTS_FILE).write_text(json.dumps(results, indent=2) + "\n")
    (run_dir / "error.txt").unlink(missing_ok=True)
    return results


def load_results(out_dir: Path) -> list[dict]:
    """Every finished run's ``bench.json`` under ``out_dir``, rows in :data:`ROWS` order."""
    results = [json.loads(p.read_text()) for p in out_dir.glob(f"*/seed=*/{RESULTS_FILE}")]
    order = list(ROWS)
    return sorted(
        (r for r in results if r["row"] in ROWS), key=lambda r: (order.index(r["row"]), r["seed"])
    )


def results_table(results: list[dict], out_dir: Path) -> Table:
    """Mean +- std over seeds of every row: one :class:`endosfm3d.table.Run` per result."""
    runs = [
        Run(
            out_dir / r["row"] / f"seed={r['seed']}" / RESULTS_FILE,
            {"K": ROWS[r["row"]].intrinsics, "pose": ROWS[r["row"]].pose},
            r["seed"],
            r["metrics"],
        )
        for r in results
    ]
    available = {c for r in results for c in r["metrics"]}
    columns = ",".join(c for c in COLUMNS if c in available)
    return build_table(runs, columns, ["fixed", "predicted"], "synthetic_bench")


def focal_plot(results: list[dict], path: Path) -> Path:
    """(a) training-batch focal vs truth by step, (b) per-frame focal over a zooming test
    sequence, for the first seed of every predicted-K row."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(11.0, 7.0), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 2)
    shown = [r for r in results if r["zoom"] or r["trace"]["step"]]
    first_seed = {}
    for r in shown:
        first_seed.setdefault(r["row"], r)
    for column, name in enumerate(FOCALS):
        training, zooming = axes[0, column], axes[1, column]
        for index, r in enumerate(first_seed.values()):
            colour = f"C{index}"
            label = f"{ROWS[r['row']].pose}, predicted K (seed {r['seed']})"
            trace = r["trace"]
            training.plot(trace["step"], trace[name], color=colour, label=label)
            if index == 0:
                training.plot(
                    trace["step"],
                    trace[f"{name}_gt"],
                    color="k",
                    ls=":",
                    lw=0.8,
                    label=f"truth (batch mean, seed {r['seed']})",
                )
            if r["zoom"]:
                sequence, series = next(iter(r["zoom"].items()))
                frames = range(len(series[f"{name}_true"]))
                zooming.plot(
                    frames,
                    series[f"{name}_pred"],
                    color=colour,
                    label=f"{label}: r = {series[f'{name}_corr']:.2f}",
                )
                if index == 0:
                    zooming.plot(frames, series[f"{name}_true"], color="k", lw=2, label="truth")
                    zooming.set_title(f"(b) {name} per frame, zooming test sequence {sequence}")
        training.set_title(f"(a) {name} of the training batches")
        training.set_xlabel("step")
        zooming.set_xlabel("frame")
        for ax in (training, zooming):
            ax.set_ylabel(f"{name} (px)")
            ax.grid(alpha=0.3)
            if ax.has_data():
                ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    return path


def _run_job(row: str, seed: int, out_dir: Path, overrides: Sequence[str], threads: int) -> dict:
    """:func:`run_one` in a worker process with ``threads`` torch threads."""
    torch.set_num_threads(threads)
    torch.set_float32_matmul_precision("high")
    return run_one(row, seed, out_dir, overrides)


def run_benchmark(
    out_dir: Path,
    rows: Sequence[str] = tuple(ROWS),
    seeds: Sequence[int] = SEEDS,
    overrides: Sequence[str] = (),
    jobs: int = 1,
    threads: int | None = None,
) -> Table:
    """Every missing run, then the table and the plot from every finished run.

    With ``jobs`` > 1 the runs go to that many worker processes with ``threads // jobs`` torch
    threads each: at this benchmark's small images one process cannot keep two cores busy
    (measured: 308 s per run on 2 threads, 250-315 s on 1 thread with a second run beside it).

    A failing run is logged (its traceback in ``<run>/error.txt``) and the others go on;
    :class:`RuntimeError` at the end names the failures, after the table of the rest.
    """
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise ValueError(f"unknown benchmark rows {unknown}; expected some of {list(ROWS)}")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    threads = threads or torch.get_num_threads()
    jobs_todo = []
    for row in rows:
        for seed in seeds:
            if (out_dir / row / f"seed={seed}" / RESULTS_FILE).is_file():
                print(f"{row} seed={seed}: done before, skipped", flush=True)
            else:
                jobs_todo.append((row, seed))
    failed = []
    start = time.perf_counter()

    def report(number: int, row: str, seed: int, result: dict | None, error: str | None) -> None:
        run_dir = out_dir / row / f"seed={seed}"
        prefix = f"[{number}/{len(jobs_todo)}] {row} seed={seed}"
        if error is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "error.txt").write_text(error)
            log.error("%s failed:\n%s", prefix, error)
            failed.append(str(run_dir))
            return
        shown = ", ".join(
            f"{k} {v:.3f}"
            for k, v in result["metrics"].items()
            if k in ("abs_rel", "snippet_ate", "fx_err", "zoom/fx_corr")
        )
        elapsed = (time.perf_counter() - start) / 60
        print(
            f"{prefix}: {result['seconds']:.0f} s ({shown}); {elapsed:.1f} min so far", flush=True
        )

    if jobs == 1:
        for number, (row, seed) in enumerate(jobs_todo, start=1):
            print(f"[{number}/{len(jobs_todo)}] {row} seed={seed}: running", flush=True)
            try:
                report(number, row, seed, _run_job(row, seed, out_dir, overrides, threads), None)
            except Exception:
                report(number, row, seed, None, traceback.format_exc())
    elif jobs_todo:
        print(
            f"{len(jobs_todo)} runs on {jobs} processes of {max(1, threads // jobs)} threads",
            flush=True,
        )
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(jobs, mp_context=context) as pool:
            futures = {
                pool.submit(
                    _run_job, row, seed, out_dir, list(overrides), max(1, threads // jobs)
                ): (row, seed)
                for row, seed in jobs_todo
            }
            for number, future in enumerate(as_completed(futures), start=1):
                row, seed = futures[future]
                try:
                    report(number, row, seed, future.result(), None)
                except Exception:
                    report(number, row, seed, None, traceback.format_exc())
    results = load_results(out_dir)
    if not results:
        raise RuntimeError(f"no finished run under {out_dir}; failed: {failed}")
    table = results_table(results, out_dir)
    paths = write_table(table, out_dir / "table")
    (out_dir / "runs.json").write_text(
        json.dumps(
            [{k: r[k] for k in ("row", "seed", "metrics", "seconds")} for r in results], indent=2
        )
        + "\n"
    )
    focal_plot(results, out_dir / "focal.png")
    print(to_markdown(table))
    print("wrote " + ", ".join(str(p) for p in (*paths.values(), out_dir / "focal.png")))
    if failed:
        raise RuntimeError(f"{len(failed)} runs failed (see error.txt): {failed}")
    return table


def main(argv: list[str] | None = None) -> Table:
    parser = argparse.ArgumentParser(
        prog="python -m endosfm3d.synthetic_bench", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", type=Path, default=Path("runs/synthetic_bench"))
    parser.add_argument("--rows", default=",".join(ROWS), help="comma-separated rows of ROWS")
    parser.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    parser.add_argument("--threads", type=int, default=2, help="torch threads in all")
    parser.add_argument("--jobs", type=int, default=1, help="runs trained side by side")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides added to every training run")
    args = parser.parse_args(argv)
    return run_benchmark(
        args.out,
        [r for r in args.rows.split(",") if r],
        [int(s) for s in args.seeds.split(",") if s],
        args.overrides,
        args.jobs,
        args.threads,
    )


if __name__ == "__main__":
    try:
        main()
    except (RuntimeError, ValueError) as error:
        sys.exit(f"error: {error}")
