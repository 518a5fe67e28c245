"""The papers' tables from a folder of runs: ``python -m endosfm3d.table SWEEP_DIR``.

Reads every ``metrics.json`` under the folder, either written by ``endosfm3d.train`` (keys
``val_before``, ``val_after``, ``test`` of flat ``{"val/abs_rel": ...}`` dicts and
``config.overrides``) or by ``endosfm3d.eval`` (``depth``, ``pose.<trajectory>``,
``intrinsics.<trajectory>``). Runs are grouped into rows by their command-line overrides
(the seed, paths and the overrides every run shares left out), and every cell is the mean
+- sample standard deviation over the row's seeds; the best mean of each column is bold
(lowest, except the accuracies a1, a2, a3 and the correlations fx_corr, fy_corr). A cell
with a NaN seed shows ``NaN`` and how many seeds were finite, one with seeds lacking the
metric shows how many had it; neither is ever bold, and both are warned about. Run folders
without a ``metrics.json``, and files that are empty, unreadable or of the other kind (an
eval file in a table of training runs), are listed as skipped, on the terminal and in
``table.json``. Writes ``table.md``, ``table.tex``, ``table.json`` (full precision) and
``table.png`` (bar plot of the first column) next to the runs, or at ``--out PREFIX``.

Metric names are those of validation and ``endosfm3d.eval``: depth ``abs_rel sq_rel rmse
rmse_log a1 a2 a3``; pose ``snippet_ate`` (mean snippet ATE), ``snippet_ate_std``,
``ape_sim3_rmse``, ``rotation_error`` (radians); intrinsics ``fx_err fy_err cx_err cy_err``
(% error). Columns are chosen with ``--columns``: comma-separated presets (``depth``,
``pose``, ``intrinsics``, ``all``), metric names (``abs_rel``, ``sequence1/snippet_ate``) or
glob patterns (``*/ape_sim3_rmse``). Eval files give the pose columns per trajectory and the
intrinsics columns ``fx_err``.. as the mean over trajectories of the per-trajectory estimate
errors.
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

from endosfm3d.metrics import DEPTH_COLUMNS, INTRINSICS_COLUMNS, POSE_COLUMNS

# overrides that never distinguish rows (the sweep's hydra/default.yaml leaves them out of
# folder names too)
IGNORED_OVERRIDES = (
    "seed",
    "ckpt_path",
    "skip_finished",
    "data.root",
    "data.cache_dir",
    "paths.*",
    "trainer.fast_dev_run",
    "hydra.*",
)
HIGHER_IS_BETTER = ("a1", "a2", "a3", "fx_corr", "fy_corr")
# eval's intrinsics metrics per trajectory (endosfm3d.eval.evaluate_intrinsics), shown as
# their mean over the trajectories that have them
INTRINSICS_METRICS = (
    *(f"{k}_err" for k in INTRINSICS_COLUMNS),
    "fx_err_init",
    "fy_err_init",
    "fx_corr",
    "fy_corr",
    "focal_tolerance",
    "focal_pair_spread",
)
PRESETS = {
    "depth": DEPTH_COLUMNS,
    # validation logs them flat, eval per trajectory
    "pose": tuple(p for m in POSE_COLUMNS for p in (m, f"*/{m}")),
    "intrinsics": INTRINSICS_METRICS,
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
    "snippet_ate": ("ATE (snippet)", "ATE (snippet)"),
    "snippet_ate_std": ("ATE std", "ATE std"),
    "ape_sim3_rmse": ("APE Sim(3)", "APE Sim(3)"),
    "rotation_error": ("RE (rad)", "RE (rad)"),
    "fx_err": ("fx %", r"$f_x$ \%"),
    "fy_err": ("fy %", r"$f_y$ \%"),
    "cx_err": ("cx %", r"$c_x$ \%"),
    "cy_err": ("cy %", r"$c_y$ \%"),
    "fx_err_init": ("fx % at start", r"$f_x$ \% at start"),
    "fy_err_init": ("fy % at start", r"$f_y$ \% at start"),
    "focal_tolerance": ("f tolerance %", r"$f$ tolerance \%"),
    "focal_pair_spread": ("f pair spread %", r"$f$ pair spread \%"),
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
class Skipped:
    """A run left out of the table: its ``metrics.json`` (or run folder) and why."""

    path: Path
    reason: str


@dataclass
class Row:
    """Runs sharing every row-defining override; ``label`` holds their values."""

    label: tuple[str, ...]
    runs: list[Run] = field(default_factory=list)

    def values(self, column: str) -> list[float]:
        """The column's value of every run that has it, NaN included."""
        return [r.metrics[column] for r in self.runs if column in r.metrics]

    def finite(self, column: str) -> int:
        """How many runs have a finite value of the column."""
        return sum(math.isfinite(v) for v in self.values(column))

    def complete(self, column: str) -> bool:
        """Every run of the row has a finite value: the only rows a mean may be bold in."""
        return bool(self.runs) and self.finite(column) == len(self.runs)

    def mean(self, column: str) -> float:
        """Mean over the runs that have the column; NaN if none has it or any is NaN."""
        values = self.values(column)
        if not values or not all(math.isfinite(v) for v in values):
            return math.nan
        return statistics.fmean(values)

    def std(self, column: str) -> float:
        """Sample standard deviation over seeds (0 for a single run), NaN as :meth:`mean`."""
        values = self.values(column)
        if not values or not all(math.isfinite(v) for v in values):
            return math.nan
        return statistics.stdev(values) if len(values) > 1 else 0.0


@dataclass
class Table:
    """Rows, their label columns, the metric columns shown and the runs left out."""

    label_keys: list[str]
    rows: list[Row]
    columns: list[str]
    skipped: list[Skipped] = field(default_factory=list)

    def best(self, column: str) -> float:
        """The best mean over the rows whose every seed has a finite value."""
        means = [row.mean(column) for row in self.rows if row.complete(column)]
        if not means:
            return math.nan
        return max(means) if higher_is_better(column) else min(means)

    def is_best(self, row: Row, column: str, decimals: int | None = None) -> bool:
        """``row`` has the best mean of ``column`` (ties at ``decimals`` included)."""
        best = self.best(column)
        if not row.complete(column) or math.isnan(best):
            return False
        if decimals is None:
            return row.mean(column) == best
        return round(row.mean(column), decimals) == round(best, decimals)

    def warnings(self) -> list[str]:
        """One line per cell whose seeds are not all there and finite."""
        lines = []
        for row in self.rows:
            for column in self.columns:
                values = row.values(column)
                if not values or row.complete(column):
                    continue
                label = ", ".join(row.label)
                if row.finite(column) < len(values):
                    bad = [
                        str(r.path)
                        for r in row.runs
                        if not math.isfinite(r.metrics.get(column, 0.0))
                    ]
                    lines.append(
                        f"{label} / {column}: {row.finite(column)} of {len(row.runs)} seeds "
                        f"finite; shown as NaN (non-finite in {', '.join(bad)})"
                    )
                else:
                    lacking = [str(r.path) for r in row.runs if column not in r.metrics]
                    lines.append(
                        f"{label} / {column}: only {len(values)} of {len(row.runs)} seeds have it "
                        f"(missing in {', '.join(lacking)}); not compared for best"
                    )
        return lines


def higher_is_better(column: str) -> bool:
    return column.rsplit("/", 1)[-1] in HIGHER_IS_BETTER


def parse_overrides(overrides: list[str]) -> dict[str, str]:
    """Command-line overrides as a dict.

    ``["model/pose=resnet", "~callbacks.x"]`` -> ``{"model/pose": "resnet", "~callbacks.x": ""}``.
    """
    parsed = {}
    for override in overrides:
        key, _, value = override.partition("=")
        parsed[key] = value
    return parsed


def recorded_overrides(train_results: dict) -> dict[str, str]:
    """The command-line overrides a training ``metrics.json`` recorded, as a dict (empty when
    it has none)."""
    return parse_overrides(train_results.get("config", {}).get("overrides", []))


def _ignored(key: str) -> bool:
    bare = key.lstrip("+~")
    return any(fnmatch.fnmatchcase(bare, pattern) for pattern in IGNORED_OVERRIDES)


def flatten_train_metrics(results: dict, stage: str, path: Path) -> dict[str, float]:
    """The ``stage`` section of a training ``metrics.json``, its ``val/`` prefixes removed."""
    if stage not in results:
        raise KeyError(f"{path}: no '{stage}' section (has {sorted(results)}); choose --stage")
    return {key.split("/", 1)[-1]: float(value) for key, value in results[stage].items()}


def flatten_eval_metrics(results: dict) -> dict[str, float]:
    """An eval ``metrics.json`` as flat columns (see the module docstring); its ``details``
    (counts, scales, estimates) are not metrics and are left out."""

    def numbers(values: dict) -> dict[str, float]:
        return {k: float(v) for k, v in values.items() if isinstance(v, (int, float))}

    flat = numbers(results.get("depth", {}))
    for trajectory, values in results.get("pose", {}).items():
        flat |= {f"{trajectory}/{key}": v for key, v in numbers(values).items()}
    intrinsics = results.get("intrinsics", {})
    for trajectory, values in intrinsics.items():
        flat |= {f"{trajectory}/{key}": v for key, v in numbers(values).items()}
    for key in INTRINSICS_METRICS:
        per_trajectory = [v[key] for v in intrinsics.values() if key in v]
        if per_trajectory:
            flat[key] = statistics.fmean(per_trajectory)
    return flat


def is_eval_metrics(results: dict) -> bool:
    return "val_after" not in results and any(k in results for k in ("depth", "pose", "intrinsics"))


def _training_run_of(path: Path, results: dict, root: Path) -> tuple[Path, dict] | None:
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
            try:
                train_results = json.loads(candidate.read_text())
            except json.JSONDecodeError:
                continue
            if isinstance(train_results, dict) and "val_after" in train_results:
                return candidate.resolve(), train_results
    return None


def _seed_from_path(path: Path, root: Path) -> int | None:
    for part in path.parent.relative_to(root).parts:
        if part.startswith("seed=") and part[5:].isdigit():
            return int(part[5:])
    return None


def _read_metrics(path: Path) -> tuple[dict | None, str]:
    """A metrics file's content, or None and why it cannot be a run."""
    try:
        text = path.read_text()
    except OSError as error:
        return None, f"cannot read it ({error})"
    if not text.strip():
        return None, "empty file (the run was killed while writing it?)"
    try:
        results = json.loads(text)
    except json.JSONDecodeError as error:
        return None, f"not valid JSON ({error})"
    if not isinstance(results, dict):
        return None, f"not a metrics file (a JSON {type(results).__name__})"
    if "val_after" in results:
        return results, "train"
    if is_eval_metrics(results):
        return results, "eval"
    return None, f"neither a training nor an eval metrics.json (keys {sorted(results)})"


def _unfinished_runs(root: Path) -> list[Skipped]:
    """Run folders (they hold Hydra's ``.hydra``) below ``root`` without a metrics.json."""
    return [
        Skipped(hydra.parent, "no metrics.json: the run did not finish (killed or failed?)")
        for hydra in sorted(root.glob("**/.hydra"))
        if hydra.is_dir() and not (hydra.parent / "metrics.json").exists()
    ]


def load_runs(
    root: Path, pattern: str = "**/metrics.json", source: str = "auto", stage: str = "auto"
) -> tuple[list[Run], list[Skipped]]:
    """Every run under ``root``, and the runs left out with the reason.

    Args:
        root: the sweep (or any) folder.
        pattern: glob of the metrics files below ``root``.
        source: "train", "eval" or "auto" (eval files if there are any, else training files).
        stage: section of the training files: "val_after", "test", "val_before" or "auto"
            ("test" when every training file has it, else "val_after").

    Returns:
        the runs, and what was skipped: run folders without a metrics file, files that are
        empty, not JSON or of neither kind, files of the kind not tabled.
    """
    root = Path(root).resolve()
    files = sorted(p.resolve() for p in root.glob(pattern) if p.is_file())
    skipped = _unfinished_runs(root)
    if not files:
        raise FileNotFoundError(
            f"no {pattern} under {root}" + (f" ({len(skipped)} unfinished runs)" if skipped else "")
        )
    by_kind: dict[str, list[tuple[Path, dict]]] = {"train": [], "eval": []}
    for path in files:
        results, kind = _read_metrics(path)
        if results is None:
            skipped.append(Skipped(path, kind))
        else:
            by_kind[kind].append((path, results))
    if source == "auto":
        source = "eval" if by_kind["eval"] else "train"
    chosen = by_kind[source]
    if not chosen:
        raise FileNotFoundError(
            f"no {source} metrics.json under {root} ({len(files)} other files; skipped: "
            + "; ".join(f"{s.path}: {s.reason}" for s in skipped)
            + ")"
        )
    if source == "train" and stage == "auto":
        stage = "test" if all("test" in r for _, r in chosen) else "val_after"
    runs, used = [], set()
    for path, results in chosen:
        if source == "eval":
            found = _training_run_of(path, results, root)
            train_results = {}
            if found is not None:
                used.add(found[0])
                train_results = found[1]
            metrics = flatten_eval_metrics(results)
        else:
            train_results = results
            metrics = flatten_train_metrics(results, stage, path)
        overrides = recorded_overrides(train_results)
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
    other = "train" if source == "eval" else "eval"
    why = {
        "eval": "an eval metrics.json in a table of training runs (--source eval tables them)",
        "train": "a training run without an eval metrics.json below it (--source train "
        "tables validation metrics)",
    }[other]
    skipped += [Skipped(path, why) for path, _ in by_kind[other] if path not in used]
    return runs, skipped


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
    skipped: list[Skipped] | None = None,
) -> Table:
    label_keys, rows = group_rows(runs, order, name)
    return Table(label_keys, rows, select_columns(runs, columns), list(skipped or []))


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
    values = row.values(column)
    if not values:
        return "-"
    finite = row.finite(column)
    if finite < len(values):
        # a NaN seed is never dropped from a mean: the cell says so
        return f"NaN ({finite}/{len(row.runs)} finite)"
    mean = row.mean(column)
    text = f"{mean:.{decimals}f}"
    if len(values) > 1:
        text += (" $\\pm$ " if latex else " ± ") + f"{row.std(column):.{decimals}f}"
    if len(values) < len(row.runs):
        text += f" ({len(values)}/{len(row.runs)} seeds)"
    # ties at the shown precision are all best
    if table.is_best(row, column, decimals):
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
                # null where no run of the row has the metric or a run's value is not finite
                "mean": {c: _or_none(row.mean(c)) for c in table.columns},
                "std": {c: _or_none(row.std(c)) for c in table.columns},
                "finite_seeds": {c: row.finite(c) for c in table.columns},
            }
            for row in table.rows
        ],
        "warnings": table.warnings(),
        "skipped": [{"path": str(s.path), "reason": s.reason} for s in table.skipped],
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
    figure = Figure(figsize=(max(4.0, 0.9 * len(labels) + 1.5), 4.0), layout="constrained")
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    colours = ["tab:orange" if table.is_best(row, column) else "tab:blue" for row in table.rows]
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

    runs, skipped = load_runs(args.sweep_dir, args.pattern, args.source, args.stage)
    table = build_table(
        runs,
        args.columns,
        [o for o in args.order.split(",") if o],
        args.sweep_dir.resolve().name,
        skipped,
    )
    paths = write_table(table, args.out or args.sweep_dir / "table", args.decimals, args.plot)
    print(to_markdown(table, args.decimals))
    for line in table.warnings():
        print(f"warning: {line}", file=sys.stderr)
    for s in skipped:
        print(f"skipped {s.path}: {s.reason}")
    print(
        f"{len(runs)} runs, {len(table.rows)} rows, {len(skipped)} skipped; wrote "
        + ", ".join(str(p) for p in paths.values())
    )
    return table


if __name__ == "__main__":
    try:
        main()
    except (FileNotFoundError, KeyError, ValueError) as error:
        sys.exit(f"error: {error.args[0] if error.args else error}")
