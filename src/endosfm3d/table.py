"""The papers' tables from a folder of runs: ``python -m endosfm3d.table SWEEP_DIR``.

Reads every ``metrics.json`` under the folder, either written by ``endosfm3d.train`` (keys
``val_before``, ``val_after``, ``test`` of flat ``{"val/abs_rel": ...}`` dicts and
``config.overrides``) or by ``endosfm3d.eval`` (``depth``, ``pose.<trajectory>``,
``intrinsics.<trajectory>``). Runs are grouped into rows by their command-line overrides
(the seed, paths and the overrides every run shares left out), and every cell is the mean
+- sample standard deviation over the row's seeds; the best mean of each column is bold
(lowest, except the accuracies a1, a2, a3 and the correlations fx_corr, fy_corr). Writes
``table.md``, ``table.tex``, ``table.json`` (full precision) and ``table.png`` (bar plot of
the first column) next to the runs, or at ``--out PREFIX``.

Columns are chosen with ``--columns``: comma-separated presets (``depth``, ``pose``,
``intrinsics``, ``all``), metric names (``abs_rel``, ``sequence1/ate_mean``) or glob patterns
(``*/ape_sim3_rmse``). Eval files give the pose columns per trajectory and the intrinsics
columns ``fx_err``.. as the mean over trajectories of the per-trajectory estimate errors.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path

from endosfm3d.metrics import DEPTH_COLUMNS, INTRINSICS_COLUMNS

# overrides that never distinguish rows (the sweep's hydra/default.yaml leaves them out of
# folder names too)
IGNORED_OVERRIDES = (
    "seed",
    "ckpt_path",
    "data.root",
    "data.cache_dir",
    "paths.*",
    "trainer.fast_dev_run",
    "hydra.*",
)
HIGHER_IS_BETTER = ("a1", "a2", "a3", "fx_corr", "fy_corr")
PRESETS = {
    "depth": DEPTH_COLUMNS,
    "pose": ("*/ate_mean", "ate_snippet", "rot_err"),
    "intrinsics": tuple(f"{k}_err" for k in INTRINSICS_COLUMNS),
}
DEFAULT_COLUMNS = "depth,pose,intrinsics"
DISPLAY = {
    "abs_rel": ("AbsRel", "AbsRel"),
    "sq_rel": ("SqRel", "SqRel"),
    "rmse": ("RMSE", "RMSE"),
    "rmse_log": ("RMSElog", "RMSElog"),
    "a1": ("δ<1.25", r"$\delta<1.25$"),
    "a2": ("δ<1.25²", r"$\delta<1.25^2$"),
    "a3": ("δ<1.25³", r"$\delta<1.25^3$"),
    "ate_mean": ("ATE", "ATE"),
    "ate_snippet": ("ATE (snippet)", "ATE (snippet)"),
    "rot_err": ("RE", "RE"),
    "fx_err": ("fx %", r"$f_x$ \%"),
    "fy_err": ("fy %", r"$f_y$ \%"),
    "cx_err": ("cx %", r"$c_x$ \%"),
    "cy_err": ("cy %", r"$c_y$ \%"),
    "fx_corr": ("fx r", r"$f_x$ $r$"),
    "fy_corr": ("fy r", r"$f_y$ $r$"),
}
LATEX_SPECIAL = {
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "\\": r"\textbackslash{}",
}


@dataclass
class Run:
    """One run's metrics.

    Attributes:
        path: its ``metrics.json``.
        overrides: the command-line overrides of its training run, ``{key: value}``.
        seed: its seed, None if the overrides do not name one.
        metrics: flat ``{column: value}``.
    """

    path: Path
    overrides: dict[str, str]
    seed: int | None
    metrics: dict[str, float]


@dataclass
class Row:
    """Runs sharing every row-defining override; ``label`` holds their values."""

    label: tuple[str, ...]
    runs: list[Run] = field(default_factory=list)

    def values(self, column: str) -> list[float]:
        return [
            r.metrics[column]
            for r in self.runs
            if column in r.metrics and not math.isnan(r.metrics[column])
        ]

    def mean(self, column: str) -> float:
        values = self.values(column)
        return statistics.fmean(values) if values else math.nan

    def std(self, column: str) -> float:
        """Sample standard deviation over seeds (0 for a single run)."""
        values = self.values(column)
        if not values:
            return math.nan
        return statistics.stdev(values) if len(values) > 1 else 0.0


@dataclass
class Table:
    """Rows, their label columns and the metric columns shown."""

    label_keys: list[str]
    rows: list[Row]
    columns: list[str]

    def best(self, column: str) -> float:
        means = [m for m in (row.mean(column) for row in self.rows) if not math.isnan(m)]
        if not means:
            return math.nan
        return max(means) if higher_is_better(column) else min(means)


def higher_is_better(column: str) -> bool:
    return column.rsplit("/", 1)[-1] in HIGHER_IS_BETTER


def parse_overrides(overrides: list[str]) -> dict[str, str]:
    """``["model/pose=resnet", "~callbacks.x"]`` -> ``{"model/pose": "resnet", "~callbacks.x": ""}``."""
    parsed = {}
    for override in overrides:
        key, _, value = override.partition("=")
        parsed[key] = value
    return parsed


def _ignored(key: str) -> bool:
    bare = key.lstrip("+~")
    return any(fnmatch.fnmatchcase(bare, pattern) for pattern in IGNORED_OVERRIDES)


def flatten_train_metrics(results: dict, stage: str, path: Path) -> dict[str, float]:
    """The ``stage`` section of a training ``metrics.json``, its ``val/`` prefixes removed."""
    if stage not in results:
        raise KeyError(f"{path}: no '{stage}' section (has {sorted(results)}); choose --stage")
    return {key.split("/", 1)[-1]: float(value) for key, value in results[stage].items()}


def flatten_eval_metrics(results: dict) -> dict[str, float]:
    """An eval ``metrics.json`` as flat columns (see the module docstring)."""
    flat = {key: float(value) for key, value in results.get("depth", {}).items()}
    for trajectory, values in results.get("pose", {}).items():
        flat |= {f"{trajectory}/{key}": float(v) for key, v in values.items()}
    intrinsics = results.get("intrinsics", {})
    for trajectory, values in intrinsics.items():
        flat |= {
            f"{trajectory}/{key}": float(v)
            for key, v in values.items()
            if isinstance(v, (int, float))
        }
    if intrinsics:
        for key in INTRINSICS_COLUMNS:
            flat[f"{key}_err"] = statistics.fmean(v[key] for v in intrinsics.values())
    return flat


def is_eval_metrics(results: dict) -> bool:
    return "val_after" not in results and any(k in results for k in ("depth", "pose", "intrinsics"))


def _training_run_of(path: Path, results: dict, root: Path) -> dict | None:
    """The training ``metrics.json`` of the checkpoint an eval file scored, if found: the
    checkpoint's run folder, else the nearest folder above the eval file inside ``root``."""
    candidates = []
    if results.get("ckpt_path"):
        candidates.append(Path(results["ckpt_path"]).parent.parent / "metrics.json")
    folder = path.parent.parent
    while folder == root or root in folder.parents:
        candidates.append(folder / "metrics.json")
        folder = folder.parent
    for candidate in candidates:
        if candidate.is_file():
            train_results = json.loads(candidate.read_text())
            if not is_eval_metrics(train_results):
                return train_results
    return None


def _seed_from_path(path: Path, root: Path) -> int | None:
    for part in path.parent.relative_to(root).parts:
        if part.startswith("seed=") and part[5:].isdigit():
            return int(part[5:])
    return None


def load_runs(
    root: Path, pattern: str = "**/metrics.json", source: str = "auto", stage: str = "auto"
) -> list[Run]:
    """Every run under ``root``.

    Args:
        root: the sweep (or any) folder.
        pattern: glob of the metrics files below ``root``.
        source: "train", "eval" or "auto" (eval files if there are any, else training files).
        stage: section of the training files: "val_after", "test", "val_before" or "auto"
            ("test" when every training file has it, else "val_after").
    """
    root = Path(root).resolve()
    files = sorted(p.resolve() for p in root.glob(pattern) if p.is_file())
    if not files:
        raise FileNotFoundError(f"no {pattern} under {root}")
    loaded = []
    for path in files:
        try:
            loaded.append((path, json.loads(path.read_text())))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON ({error})") from error
    evals = [(p, r) for p, r in loaded if is_eval_metrics(r)]
    trains = [(p, r) for p, r in loaded if "val_after" in r]
    if source == "auto":
        source = "eval" if evals else "train"
    chosen = evals if source == "eval" else trains
    if not chosen:
        raise FileNotFoundError(f"no {source} metrics.json under {root} ({len(files)} other files)")
    if source == "train" and stage == "auto":
        stage = "test" if all("test" in r for _, r in chosen) else "val_after"
    runs = []
    for path, results in chosen:
        if source == "eval":
            train_results = _training_run_of(path, results, root) or {}
            metrics = flatten_eval_metrics(results)
        else:
            train_results = results
            metrics = flatten_train_metrics(results, stage, path)
        overrides = parse_overrides(train_results.get("config", {}).get("overrides", []))
        seed = overrides.get("seed")
        seed = (
            int(seed)
            if seed is not None and seed.lstrip("-").isdigit()
            else _seed_from_path(path, root)
        )
        if not overrides:
            # no record of the command line: the folder names the row
            relative = path.parent.relative_to(root).parts
            overrides = {"run": "/".join(p for p in relative if not p.startswith("seed=")) or "."}
        runs.append(
            Run(path, {k: v for k, v in overrides.items() if not _ignored(k)}, seed, metrics)
        )
    return runs


def group_rows(
    runs: list[Run], order: list[str] | None = None, name: str = "all"
) -> tuple[list[str], list[Row]]:
    """Group runs by the overrides that differ between them.

    Args:
        runs: from :func:`load_runs`.
        order: label values to put first, in this order (e.g. experiment names); other rows
            follow sorted by label.
        name: the label of the only row when no override differs.

    Returns:
        the label keys and the rows.
    """
    keys = sorted({k for r in runs for k in r.overrides})
    varying = [k for k in keys if len({r.overrides.get(k) for r in runs}) > 1]
    label_keys = varying or ["run"]
    rows: dict[tuple[str, ...], Row] = {}
    for run in runs:
        label = tuple(run.overrides.get(k, "-") for k in varying) if varying else (name,)
        row = rows.setdefault(label, Row(label))
        clash = [r for r in row.runs if run.seed is not None and r.seed == run.seed]
        if clash:
            raise ValueError(
                f"{clash[0].path} and {run.path} are the same row {dict(zip(label_keys, label))} "
                f"with the same seed {run.seed}; pass --pattern to pick one of them"
            )
        row.runs.append(run)
    order = order or []

    def rank(row: Row) -> tuple[int, tuple[str, ...]]:
        positions = [order.index(v) for v in row.label if v in order]
        return (min(positions) if positions else len(order), row.label)

    return label_keys, sorted(rows.values(), key=rank)


def select_columns(runs: list[Run], spec: str = DEFAULT_COLUMNS) -> list[str]:
    """Metric columns named by ``spec`` (presets, names, globs) that some run has."""
    available = list(dict.fromkeys(k for r in runs for k in r.metrics))
    chosen: list[str] = []
    for token in (t.strip() for t in spec.split(",") if t.strip()):
        if token == "all":
            patterns = available
        else:
            patterns = PRESETS.get(token, (token,))
        matched = [c for p in patterns for c in sorted(fnmatch.filter(available, p))]
        if not matched and token not in PRESETS:
            raise KeyError(
                f"no run has a metric matching {token!r}; available: {sorted(available)}"
            )
        chosen += [c for c in matched if c not in chosen]
    if not chosen:
        raise KeyError(f"no run has a metric of {spec!r}; available: {sorted(available)}")
    return chosen


def build_table(
    runs: list[Run],
    columns: str = DEFAULT_COLUMNS,
    order: list[str] | None = None,
    name: str = "all",
) -> Table:
    label_keys, rows = group_rows(runs, order, name)
    return Table(label_keys, rows, select_columns(runs, columns))


def _short_keys(keys: list[str]) -> list[str]:
    """``model/adapter`` -> ``adapter``, ``+experiment`` -> ``experiment`` unless ambiguous."""
    short = [k.lstrip("+~").replace(".", "/").rsplit("/", 1)[-1] for k in keys]
    return [s if short.count(s) == 1 else k for s, k in zip(short, keys)]


def _column_title(column: str, latex: bool) -> str:
    trajectory, _, metric = column.rpartition("/")
    name = DISPLAY.get(metric, (metric, _escape(metric)))[1 if latex else 0]
    if trajectory:
        name = f"{name} {_escape(trajectory) if latex else trajectory}"
    arrow = (
        ("$\\uparrow$" if latex else "↑")
        if higher_is_better(column)
        else ("$\\downarrow$" if latex else "↓")
    )
    return f"{name} {arrow}"


def _escape(text: str) -> str:
    return "".join(LATEX_SPECIAL.get(c, c) for c in text)


def _cell(table: Table, row: Row, column: str, decimals: int, latex: bool) -> str:
    mean = row.mean(column)
    if math.isnan(mean):
        return "-"
    text = f"{mean:.{decimals}f}"
    if len(row.values(column)) > 1:
        text += (" $\\pm$ " if latex else " ± ") + f"{row.std(column):.{decimals}f}"
    # ties at the shown precision are all best
    if round(mean, decimals) == round(table.best(column), decimals):
        text = f"\\textbf{{{text}}}" if latex else f"**{text}**"
    return text


def to_markdown(table: Table, decimals: int = 3) -> str:
    header = [
        *_short_keys(table.label_keys),
        "seeds",
        *(_column_title(c, False) for c in table.columns),
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in table.rows:
        cells = [
            *row.label,
            str(len(row.runs)),
            *(_cell(table, row, c, decimals, False) for c in table.columns),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def to_latex(table: Table, decimals: int = 3) -> str:
    n_labels = len(table.label_keys)
    header = [
        *(_escape(k) for k in _short_keys(table.label_keys)),
        "seeds",
        *(_column_title(c, True) for c in table.columns),
    ]
    lines = [
        "\\begin{tabular}{" + "l" * n_labels + "c" + "c" * len(table.columns) + "}",
        "\\toprule",
        " & ".join(header) + " \\\\",
        "\\midrule",
    ]
    for row in table.rows:
        cells = [
            *(_escape(v) for v in row.label),
            str(len(row.runs)),
            *(_cell(table, row, c, decimals, True) for c in table.columns),
        ]
        lines.append(" & ".join(cells) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}"]
    return "\n".join(lines)


def _or_none(value: float) -> float | None:
    return None if math.isnan(value) else value


def to_json(table: Table) -> dict:
    return {
        "label_keys": table.label_keys,
        "columns": table.columns,
        "rows": [
            {
                "label": dict(zip(table.label_keys, row.label)),
                "seeds": [r.seed for r in row.runs],
                "runs": [str(r.path) for r in row.runs],
                # null where no run of the row has the metric
                "mean": {c: _or_none(row.mean(c)) for c in table.columns},
                "std": {c: _or_none(row.std(c)) for c in table.columns},
            }
            for row in table.rows
        ],
    }


def bar_plot(table: Table, path: Path, column: str | None = None) -> Path:
    """Mean +- std of ``column`` (default: the first) per row, the best bar highlighted."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    column = column or table.columns[0]
    if column not in table.columns:
        raise KeyError(f"--plot {column!r} is not a column of the table {table.columns}")
    labels = [", ".join(row.label) for row in table.rows]
    means = [row.mean(column) for row in table.rows]
    stds = [row.std(column) for row in table.rows]
    best = table.best(column)
    figure = Figure(figsize=(max(4.0, 0.9 * len(labels) + 1.5), 4.0), layout="constrained")
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    colours = ["tab:orange" if m == best else "tab:blue" for m in means]
    ax.bar(range(len(labels)), means, yerr=stds, color=colours, capsize=4)
    ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(_column_title(column, latex=False))
    ax.set_title(f"{_column_title(column, latex=False)}: mean ± std over seeds")
    ax.grid(axis="y", alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=150)
    return path


def write_table(
    table: Table, prefix: Path, decimals: int = 3, plot_column: str | None = None
) -> dict[str, Path]:
    """``prefix.md``, ``.tex``, ``.json`` and ``.png``; returns the paths by suffix."""
    prefix.parent.mkdir(parents=True, exist_ok=True)
    paths = {
        suffix: prefix.with_name(prefix.name + suffix)
        for suffix in (".md", ".tex", ".json", ".png")
    }
    paths[".md"].write_text(to_markdown(table, decimals) + "\n")
    paths[".tex"].write_text(to_latex(table, decimals) + "\n")
    paths[".json"].write_text(json.dumps(to_json(table), indent=2) + "\n")
    bar_plot(table, paths[".png"], plot_column)
    return paths


def main(argv: list[str] | None = None) -> Table:
    parser = argparse.ArgumentParser(
        prog="python -m endosfm3d.table", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("sweep_dir", type=Path, help="folder holding the runs' metrics.json")
    parser.add_argument(
        "--columns",
        default=DEFAULT_COLUMNS,
        help="presets (depth, pose, intrinsics, all), metric names or globs",
    )
    parser.add_argument("--source", choices=("auto", "train", "eval"), default="auto")
    parser.add_argument(
        "--stage", default="auto", help="training files: val_after, test, val_before"
    )
    parser.add_argument("--pattern", default="**/metrics.json", help="glob of the metrics files")
    parser.add_argument("--order", default="", help="comma-separated label values to list first")
    parser.add_argument("--plot", default=None, help="column of the bar plot (default: the first)")
    parser.add_argument("--decimals", type=int, default=3)
    parser.add_argument(
        "--out", type=Path, default=None, help="output prefix (default SWEEP_DIR/table)"
    )
    args = parser.parse_args(argv)

    runs = load_runs(args.sweep_dir, args.pattern, args.source, args.stage)
    table = build_table(
        runs, args.columns, [o for o in args.order.split(",") if o], args.sweep_dir.resolve().name
    )
    paths = write_table(table, args.out or args.sweep_dir / "table", args.decimals, args.plot)
    print(to_markdown(table, args.decimals))
    print(
        f"{len(runs)} runs, {len(table.rows)} rows; wrote "
        + ", ".join(str(p) for p in paths.values())
    )
    return table


if __name__ == "__main__":
    try:
        main()
    except (FileNotFoundError, KeyError, ValueError) as error:
        sys.exit(f"error: {error.args[0] if error.args else error}")
