"""The benchmark's tables (experiments/synthetic_bench.py): the identifiability table has one
column per row label beside the exact-geometry figures, and no empty column when no row
learned a camera; a learnable row's zoom columns come from its eval with a zoom profile; the
trainings and evals the benchmark script runs, with one definition of the rows with a camera."""

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import synthetic_bench  # noqa: E402
from synthetic_bench import (  # noqa: E402
    benchmark_data,
    identifiability_configuration,
    run_summaries,
    write_identifiability,
)

REPORT = {"residual_px": 0.02, "focal_tolerance": 12.0, "rotation_deg": 4.0}


def _table(tmp_path: Path, summary: dict) -> list[list[str]]:
    # the cached exact-geometry reports stand in for rendering the test split
    key = identifiability_configuration("synthetic_bench", benchmark_data("synthetic_bench")[1])
    scenes = {"colon": [REPORT, {**REPORT, "focal_tolerance": 8.0}]}
    (tmp_path / "identifiability.json").write_text(
        json.dumps({"configuration": key, "scenes": scenes})
    )
    write_identifiability(tmp_path, "synthetic_bench", summary)
    lines = (tmp_path / "identifiability.md").read_text().splitlines()
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in lines]


def test_each_row_label_is_a_column_with_its_scene_error(tmp_path):
    summary = {"uncalibrated, 0.533 | colon": {"fx_err": [3.0, 5.0]}}
    header, rule, colon = _table(tmp_path, summary)
    assert header[-1] == "f % (uncalibrated, 0.533)" and len(rule) == len(header)
    assert colon == ["colon", "0.0200", "10.0", "4.00", "4.00 ± 1.41"]


def test_without_learned_rows_the_table_has_only_the_geometry_columns(tmp_path):
    header, rule, colon = _table(tmp_path, {})
    assert len(header) == len(rule) == len(colon) == 4 and all(header)


def _eval(directory: Path, intrinsics: dict, zoom_knots: int | None = None, **setting) -> None:
    """An eval's metrics, and with ``zoom_knots`` (or any other ``eval.calibration`` setting)
    its resolved config."""
    directory.mkdir(parents=True)
    (directory / "metrics.json").write_text(json.dumps({"intrinsics": intrinsics}))
    if zoom_knots is not None:
        setting["zoom_knots"] = zoom_knots
    if setting:
        (directory / ".hydra").mkdir()
        lines = "".join(f"    {key}: {value}\n" for key, value in setting.items())
        (directory / ".hydra" / "config.yaml").write_text(f"eval:\n  calibration:\n{lines}")


def test_a_learnable_row_s_zoom_columns_come_from_its_zoom_profile_eval(tmp_path):
    """Every zoom figure of a label comes from its runs' eval with a zoom profile when all of
    them have one, the fixed-K figures from the plain eval; with the profile for only some
    runs, the plain eval for all (no mean of the two)."""
    fixed_video = {"fx_err": 2.0, "fx_err_init": 35.0}
    flat_zoom = {"fx_corr": float("nan"), "fx_err": 9.0, "focal_tolerance": 50.0}
    for seed, corr in ((0, 0.8), (1, 0.6)):
        run = tmp_path / "uncal" / str(seed)
        run.mkdir(parents=True)
        overrides = ["model/intrinsics=uncalibrated", "model.camera.initial_focal=0.533"]
        (run / "metrics.json").write_text(
            json.dumps({"config": {"overrides": [*overrides, f"seed={seed}"]}})
        )
        # seed 0's eval with a fraction of pixels left out; seed 1's from before the option
        setting = {"unexplained_fraction": 0.3} if seed == 0 else {"zoom_knots": 0}
        plain = {"test0_colon_fixed": fixed_video, "test3_colon_zoom": flat_zoom}
        _eval(run / "eval", plain, **setting)
        profiled = {"fx_corr": corr, "fx_err": 4.0, "focal_tolerance": 20.0}
        fixed_refit = {"fx_err": 7.0}
        _eval(
            run / "eval_zoom",
            {"test0_colon_fixed": fixed_refit, "test3_colon_zoom": profiled},
            zoom_knots=4,
        )
    ((first, second),) = run_summaries(tmp_path).values()
    assert (first["colon/zoom/fx_corr"], second["colon/zoom/fx_corr"]) == (0.8, 0.6)
    assert first["colon/zoom/fx_err"] == 4.0 and first["colon/zoom/focal_tolerance"] == 20.0
    assert first["colon/fixed/fx_err"] == 2.0 and first["zoom_knots"] == 4
    assert (first["unexplained_fraction"], second["unexplained_fraction"]) == (0.3, 0.0)
    runs = run_summaries(tmp_path)
    (label,) = runs
    assert (first["calibration_method"], first["zoom_calibration_method"]) == (
        "photometric",
        "photometric",
    )
    assert synthetic_bench.setting_notes(runs) == [
        "",
        "Test-time calibration of the learnable rows by `eval.calibration.method` photometric "
        "(a comma: the runs differ).",
        "",
        "Zoom columns of the learnable rows: the test-time calibration with a fitted zoom "
        "profile (`eval.calibration.zoom_knots=4`, each run's `eval_zoom`).",
        "",
        "The frame pairs' test-time calibration with "
        "`eval.calibration.unexplained_fraction` 0.0,0.3 (zoom columns 0.0) (a comma: the runs "
        "differ).",
    ]
    # two rows at different fractions: each is named with its own
    other = [
        {**r, "unexplained_fraction": 0.3, "zoom_unexplained_fraction": 0.3} for r in runs[label]
    ]
    notes = synthetic_bench.setting_notes({**runs, "global, 0.533": other})
    assert notes[-1].endswith(
        "global, 0.533: 0.3; uncalibrated, 0.533: 0.0,0.3 (zoom columns 0.0)."
    )
    # the tracks leave no pixel out: their rows are named by their method, with no fraction
    tracked = [
        {**r, "calibration_method": "tracks", "zoom_calibration_method": "tracks"}
        for r in runs[label]
    ]
    notes = synthetic_bench.setting_notes({label: tracked})
    assert "`eval.calibration.method` tracks (a comma" in notes[1]
    assert not any("unexplained_fraction" in note for note in notes)
    mixed = synthetic_bench.setting_notes({**runs, "global, 0.533": tracked})
    assert "global, 0.533: tracks; uncalibrated, 0.533: photometric." in mixed[1]
    assert "`eval.calibration.unexplained_fraction` 0.0,0.3 (zoom columns 0.0)" in mixed[-1]
    # a fixed-K row calibrates nothing at test time: no fraction noted
    fixed_notes = synthetic_bench.setting_notes({"fixed": runs.popitem()[1]})
    assert fixed_notes and not any("unexplained_fraction" in note for note in fixed_notes)
    (tmp_path / "uncal" / "1" / "eval_zoom" / "metrics.json").unlink()
    ((first, second),) = run_summaries(tmp_path).values()
    assert first["colon/zoom/fx_err"] == second["colon/zoom/fx_err"] == 9.0
    assert "zoom_knots" not in first


class _Report:
    def to_dict(self):
        return REPORT


def test_a_cache_of_another_configuration_is_computed_again(tmp_path, monkeypatch):
    """The exact-geometry figures depend on the frame gap and size: a cache of the older
    layout (scenes only) or of another gap is recomputed, a matching one is read."""
    _, cfg = benchmark_data("synthetic_bench")
    trajectory = SimpleNamespace(
        name="test0_colon_fixed",
        dataset=SimpleNamespace(load_depth=None, poses=[None], intrinsics=[None]),
    )
    datamodule = SimpleNamespace(trajectories=lambda: [trajectory])
    computed = []
    monkeypatch.setattr(synthetic_bench, "benchmark_data", lambda experiment: (datamodule, cfg))
    monkeypatch.setattr(
        synthetic_bench, "exact_identifiability", lambda *a: computed.append(a) or _Report()
    )
    cache = tmp_path / "identifiability.json"
    cache.write_text(json.dumps({"colon": [{**REPORT, "focal_tolerance": 99.0}]}))
    write_identifiability(tmp_path, "synthetic_bench", {})
    assert len(computed) == 1 and computed[0][-1] == max(abs(o) for o in cfg.data.frame_ids)
    assert json.loads(cache.read_text())["scenes"] == {"colon": [REPORT]}
    write_identifiability(tmp_path, "synthetic_bench", {})
    assert len(computed) == 1  # the matching cache is read
    stale = json.loads(cache.read_text())
    stale["configuration"]["gap"] += 2
    cache.write_text(json.dumps(stale))
    write_identifiability(tmp_path, "synthetic_bench", {})
    assert len(computed) == 2
    assert "| colon | 0.0200 | 12.0 | 4.00 |" in (tmp_path / "identifiability.md").read_text()


def _trained(run: Path, *overrides: str) -> Path:
    run.mkdir(parents=True)
    (run / "metrics.json").write_text(json.dumps({"config": {"overrides": list(overrides)}}))
    return run


def test_a_row_with_a_camera_is_trained_from_each_initial_focal(capsys):
    synthetic_bench.main(["rows", "--rows", "global,fixed", "--inits", "0.533,1.025"])
    assert capsys.readouterr().out.splitlines() == [
        "model/intrinsics=global model.camera.initial_focal=0.533",
        "model/intrinsics=global model.camera.initial_focal=1.025",
        "model/intrinsics=fixed",
    ]
    for bad in (
        ["--rows", "fixed,zoomed"],
        ["--rows", ""],
        ["--zoom-knots", "1"],
        ["--zoom-knots", "four"],
        ["--jobs", "0"],
        ["--inits", "0.533,1.25x"],
    ):
        try:
            synthetic_bench.main(["rows", *bad])
        except SystemExit as stop:
            assert stop.code == 2
        else:
            raise AssertionError(f"{bad} was accepted")


def test_every_run_is_evaluated_once_and_a_camera_row_again_with_a_zoom_profile(tmp_path):
    uncalibrated = _trained(tmp_path / "0", "model/intrinsics=uncalibrated", "seed=0")
    fixed = _trained(tmp_path / "1", "model/intrinsics=fixed", "seed=0")
    _trained(tmp_path / "colmap" / "initial_focal=0.533")  # not a training run
    _eval(fixed / "eval", {})  # evaluated before
    commands = synthetic_bench.eval_commands(tmp_path, zoom_knots=4)
    assert [directory for _, directory in commands] == [
        uncalibrated / "eval",
        uncalibrated / "eval_zoom",
    ]
    (plain, _), (zoom, _) = commands
    assert plain[-1] == f"hydra.run.dir='{uncalibrated}/eval'"
    assert "eval.calibration.zoom_knots=4" in zoom and zoom[-1].endswith("/eval_zoom'")
    assert f"ckpt_path='{uncalibrated}/checkpoints/last.ckpt'" in plain
    _eval(uncalibrated / "eval_zoom", {}, zoom_knots=4)
    assert synthetic_bench.eval_commands(tmp_path, 4) == commands[:1]
    assert synthetic_bench.eval_commands(tmp_path, zoom_knots=0) == commands[:1]
    # no fraction of pixels named: the eval's own default; one named: every eval gets it
    assert not any("unexplained_fraction" in part for part in plain + zoom)
    (named, _), *_ = synthetic_bench.eval_commands(tmp_path, 4, unexplained=0.0)
    assert named == [*plain[:-1], "eval.calibration.unexplained_fraction=0.0", plain[-1]]
    # no method named: the eval's default (the tracks); one named: every eval gets it
    assert not any("calibration.method" in part for part in plain + zoom)
    (named, _), *_ = synthetic_bench.eval_commands(tmp_path, 4, method="photometric")
    assert named == [*plain[:-1], "eval.calibration.method=photometric", plain[-1]]
    # an eval scored at another fraction than the one asked for is refused, with its name
    _eval(uncalibrated / "eval", {}, unexplained_fraction=0.3)
    try:
        synthetic_bench.eval_commands(tmp_path, 4, unexplained=0.0)
    except SystemExit as refusal:
        assert f"{uncalibrated / 'eval'} (0.3)" in str(refusal)
        assert f"{fixed / 'eval'}" not in str(refusal)  # no camera, no calibration
    else:
        raise AssertionError("an eval at another fraction was accepted")
    # at 0.3 the plain eval is fine, the zoom eval (its config names no fraction: every pixel)
    # is not
    try:
        synthetic_bench.eval_commands(tmp_path, 4, unexplained=0.3)
    except SystemExit as refusal:
        assert f"{uncalibrated / 'eval_zoom'} (0.0)" in str(refusal)
        assert f"{uncalibrated / 'eval'} " not in str(refusal)
    else:
        raise AssertionError("a zoom eval at another fraction was accepted")


def test_side_by_side_evals_all_run_and_the_failed_ones_are_named(tmp_path):
    """One failing eval does not stop the others; each one's output is in its log."""

    def command(code: str) -> list[str]:
        return [sys.executable, "-c", code]

    good, bad = tmp_path / "0" / "eval", tmp_path / "1" / "eval"
    good.parent.mkdir()
    bad.parent.mkdir()
    commands = [
        (command("import sys; print('bad'); sys.exit(3)"), bad),
        (command(f"open({str(good.parent / 'done')!r}, 'w'); print('good')"), good),
    ]
    try:
        synthetic_bench.run_evals(commands, jobs=2)
    except SystemExit as stop:
        assert str(stop) == f"1 of 2 evals failed: {bad} (exit 3)"
    else:
        raise AssertionError("a failed eval was not reported")
    assert (good.parent / "done").is_file()
    assert (bad.parent / "eval.log").read_text() == "bad\n"
    assert (good.parent / "eval.log").read_text() == "good\n"


def test_the_benchmark_script_refuses_a_bad_plan_before_any_training(tmp_path):
    """An unknown row, a one-knot zoom profile, no lanes, an initial focal that is not a
    number or a fraction of pixels outside [0, 1) stop the script at once, with the reason,
    before it renders or trains anything."""
    script = Path(__file__).resolve().parents[1] / "experiments" / "synthetic_bench.sh"
    for bad, reason in (
        ({"ROWS": "fixed,zoomed"}, "unknown row(s) ['zoomed']"),
        ({"ZOOM_KNOTS": "1"}, "at least 2 knots, got '1'"),
        ({"JOBS": "0"}, "JOBS: a whole number of at least 1, got '0'"),
        ({"INITS": "0.5x"}, "INITS: comma-separated initial f / W, got '0.5x'"),
        ({"UNEXPLAINED": "1"}, "UNEXPLAINED: empty (the eval's default) or a fraction"),
        ({"UNEXPLAINED": "all"}, "in [0, 1), got 'all'"),
    ):
        out = tmp_path / "_".join(bad)
        env = {**os.environ, "OUT": str(out), "PYTHON": sys.executable, **bad}
        done = subprocess.run(
            ["bash", str(script)],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
            cwd=script.parents[1],
        )
        assert done.returncode == 2 and reason in done.stderr, (bad, done.stderr)
        assert not out.exists()
