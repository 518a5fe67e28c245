"""The benchmark's tables (experiments/synthetic_bench.py): the identifiability table has one
column per row label beside the exact-geometry figures, and no empty column when no row
learned a camera; a learnable row's zoom columns come from its eval with a zoom profile."""

import json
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


def _eval(directory: Path, intrinsics: dict, zoom_knots: int | None = None) -> None:
    directory.mkdir(parents=True)
    (directory / "metrics.json").write_text(json.dumps({"intrinsics": intrinsics}))
    if zoom_knots is not None:
        (directory / ".hydra").mkdir()
        (directory / ".hydra" / "config.yaml").write_text(
            f"eval:\n  calibration:\n    zoom_knots: {zoom_knots}\n"
        )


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
        _eval(run / "eval", {"test0_colon_fixed": fixed_video, "test3_colon_zoom": flat_zoom})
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
