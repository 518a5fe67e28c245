"""The synthetic self-calibration benchmark's scoring half (``experiments/synthetic_bench.sh``
trains and evaluates the runs first).

``python experiments/synthetic_bench.py rows --rows R --inits F`` prints the overrides of one
training per line: each row of ``R`` (``uncalibrated``, ``global``, ``fixed``, ``predicted``),
a row with a learnable camera once per initial focal of ``F``.

``python experiments/synthetic_bench.py evaluate OUT --zoom-knots N --jobs J`` runs
``endosfm3d.eval`` on every trained run under ``OUT`` that has no ``eval/metrics.json``, and on a
row with a learnable camera (with ``N`` > 0) again with a zoom profile of ``N`` knots into
``eval_zoom``, ``J`` evals side by side.

``python experiments/synthetic_bench.py render OUT`` renders the benchmark's sequences into the
cache once, before the trainings that read them run side by side.

``python experiments/synthetic_bench.py colmap OUT`` runs COLMAP's self-calibration
(:mod:`endosfm3d.baselines.colmap`) on the benchmark's test sequences from each initial focal,
one shared camera on fixed-K sequences and one camera per image on zooming ones, and writes
``OUT/colmap/initial_focal=F/eval/metrics.json`` in the layout of ``endosfm3d.eval`` (skipped
with a message where pycolmap is not installed).

``python experiments/synthetic_bench.py table OUT`` reads every run's ``eval/metrics.json``,
groups the test trajectories by scene (``colon``, ``abdomen``, ``colon-rotating``; the names of
``SyntheticDataModule.trajectories``), and writes

* ``OUT/table_depth.{md,json}``: depth AbsRel, RMSE, delta < 1.25 and the snippet ATE (mean over
  the test trajectories) per row, mean +- std over seeds;
* ``OUT/table_intrinsics.{md,json}``: per row and scene, on fixed-K test sequences the focal
  error where the estimate started and where it ended (%), the fraction of the initial error
  removed, the principal point error (% of W and H), and on zooming test sequences the
  per-frame correlation r with the true focal and the mean per-frame focal error (for a
  learnable row from its ``eval_zoom``, the calibration with a fitted zoom profile, where the
  run has one);
* ``OUT/identifiability.{md,json}``: what a 5 % focal error costs on each scene's test
  sequences with the exact geometry (:func:`endosfm3d.calibration.focal_identifiability`),
  beside the errors the rows reached;
* ``OUT/focal.png``: (a) the training cameras' focal error per self-calibration round, (b) the
  per-frame focal over a zooming test sequence.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import torch

from endosfm3d.calibration import CALIBRATION_METHODS, focal_identifiability
from endosfm3d.geometry import relative_pose
from endosfm3d.metrics import focal_tracking
from endosfm3d.table import recorded_overrides
from endosfm3d.train import compose_config

SCENES = ("colon", "abdomen", "colon-rotating")
DEPTH_COLUMNS = ("abs_rel", "rmse", "a1", "snippet_ate")
# the training overrides that name a row
ROW_KEYS = ("model/intrinsics", "model.camera.initial_focal")
# the intrinsics rows; those with a learnable camera per video are trained from each initial
# focal and scored a second time with a fitted zoom profile
ROWS = ("uncalibrated", "global", "fixed", "predicted")
CAMERA_ROWS = ("uncalibrated", "global")


def benchmark_data(experiment: str):
    """The benchmark's data module (its test split is what every row is scored on)."""
    from hydra.utils import instantiate

    cfg = compose_config("train", [f"+experiment={experiment}"])
    return instantiate(cfg.data), cfg


def scene_of(trajectory: str) -> tuple[str, str]:
    """``test3_colon-rotating_fixed`` -> (``colon-rotating``, ``fixed``)."""
    _, scene, intrinsics = trajectory.split("_")
    return scene, intrinsics


# --------------------------------------------------------------------------------- COLMAP
def run_colmap(out: Path, experiment: str, inits: list[float]) -> None:
    from endosfm3d.baselines.colmap import import_pycolmap, score_focals, self_calibrate
    from endosfm3d.data.synthetic.storage import frame_name

    try:
        import_pycolmap()
    except ImportError as error:
        print(f"COLMAP row skipped: {error}")
        return
    datamodule, _ = benchmark_data(experiment)
    for init in inits:
        target = out / "colmap" / f"initial_focal={init}" / "eval" / "metrics.json"
        if target.is_file():
            print(f"COLMAP from f/W = {init}: done before, skipped")
            continue
        results: dict = {"method": "colmap", "initial_focal": init, "intrinsics": {}, "details": {}}
        for trajectory in datamodule.trajectories():
            root = trajectory.dataset.roots[0]
            K_true = trajectory.dataset.intrinsics[0]
            width = trajectory.dataset.width
            frames = [root / "images" / frame_name(i) for i in range(len(K_true))]
            zoom = trajectory.K is None
            fit = self_calibrate(frames, init * width, camera="per_image" if zoom else "single")
            scores = score_focals(fit.focals, K_true)
            row: dict = {"registered_fraction": scores["registered_fraction"]}
            if zoom:
                row |= {"fx_corr": scores["fx_corr"], "fx_err": scores["fx_err_mean"]}
            else:
                # one shared camera: every registered frame has the same focal
                focal = fit.focal if fit.focal is not None else math.nan
                true = float(K_true[0, 0, 0])
                row |= {
                    "fx_err": 100 * abs(focal / true - 1),
                    "fx_err_init": 100 * abs(init * width / true - 1),
                }
            results["intrinsics"][trajectory.name] = row
            results["details"][trajectory.name] = {
                "focals": fit.focals,
                "num_registered": scores["num_registered"],
            }
            print(f"COLMAP f/W {init} {trajectory.name}: {row}", flush=True)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(results, indent=2, default=lambda v: None) + "\n")


# ------------------------------------------------------------------------- runs and evals
def training_rows(rows: list[str], inits: list[float]) -> list[list[str]]:
    """The overrides of one training per row (and initial focal, for a row with a camera)."""
    unknown = [row for row in rows if row not in ROWS]
    if not rows:
        raise ValueError(f"ROWS: no row to train (one or more of {', '.join(ROWS)})")
    if unknown:
        raise ValueError(f"ROWS: unknown row(s) {unknown} (one of {', '.join(ROWS)})")
    trainings = []
    for row in rows:
        if row in CAMERA_ROWS:
            trainings += [
                [f"model/intrinsics={row}", f"model.camera.initial_focal={init}"] for init in inits
            ]
        else:
            trainings.append([f"model/intrinsics={row}"])
    return trainings


def zoom_knots_count(text: str) -> int:
    """``ZOOM_KNOTS``: 0 (no zoom profile) or at least 2 knots."""
    if not text.isdigit() or int(text) == 1:
        raise argparse.ArgumentTypeError(
            f"ZOOM_KNOTS: 0 (no zoom profile) or at least 2 knots, got {text!r}"
        )
    return int(text)


def unexplained_fraction(text: str) -> float | None:
    """``UNEXPLAINED``: empty (the eval's default) or a fraction in [0, 1)."""
    if text == "":
        return None
    try:
        fraction = float(text)
    except ValueError:
        fraction = -1.0
    if not 0.0 <= fraction < 1.0:
        raise argparse.ArgumentTypeError(
            f"UNEXPLAINED: empty (the eval's default) or a fraction in [0, 1), got {text!r}"
        )
    return fraction


def positive_count(text: str) -> int:
    """``JOBS``: a whole number of at least 1."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"JOBS: a whole number of at least 1, got {text!r}")
    return int(text)


def trained_runs(out: Path) -> list[Path]:
    """Every training run under ``out`` (a directory with the training's ``metrics.json``)."""
    skipped = {"eval", "eval_zoom", "colmap"}
    return sorted(
        path.parent
        for path in out.glob("**/metrics.json")
        if not skipped & set(path.relative_to(out).parts[:-1])
    )


def has_camera(run: Path) -> bool:
    """Whether the run trained a row with a learnable camera per video."""
    overrides = recorded_overrides(json.loads((run / "metrics.json").read_text()))
    return overrides.get("model/intrinsics") in CAMERA_ROWS


def eval_commands(
    out: Path, zoom_knots: int, unexplained: float | None = None, method: str | None = None
) -> list[tuple[list[str], Path]]:
    """The ``endosfm3d.eval`` command lines still to run, each with the directory it writes:
    every run's test protocol (a learnable camera calibrated on each test video from the
    training's own wrong initial focal), and for a run with a camera, with ``zoom_knots`` > 0,
    the same with a fitted zoom profile, whose per-frame focal the table's zoom columns report
    (one focal per video has no correlation with the truth). ``unexplained``, when given, is
    the calibration's ``eval.calibration.unexplained_fraction`` (else the eval's default);
    ``method`` its ``eval.calibration.method`` (else the eval's default, the tracks;
    ``photometric`` reproduces the tables made before they were).
    Runs already evaluated are left out; with ``unexplained`` given, an eval of a row with a
    camera already scored with another fraction is refused (SystemExit naming it): its
    figures would be mixed into the same table."""
    commands, other = [], []
    for run in trained_runs(out):
        camera = has_camera(run)
        if unexplained is not None and camera:  # a fixed-K row calibrates nothing at test time
            for directory in (run / "eval", run / "eval_zoom"):
                if (directory / "metrics.json").is_file():
                    q = eval_setting(directory, "unexplained_fraction", 0.0)
                    if q is None or float(q) != unexplained:
                        other.append(f"{directory} ({q})")
        base = [
            sys.executable,
            "-m",
            "endosfm3d.eval",
            f"ckpt_path='{run}/checkpoints/last.ckpt'",
            "eval.calibration.initial_focal=prior",
        ]
        if unexplained is not None:
            base.append(f"eval.calibration.unexplained_fraction={unexplained}")
        if method:
            base.append(f"eval.calibration.method={method}")
        if not (run / "eval" / "metrics.json").is_file():
            commands.append(([*base, f"hydra.run.dir='{run}/eval'"], run / "eval"))
        profiled = zoom_eval(run / "eval" / "metrics.json").is_file()
        if zoom_knots and camera and not profiled:
            zoom = [f"eval.calibration.zoom_knots={zoom_knots}", f"hydra.run.dir='{run}/eval_zoom'"]
            commands.append(([*base, *zoom], run / "eval_zoom"))
    if other:
        sys.exit(
            f"error: UNEXPLAINED={unexplained}, but these evals were scored with another "
            f"eval.calibration.unexplained_fraction (None: no config): {', '.join(other)}; "
            "use another OUT for a table at this fraction (nothing is deleted)"
        )
    return commands


def run_evals(commands: list[tuple[list[str], Path]], jobs: int) -> None:
    """Runs the evals, ``jobs`` side by side with one torch thread each (and each one's output
    in ``DIR.log`` beside its directory), or one after the other on the console. Every eval
    runs even when one fails; then the failed ones are named, and the exit is non-zero."""
    from concurrent.futures import ThreadPoolExecutor

    def run(command: list[str], directory: Path) -> int:
        if jobs == 1:
            print(" ".join(command[1:]), flush=True)
            return subprocess.run(command, stdin=subprocess.DEVNULL).returncode
        log = directory.parent / f"{directory.name}.log"
        print(f"{' '.join(command[1:])} > {log}", flush=True)
        with open(log, "w") as output:
            env = os.environ | {"OMP_NUM_THREADS": "1"}
            return subprocess.run(
                command, stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT, env=env
            ).returncode

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        codes = list(pool.map(lambda item: run(*item), commands))
    failed = [(directory, code) for (_, directory), code in zip(commands, codes) if code != 0]
    if failed:
        named = ", ".join(f"{directory} (exit {code})" for directory, code in failed)
        raise SystemExit(f"{len(failed)} of {len(commands)} evals failed: {named}")


# ---------------------------------------------------------------------------------- tables
def row_label(eval_path: Path) -> tuple[str, int | None]:
    """("intrinsics, initial f/W", seed) of a run from its training metrics.json."""
    results = json.loads(eval_path.read_text())
    if results.get("method") == "colmap":
        return f"COLMAP, {results['initial_focal']}", None
    overrides = recorded_overrides(
        json.loads((eval_path.parent.parent / "metrics.json").read_text())
    )
    label = ", ".join(overrides[k] for k in ROW_KEYS if k in overrides)
    seed = overrides.get("seed")
    return label, int(seed) if seed is not None else 0


def _mean_std(values: list[float]) -> str:
    values = [v for v in values if v is not None and not math.isnan(v)]
    if not values:
        return "-"
    mean = statistics.fmean(values)
    return f"{mean:.2f}" if len(values) == 1 else f"{mean:.2f} ± {statistics.stdev(values):.2f}"


def summarise_run(results: dict) -> dict:
    """Flat per-run metrics: depth, mean snippet ATE and per (scene, kind) intrinsics means."""
    flat: dict = {}
    for key in ("abs_rel", "rmse", "a1"):
        if key in results.get("depth", {}):
            flat[key] = results["depth"][key]
    ates = [p["snippet_ate"] for p in results.get("pose", {}).values()]
    if ates:
        flat["snippet_ate"] = statistics.fmean(ates)
    grouped: dict = defaultdict(list)
    for name, values in results.get("intrinsics", {}).items():
        grouped[scene_of(name)].append(values)
    for (scene, kind), rows in grouped.items():
        for key in sorted({k for r in rows for k in r}):
            numbers = [r[key] for r in rows if r.get(key) is not None]
            if numbers:
                flat[f"{scene}/{kind}/{key}"] = statistics.fmean(numbers)
    return flat


def eval_setting(eval_dir: Path, key: str, absent=None):
    """``eval.calibration.<key>`` of the eval written to ``eval_dir`` (its resolved Hydra
    config); ``absent`` when the config does not name it (an eval from before the option), and
    None without a config."""
    from omegaconf import OmegaConf

    config_file = eval_dir / ".hydra" / "config.yaml"
    if not config_file.is_file():
        return None
    return OmegaConf.select(OmegaConf.load(config_file), f"eval.calibration.{key}", default=absent)


def zoom_eval(eval_path: Path) -> Path:
    """The run's eval with a fitted zoom profile beside its ``eval/metrics.json`` (it may not
    exist)."""
    return eval_path.parent.parent / "eval_zoom" / "metrics.json"


def run_summaries(out: Path) -> dict[str, list[dict]]:
    """Per row label, every run's :func:`summarise_run` of its ``eval/metrics.json``.

    Where every run of a label also has ``eval_zoom/metrics.json`` (a learnable row scored
    again with a fitted zoom profile, ``eval.calibration.zoom_knots``), the zooming sequences'
    figures (every ``*/zoom/*`` key) come from it, and ``zoom_knots`` says how many knots.
    Without a profile a learnable camera's focal is one number per video, whose correlation
    with the truth is undefined; a label with the profile for only some runs keeps the plain
    eval for all, so no mean mixes the two."""
    paths: dict[str, list[Path]] = defaultdict(list)
    for path in sorted(out.glob("**/eval/metrics.json")):
        paths[row_label(path)[0]].append(path)
    runs: dict[str, list[dict]] = {}
    for label, evals in paths.items():
        profiled = all(zoom_eval(path).is_file() for path in evals)
        runs[label] = []
        for path in evals:
            flat = summarise_run(json.loads(path.read_text()))
            # evals from before the option kept every pixel
            flat["unexplained_fraction"] = eval_setting(path.parent, "unexplained_fraction", 0.0)
            # evals from before the option (and before the tracks were the default) fitted the
            # frame pairs
            flat["calibration_method"] = eval_setting(path.parent, "method", "photometric")
            if profiled:
                flat["zoom_unexplained_fraction"] = eval_setting(
                    zoom_eval(path).parent, "unexplained_fraction", 0.0
                )
                flat["zoom_calibration_method"] = eval_setting(
                    zoom_eval(path).parent, "method", "photometric"
                )
                zoom = summarise_run(json.loads(zoom_eval(path).read_text()))
                flat = {k: v for k, v in flat.items() if "/zoom/" not in k}
                flat |= {k: v for k, v in zoom.items() if "/zoom/" in k}
                flat["zoom_knots"] = eval_setting(zoom_eval(path).parent, "zoom_knots")
            runs[label].append(flat)
    return runs


def _setting_note(values: dict[str, str], one: str, several: str) -> list[str]:
    """The note on one setting of the learnable rows (``values``: each row label's, a comma
    where its runs differ): ``one`` and the value where every row has the same, else
    ``several`` and each row's; none without rows."""
    if len(set(values.values())) == 1:
        return [f"{one} {next(iter(values.values()))} (a comma: the runs differ)."]
    if values:
        return [several + "; ".join(f"{label}: {value}" for label, value in values.items()) + "."]
    return []


def setting_notes(runs: dict[str, list[dict]]) -> list[str]:
    """The lines under the intrinsics table that say how its learnable rows were calibrated at
    test time: the fit (``eval.calibration.method``), the zoom profile's knots of their zoom
    columns, and for the frame pairs' fit the fraction of pixels left out of it
    (``eval.calibration.unexplained_fraction``; it changes every focal)."""
    notes = []
    methods = {}
    for label, rs in sorted(runs.items()):
        if label.split(",")[0] in CAMERA_ROWS:
            methods[label] = ",".join(
                sorted(
                    {str(r.get("calibration_method", "photometric")) for r in rs}
                    | {
                        str(r.get("zoom_calibration_method", "photometric"))
                        for r in rs
                        if "zoom_knots" in r
                    }
                )
            )
    notes += _setting_note(
        methods,
        "Test-time calibration of the learnable rows by `eval.calibration.method`",
        "Test-time calibration by different `eval.calibration.method`: ",
    )
    knots = sorted(
        {str(r["zoom_knots"] or "?") for rs in runs.values() for r in rs if "zoom_knots" in r}
    )
    if knots:
        notes.append(
            "Zoom columns of the learnable rows: the test-time calibration with a fitted zoom "
            f"profile (`eval.calibration.zoom_knots={','.join(knots)}`, each run's "
            "`eval_zoom`)."
        )
    # the fraction only matters where a camera is calibrated at test time; each label's
    # fixed-K columns come from its plain evals, its zoom columns from the zoom evals if any
    fractions = {}
    for label, rs in sorted(runs.items()):
        if label.split(",")[0] not in CAMERA_ROWS:
            continue
        # the fraction is the frame pairs' option: a track fit leaves no pixel out
        plain = sorted(
            {
                str(r.get("unexplained_fraction"))
                for r in rs
                if r.get("calibration_method", "photometric") == "photometric"
            }
        )
        zoom = sorted(
            {
                str(r["zoom_unexplained_fraction"])
                for r in rs
                if "zoom_knots" in r
                and r.get("zoom_calibration_method", "photometric") == "photometric"
            }
        )
        if not plain and not zoom:
            continue
        fractions[label] = ",".join(plain) + (
            f" (zoom columns {','.join(zoom)})" if zoom and zoom != plain else ""
        )
    notes += _setting_note(
        fractions,
        "The frame pairs' test-time calibration with `eval.calibration.unexplained_fraction`",
        "The frame pairs' test-time calibration with different "
        "`eval.calibration.unexplained_fraction` (a comma: the row's runs differ; None: an "
        "eval without its config): ",
    )
    return [line for note in notes for line in ("", note)]  # a paragraph each


def write_tables(out: Path, experiment: str) -> None:
    runs = run_summaries(out)
    if not runs:
        sys.exit(
            f"error: no eval/metrics.json under {out}; run experiments/synthetic_bench.sh first"
        )
    order = sorted(runs, key=lambda label: (label.split(",")[0] != "fixed", label))

    lines = [
        "| K, initial f/W | runs | AbsRel ↓ | RMSE ↓ | δ<1.25 ↑ | ATE (snippet) ↓ |",
        "|---|---|---|---|---|---|",
    ]
    for label in order:
        if label.startswith("COLMAP"):
            continue
        cells = [_mean_std([r.get(c, math.nan) for r in runs[label]]) for c in DEPTH_COLUMNS]
        lines.append(f"| {label} | {len(runs[label])} | " + " | ".join(cells) + " |")
    (out / "table_depth.md").write_text("\n".join(lines) + "\n")

    header = (
        "| K, initial f/W | scene | runs | f % at start | f % ↓ | init error removed | cx % ↓ | "
        "cy % ↓ | zoom r ↑ | zoom f % ↓ |"
    )
    lines = [header, "|---|---|---|---|---|---|---|---|---|---|"]
    summary: dict = {}
    for label in order:
        if label.startswith("fixed"):
            continue
        for scene in SCENES:
            rows = runs[label]

            def column(key: str, kind: str = "fixed", rows=rows, scene=scene) -> list[float]:
                name = f"{scene}/{kind}/{key}"
                return [r[name] for r in rows if name in r]

            start, final = column("fx_err_init"), column("fx_err")
            removed = [1 - f / s for s, f in zip(start, final) if s > 0]
            cells = [
                _mean_std(start),
                _mean_std(final),
                _mean_std([100 * r for r in removed]) + (" %" if removed else ""),
                _mean_std(column("cx_err")),
                _mean_std(column("cy_err")),
                _mean_std(column("fx_corr", "zoom")),
                _mean_std(column("fx_err", "zoom")),
            ]
            lines.append(f"| {label} | {scene} | {len(rows)} | " + " | ".join(cells) + " |")
            summary[f"{label} | {scene}"] = {
                "fx_err_init": start,
                "fx_err": final,
                "zoom_fx_corr": column("fx_corr", "zoom"),
                "zoom_fx_err": column("fx_err", "zoom"),
            }
    lines += setting_notes(runs)
    (out / "table_intrinsics.md").write_text("\n".join(lines) + "\n")
    (out / "table_intrinsics.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "table_depth.json").write_text(json.dumps(runs, indent=2) + "\n")
    write_identifiability(out, experiment, summary)
    focal_plot(out, order)
    for name in ("table_depth.md", "table_intrinsics.md", "identifiability.md"):
        print((out / name).read_text())
    print(f"wrote {out}/table_depth.md, table_intrinsics.md, identifiability.md, focal.png")


def exact_identifiability(depth_at, poses: torch.Tensor, intrinsics: torch.Tensor, gap: int):
    """:func:`focal_identifiability` of every third frame pair ``gap`` apart at a sequence's
    exact geometry, as the benchmark scores each scene: ``depth_at(t)`` the (H, W) true depth
    of frame t, ``poses`` (N, 4, 4) camera-to-world, ``intrinsics`` (N, 3, 3) per frame."""
    poses = poses.double()
    targets = range(0, len(poses) - gap, 3)
    return focal_identifiability(
        [depth_at(t) for t in targets],
        [relative_pose(poses[t + gap], poses[t]) for t in targets],
        [intrinsics[t] for t in targets],
    )


def trajectory_identifiability(trajectory, gap: int):
    """:func:`exact_identifiability` of a test trajectory of the synthetic datamodule, from
    its dataset's true depth, poses and per-frame K."""
    dataset = trajectory.dataset
    return exact_identifiability(
        lambda t: dataset.load_depth(t)[0], dataset.poses[0], dataset.intrinsics[0], gap
    )


def identifiability_configuration(experiment: str, cfg) -> dict:
    """What the identifiability figures depend on (the data config: the test split's
    sequences, size and frame gap): a cache of another configuration, or of the older layout
    (scenes only), is computed again."""
    from omegaconf import OmegaConf

    gap = max(abs(o) for o in cfg.data.frame_ids)
    data = OmegaConf.to_container(cfg.data, resolve=True)
    return {"experiment": experiment, "gap": gap, "data": data}


def write_identifiability(out: Path, experiment: str, summary: dict) -> None:
    """The exact-geometry identifiability of every scene's fixed-K test sequences (at the
    data's resolution and frame gaps), beside the focal errors each row reached there."""
    cache = out / "identifiability.json"
    datamodule, cfg = benchmark_data(experiment)
    key = identifiability_configuration(experiment, cfg)
    gap = key["gap"]
    cached = json.loads(cache.read_text()) if cache.is_file() else {}
    if cached.get("configuration") == key:
        by_scene = cached["scenes"]
    else:
        by_scene = defaultdict(list)
        for trajectory in datamodule.trajectories():
            scene, kind = scene_of(trajectory.name)
            if kind != "fixed":
                continue
            by_scene[scene].append(trajectory_identifiability(trajectory, gap).to_dict())
        cache.write_text(json.dumps({"configuration": key, "scenes": by_scene}, indent=2) + "\n")
    labels = sorted({k.split(" | ")[0] for k in summary})
    header = [
        "scene",
        "residual of a 5 % focal error (px)",
        "focal tolerance (%)",
        "rotation per pair (deg)",
        *(f"f % ({label})" for label in labels),
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for scene in SCENES:
        reports = by_scene.get(scene, [])
        if not reports:
            continue
        cells = [
            scene,
            f"{statistics.fmean(r['residual_px'] for r in reports):.4f}",
            f"{statistics.fmean(r['focal_tolerance'] for r in reports):.1f}",
            f"{statistics.fmean(r['rotation_deg'] for r in reports):.2f}",
            *(
                _mean_std(summary.get(f"{label} | {scene}", {}).get("fx_err", []))
                for label in labels
            ),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    (out / "identifiability.md").write_text("\n".join(lines) + "\n")


def focal_plot(out: Path, order: list[str]) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(12.0, 4.5), layout="constrained")
    FigureCanvasAgg(figure)
    rounds_ax, zoom_ax = figure.subplots(1, 2)
    for index, path in enumerate(sorted(out.glob("**/calibration.json"))):
        rounds = json.loads(path.read_text())
        label = (
            row_label(path.parents[2] / "eval" / "metrics.json")[0]
            if (path.parents[2] / "eval").is_dir()
            else path.parents[2].name
        )
        epochs = [r["epoch"] for r in rounds]
        errors = [
            statistics.fmean(abs(c["error_percent"]) for c in r["cameras"].values()) for r in rounds
        ]
        rounds_ax.plot(
            epochs, errors, marker="o", color=f"C{index % 10}", label=label if index < 10 else None
        )
    rounds_ax.set_xlabel("epoch (end of)")
    rounds_ax.set_ylabel("mean |focal error| of the training cameras (%)")
    rounds_ax.set_title("(a) self-calibration rounds, training videos")
    rounds_ax.grid(alpha=0.3)
    if rounds_ax.has_data():
        rounds_ax.legend(fontsize=7)
    shown = False
    for index, label in enumerate(order):
        for path in sorted(out.glob("**/eval/metrics.json")):
            if row_label(path)[0] != label:
                continue
            # a learnable row's per-frame focal: with its fitted zoom profile where it has one
            if zoom_eval(path).is_file():
                path = zoom_eval(path)
            details = json.loads(path.read_text()).get("details", {}).get("intrinsics", {})
            zooms = [
                (n, d) for n, d in details.items() if "gt_focal_per_frame" in d and "rotating" in n
            ]
            if not zooms:
                break
            name, series = zooms[0]
            if not shown:
                zoom_ax.plot(series["gt_focal_per_frame"], color="k", lw=2, label="truth")
                zoom_ax.set_title(f"(b) focal per frame, zooming test sequence {name}")
                shown = True
            r = focal_tracking_r(series)
            zoom_ax.plot(
                series["focal_per_frame"], color=f"C{index % 10}", label=f"{label}: r = {r:.2f}"
            )
            break
    zoom_ax.set_xlabel("frame")
    zoom_ax.set_ylabel("fx (px)")
    zoom_ax.grid(alpha=0.3)
    if zoom_ax.has_data():
        zoom_ax.legend(fontsize=7)
    path = out / "focal.png"
    figure.savefig(path, dpi=120)
    return path


def focal_tracking_r(series: dict) -> float:
    """Pearson r of a saved per-frame focal series with its truth."""
    from endosfm3d.geometry import make_intrinsics

    def K(values):
        f = torch.tensor(values, dtype=torch.float64)
        return make_intrinsics(f, f, torch.zeros_like(f), torch.zeros_like(f))

    return focal_tracking(K(series["focal_per_frame"]), K(series["gt_focal_per_frame"]))["fx_corr"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("rows", "render", "evaluate", "colmap", "table"))
    parser.add_argument("out", type=Path, nargs="?", help="the benchmark's runs (not for rows)")
    parser.add_argument("--experiment", default="synthetic_bench")
    parser.add_argument("--inits", default="0.533,1.025", help="initial f / W")
    parser.add_argument("--rows", default=",".join(ROWS), help="the intrinsics rows to train")
    parser.add_argument("--zoom-knots", type=zoom_knots_count, default=4)
    parser.add_argument("--jobs", type=positive_count, default=1, help="evals side by side")
    parser.add_argument(
        "--unexplained-fraction",
        type=unexplained_fraction,
        default=None,
        help="eval.calibration.unexplained_fraction of the evals (empty: the eval's default)",
    )
    parser.add_argument(
        "--calibration-method",
        choices=("", *CALIBRATION_METHODS),
        default="",
        help="eval.calibration.method of the evals (empty: the eval's default, tracks)",
    )
    args = parser.parse_args(argv)
    try:
        inits = [float(v) for v in args.inits.split(",") if v]
    except ValueError:
        parser.error(f"INITS: comma-separated initial f / W, got {args.inits!r}")
    if args.out is None and args.command != "rows":
        parser.error(f"{args.command}: the benchmark's directory OUT is missing")
    if args.command == "rows":
        try:
            trainings = training_rows([r for r in args.rows.split(",") if r], inits)
        except ValueError as error:
            parser.exit(2, f"{error}\n")
        print("\n".join(" ".join(training) for training in trainings))
    elif args.command == "evaluate":
        commands = eval_commands(
            args.out, args.zoom_knots, args.unexplained_fraction, args.calibration_method or None
        )
        run_evals(commands, args.jobs)
    elif args.command == "render":
        benchmark_data(args.experiment)[0].prepare_data()
    elif args.command == "colmap":
        run_colmap(args.out, args.experiment, inits)
    else:
        write_tables(args.out, args.experiment)


if __name__ == "__main__":
    main()
