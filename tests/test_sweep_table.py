"""Hydra sweeps (folder naming, the ablation multirun, the SLURM launcher config), the
experiment scripts, and the tables of endosfm3d.table."""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import pytest
from config_helpers import CONF_DIR, TINY_OVERRIDES
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import MissingConfigException

from endosfm3d import table

REPO = Path(CONF_DIR).parent
EXPERIMENT_SCRIPTS = sorted((REPO / "experiments").glob("*.sh"))
# no checkpoints, no progress bar: the sweep only needs metrics.json
SWEEP_TINY = [o for o in TINY_OVERRIDES if not o.startswith("~callbacks")] + ["callbacks=metrics"]


def _compose(overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("train", overrides=overrides, return_hydra_config=True)


def _write(path: Path, results: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results))
    return path


def _train_results(overrides, **val):
    return {
        "val_after": {f"val/{k}": v for k, v in val.items()},
        "config": {"overrides": overrides},
    }


# ---------------------------------------------------------------------------------- sweeps
def test_sweep_subdir_names_the_row_by_its_overrides_and_groups_seeds_below_it():
    cfg = _compose(["+experiment=monodepth2", "data.root=/data/SCARED", "seed=2", "ckpt_path=last"])
    assert cfg.hydra.sweep.subdir == "./+experiment=monodepth2/seed=2"
    # no row override: the run stays inside the sweep folder (Hydra joins and normalises)
    assert (
        os.path.abspath(os.path.join("/sweep", _compose(["seed=1"]).hydra.sweep.subdir))
        == "/sweep/seed=1"
    )


def test_ablation_sweep_config_spans_the_factorial():
    cfg = _compose(["+sweep=ablation"])
    params = cfg.hydra.sweeper.params
    assert {k: v.split(",") for k, v in params.items()} == {
        "model/adapter": ["lora", "dora"],
        "model/pose": ["resnet", "mha_resnet"],
        "model/intrinsics": ["fixed", "predicted"],
        "seed": ["0", "1", "2"],
    }
    assert cfg.model.flow is not None and "depth_anything" in cfg.model.depth._target_


def test_slurm_launcher_composes_only_where_the_submitit_plugin_is_installed():
    try:
        import hydra_plugins.hydra_submitit_launcher  # noqa: F401
    except ImportError:
        with pytest.raises(MissingConfigException, match="submitit_slurm"):
            _compose(["hydra/launcher=slurm"])
        return
    launcher = _compose(["hydra/launcher=slurm"]).hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher") and launcher.gpus_per_node == 1


@pytest.fixture(scope="module")
def synthetic_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("synthetic_cache")


# the cells' folder names, the factorial and the table of such folders are covered by
# test_sweep_subdir_names_the_row_by_its_overrides_and_groups_seeds_below_it,
# test_ablation_sweep_config_spans_the_factorial and the table tests below
@pytest.mark.slow
def test_ablation_multirun_writes_every_cell_and_the_table_holds_their_metrics(
    tmp_path, synthetic_cache
):
    sweep_dir = tmp_path / "sweep"
    command = [
        sys.executable,
        "-m",
        "endosfm3d.train",
        "-m",
        "+sweep=ablation",
        *SWEEP_TINY,
        "model/depth=da2_tiny",
        "model/flow=none",
        "hydra.sweeper.params.seed=0",
        "trainer.max_steps=1",
        "trainer.limit_val_batches=1",
        "validate_before_training=false",
        f"hydra.sweep.dir={sweep_dir}",
        f"paths.log_dir={tmp_path}",
        f"data.cache_dir={synthetic_cache}",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    done = subprocess.run(
        command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]

    cells = {
        f"{a}_{p}_{k}K/seed=0"
        for a in ("lora", "dora")
        for p in ("resnet", "mha_resnet")
        for k in ("fixed", "predicted")
    }
    written = {str(p.parent.relative_to(sweep_dir)) for p in sweep_dir.glob("**/metrics.json")}
    assert written == cells

    result = table.main([str(sweep_dir)])
    assert result.label_keys == ["model/adapter", "model/intrinsics", "model/pose"]
    assert len(result.rows) == 8 and all(len(row.runs) == 1 for row in result.rows)
    for row in result.rows:
        adapter, intrinsics, pose = row.label
        run = json.loads(
            (sweep_dir / f"{adapter}_{pose}_{intrinsics}K/seed=0/metrics.json").read_text()
        )
        for column in ("abs_rel", "rmse", "a1", "snippet_ate", "rotation_error"):
            assert row.mean(column) == run["val_after"][f"val/{column}"]
        assert (intrinsics == "predicted") == ("fx_err" in row.runs[0].metrics)
    markdown = (sweep_dir / "table.md").read_text().splitlines()
    assert len(markdown) == 2 + 8 and markdown[0].startswith(
        "| adapter | intrinsics | pose | seeds | AbsRel ↓"
    )
    assert json.loads((sweep_dir / "table.json").read_text())["rows"][0]["mean"][
        "abs_rel"
    ] == result.rows[0].mean("abs_rel")
    assert matplotlib.image.imread(sweep_dir / "table.png").ndim == 3


# ---------------------------------------------------------------------------------- scripts
@pytest.mark.parametrize("script", EXPERIMENT_SCRIPTS, ids=lambda p: p.name)
def test_experiment_scripts_parse_and_name_existing_experiments_row_by_row(script):
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    lines = script.read_text().splitlines()
    for i, line in enumerate(lines):
        for name in re.findall(r"\+experiment=([\w]+)", line):
            assert (Path(CONF_DIR) / "experiment" / f"{name}.yaml").is_file(), (
                f"{script.name}:{i + 1}: {name}"
            )
        if re.match(r"\s*(\[.*\] \|\| )?train ", line):
            assert lines[i - 1].lstrip().startswith("# row"), (
                f"{script.name}:{i + 1} has no row comment"
            )


def test_missing_dataset_root_stops_a_script_with_a_message(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "SCARED_ROOT"}
    done = subprocess.run(
        ["bash", str(REPO / "experiments" / "table_depth_scared.sh")],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "set SCARED_ROOT" in done.stderr


# ----------------------------------------------------------------------------------- tables
def test_rows_group_seeds_into_mean_and_sample_std_with_the_best_bold(tmp_path):
    for seed, (good, bad) in enumerate([(0.10, 0.20), (0.12, 0.22), (0.11, 0.24)]):
        _write(
            tmp_path / f"dora/seed={seed}/metrics.json",
            _train_results(
                ["model/adapter=dora", f"seed={seed}", "data.height=64"], abs_rel=good, a1=0.8
            ),
        )
        _write(
            tmp_path / f"lora/seed={seed}/metrics.json",
            _train_results(
                ["model/adapter=lora", f"seed={seed}", "data.height=64"], abs_rel=bad, a1=0.9
            ),
        )
    result = table.build_table(table.load_runs(tmp_path)[0], "abs_rel,a1")
    # data.height is shared, the seed is not a row: one label column
    assert result.label_keys == ["model/adapter"]
    dora, lora = result.rows
    assert dora.label == ("dora",) and [r.seed for r in dora.runs] == [0, 1, 2]
    assert dora.mean("abs_rel") == pytest.approx(0.11) and dora.std("abs_rel") == pytest.approx(
        0.01
    )
    assert lora.std("abs_rel") == pytest.approx(0.02)
    lines = table.to_markdown(result).splitlines()
    assert lines[0] == "| adapter | seeds | AbsRel ↓ | δ<1.25 ↑ |"
    assert lines[2] == "| dora | 3 | **0.110 ± 0.010** | 0.800 ± 0.000 |"
    assert lines[3] == "| lora | 3 | 0.220 ± 0.020 | **0.900 ± 0.000** |"
    latex = table.to_latex(result)
    assert "\\textbf{0.110 $\\pm$ 0.010}" in latex and "\\textbf{0.900 $\\pm$ 0.000}" in latex


def test_eval_files_are_rows_of_their_training_runs(tmp_path):
    for seed, ate in ((0, 0.08), (1, 0.06)):
        run = tmp_path / f"+experiment=dora_mha_predK/seed={seed}"
        _write(
            run / "metrics.json",
            _train_results(["+experiment=dora_mha_predK", f"seed={seed}"], abs_rel=1.0),
        )
        _write(
            run / "eval_scared/metrics.json",
            {
                "ckpt_path": str(run / "checkpoints/best-000.ckpt"),
                "depth": {"abs_rel": 0.05 + seed / 100, "a1": 0.97},
                "pose": {
                    "sequence1": {"snippet_ate": ate, "snippet_ate_std": 0.01},
                    "sequence2": {"snippet_ate": ate / 2},
                },
                "intrinsics": {
                    "sequence1": {"fx_err": 1.0, "fy_err": 2.0, "cx_err": 3.0, "cy_err": 4.0},
                    "sequence2": {"fx_err": 3.0, "fy_err": 2.0, "cx_err": 1.0, "cy_err": 0.0},
                },
                "details": {"depth": {"num_images": 4}},
            },
        )
    runs, skipped = table.load_runs(tmp_path)
    assert [r.path.parent.name for r in runs] == ["eval_scared", "eval_scared"] and skipped == []
    result = table.build_table(runs)
    assert result.columns == [
        "abs_rel",
        "a1",
        "sequence1/snippet_ate",
        "sequence2/snippet_ate",
        "sequence1/snippet_ate_std",
        "fx_err",
        "fy_err",
        "cx_err",
        "cy_err",
    ]
    (row,) = result.rows
    assert row.label == ("all",) and sorted(r.seed for r in row.runs) == [0, 1]
    assert row.mean("abs_rel") == pytest.approx(0.055) and row.mean(
        "sequence1/snippet_ate"
    ) == pytest.approx(0.07)
    assert row.mean("fx_err") == pytest.approx(2.0) and row.mean("cy_err") == pytest.approx(2.0)
    # the training files are still there for the validation metrics; the eval files are not
    # training runs, so a training table lists them as skipped
    train_runs, skipped = table.load_runs(tmp_path, source="train")
    assert [r.metrics for r in train_runs] == [{"abs_rel": 1.0}, {"abs_rel": 1.0}]
    assert sorted(s.path.parent.name for s in skipped) == ["eval_scared", "eval_scared"]
    assert all("eval metrics.json in a table of training runs" in s.reason for s in skipped)


def test_rows_follow_the_given_order_then_their_labels(tmp_path):
    for name in ("dares", "monodepth2", "endodac", "af_sfmlearner"):
        _write(
            tmp_path / name / "metrics.json", _train_results([f"+experiment={name}"], abs_rel=0.1)
        )
    result = table.build_table(
        table.load_runs(tmp_path)[0], "abs_rel", order=["monodepth2", "dares"]
    )
    assert [row.label[0] for row in result.rows] == [
        "monodepth2",
        "dares",
        "af_sfmlearner",
        "endodac",
    ]


def test_two_runs_of_one_row_and_seed_are_refused_naming_both(tmp_path):
    for copy in ("a", "b"):
        _write(
            tmp_path / copy / "metrics.json",
            _train_results(["seed=0", "model/pose=resnet"], abs_rel=0.1),
        )
    with pytest.raises(ValueError, match=r"a/metrics.json and .*b/metrics.json .* same seed 0"):
        table.build_table(table.load_runs(tmp_path)[0])


def test_unknown_columns_list_what_is_available(tmp_path):
    _write(tmp_path / "r/metrics.json", _train_results([], abs_rel=0.1))
    with pytest.raises(KeyError, match="available: \\['abs_rel'\\]"):
        table.build_table(table.load_runs(tmp_path)[0], "rmse")
    with pytest.raises(FileNotFoundError, match="no \\*\\*/metrics.json"):
        table.load_runs(tmp_path / "empty")


def test_stage_auto_prefers_test_metrics_when_every_run_has_them(tmp_path):
    results = _train_results(["seed=0"], abs_rel=0.3) | {"test": {"test/abs_rel": 0.2}}
    _write(tmp_path / "r/metrics.json", results)
    assert table.load_runs(tmp_path)[0][0].metrics == {"abs_rel": 0.2}
    assert table.load_runs(tmp_path, stage="val_after")[0][0].metrics == {"abs_rel": 0.3}
    with pytest.raises(KeyError, match="no 'val_before' section"):
        table.load_runs(tmp_path, stage="val_before")


def test_a_nan_seed_shows_as_nan_is_never_bold_and_is_warned_about(tmp_path, capsys):
    for seed, value in enumerate([0.10, float("nan")]):
        _write(
            tmp_path / f"dora/seed={seed}/metrics.json",
            _train_results(["model/adapter=dora", f"seed={seed}"], abs_rel=value),
        )
    for seed in range(2):
        _write(
            tmp_path / f"lora/seed={seed}/metrics.json",
            _train_results(["model/adapter=lora", f"seed={seed}"], abs_rel=0.30),
        )
    result = table.main([str(tmp_path), "--columns", "abs_rel"])
    dora, lora = result.rows
    assert math.isnan(dora.mean("abs_rel")) and dora.finite("abs_rel") == 1
    lines = (tmp_path / "table.md").read_text().splitlines()
    # the row still has two seeds, and its cell does not pretend one seed is the mean
    assert lines[2] == "| dora | 2 | NaN (1/2 finite) |"
    assert lines[3] == "| lora | 2 | **0.300 ± 0.000** |"
    assert "NaN (1/2 finite)" in (tmp_path / "table.tex").read_text()
    saved = json.loads((tmp_path / "table.json").read_text())
    assert saved["rows"][0]["mean"]["abs_rel"] is None
    assert saved["rows"][0]["finite_seeds"]["abs_rel"] == 1
    (warning,) = saved["warnings"]
    assert "dora / abs_rel: 1 of 2 seeds finite" in warning and "seed=1" in warning
    assert "warning: dora / abs_rel: 1 of 2 seeds finite" in capsys.readouterr().err


def test_a_seed_lacking_a_metric_is_counted_and_not_compared(tmp_path):
    _write(tmp_path / "a/seed=0/metrics.json", _train_results(["x=a", "seed=0"], abs_rel=0.1))
    _write(tmp_path / "a/seed=1/metrics.json", _train_results(["x=a", "seed=1"], rmse=1.0))
    _write(tmp_path / "b/seed=0/metrics.json", _train_results(["x=b", "seed=0"], abs_rel=0.2))
    result = table.build_table(table.load_runs(tmp_path)[0], "abs_rel")
    lines = table.to_markdown(result).splitlines()
    assert lines[2] == "| a | 2 | 0.100 (1/2 seeds) |" and lines[3] == "| b | 1 | **0.200** |"
    assert any("only 1 of 2 seeds have it" in w for w in result.warnings())


def test_unfinished_empty_and_foreign_metrics_files_are_listed_as_skipped(tmp_path, capsys):
    _write(tmp_path / "ok/seed=0/metrics.json", _train_results(["x=ok", "seed=0"], abs_rel=0.1))
    (tmp_path / "ok/seed=0/.hydra").mkdir()
    # killed before writing metrics.json: only Hydra's folder is there
    (tmp_path / "killed/seed=0/.hydra").mkdir(parents=True)
    (tmp_path / "empty/seed=0").mkdir(parents=True)
    (tmp_path / "empty/seed=0/metrics.json").write_text("")
    _write(tmp_path / "other/seed=0/metrics.json", {"hello": 1})
    # an eval file inside a training sweep whose other runs have no eval file
    _write(
        tmp_path / "ok/seed=0/eval/metrics.json",
        {"ckpt_path": None, "depth": {"abs_rel": 0.2}},
    )
    result = table.main([str(tmp_path), "--source", "train", "--columns", "abs_rel"])
    assert [len(row.runs) for row in result.rows] == [1]
    reasons = {str(s.path.relative_to(tmp_path.resolve())): s.reason for s in result.skipped}
    assert set(reasons) == {
        "killed/seed=0",
        "empty/seed=0/metrics.json",
        "other/seed=0/metrics.json",
        "ok/seed=0/eval/metrics.json",
    }
    assert "no metrics.json" in reasons["killed/seed=0"]
    assert "empty file" in reasons["empty/seed=0/metrics.json"]
    assert "neither a training nor an eval" in reasons["other/seed=0/metrics.json"]
    assert "eval metrics.json in a table of training runs" in reasons["ok/seed=0/eval/metrics.json"]
    saved = json.loads((tmp_path / "table.json").read_text())
    assert len(saved["skipped"]) == 4
    out = capsys.readouterr().out
    assert f"skipped {tmp_path.resolve()}/killed/seed=0: no metrics.json" in out
    assert "1 runs, 1 rows, 4 skipped" in out
