"""The synthetic self-calibration benchmark: pure functions, and the whole pipeline at a tiny
budget (the full run is ``make bench-synthetic``)."""

from __future__ import annotations

import json
import math

import pytest
import torch
from hydra.utils import instantiate

from endosfm3d.geometry import make_intrinsics
from endosfm3d.synthetic_bench import (
    COLUMNS,
    ROWS,
    ZOOM_COLUMNS,
    focal_tracking,
    run_benchmark,
)
from endosfm3d.train import compose_config


def _cameras(fx, fy):
    fx, fy = torch.tensor(fx, dtype=torch.float64), torch.tensor(fy, dtype=torch.float64)
    return make_intrinsics(fx, fy, torch.full_like(fx, 40.0), torch.full_like(fx, 32.0))


def test_focal_tracking_matches_hand_computation():
    K_true = _cameras([60.0, 70.0, 80.0], [50.0, 60.0, 70.0])
    K_pred = _cameras([66.0, 70.0, 76.0], [50.0, 60.0, 70.0])
    # pred - mean = (-4.67, -0.67, 5.33), true - mean = (-10, 0, 10)
    dp, dt = (-14 / 3, -2 / 3, 16 / 3), (-10.0, 0.0, 10.0)
    r = sum(a * b for a, b in zip(dp, dt)) / math.sqrt(
        sum(a * a for a in dp) * sum(b * b for b in dt)
    )
    result = focal_tracking(K_pred, K_true)
    assert result["fx_corr"] == pytest.approx(r)
    assert result["fx_err"] == pytest.approx((10.0 + 0.0 + 5.0) / 3)
    assert result["fy_corr"] == pytest.approx(1.0)
    assert result["fy_err"] == pytest.approx(0.0)


def test_focal_tracking_is_scale_blind_in_correlation_not_in_error():
    K_true = _cameras([60.0, 70.0, 80.0], [50.0, 60.0, 70.0])
    K_pred = _cameras([66.0, 77.0, 88.0], [50.0, 60.0, 70.0])
    result = focal_tracking(K_pred, K_true)
    assert result["fx_corr"] == pytest.approx(1.0)
    assert result["fx_err"] == pytest.approx(10.0)


def test_focal_tracking_constant_prediction_has_no_correlation():
    K_true = _cameras([60.0, 70.0], [50.0, 60.0])
    result = focal_tracking(_cameras([65.0, 65.0], [55.0, 55.0]), K_true)
    assert math.isnan(result["fx_corr"]) and math.isnan(result["fy_corr"])
    with pytest.raises(ValueError, match="N >= 2"):
        focal_tracking(K_true[:1], K_true[:1])


def test_benchmark_data_mixes_scenes_and_intrinsics_modes():
    cfg = compose_config("train", ["+experiment=synthetic_bench_predK_mha"])
    datamodule = instantiate(cfg.data)
    configs = datamodule.sequence_configs("test")
    assert [(c.scene, c.intrinsics) for c in configs] == [
        ("colon", "fixed"),
        ("abdomen", "fixed"),
        ("colon", "zoom"),
        ("abdomen", "zoom"),
    ]
    train_seeds = {c.seed for c in datamodule.sequence_configs("train")}
    assert train_seeds.isdisjoint(c.seed for c in configs)
    assert not cfg.data.specular and not cfg.data.vignetting


# tiny everything: 64x80, six frames, one epoch of two training steps, one validation batch
TINY = [
    "data.frames_per_sequence=6",
    "data.num_train_sequences=2",
    "data.num_val_sequences=1",
    "data.num_test_sequences=4",
    "data.batch_size=2",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "trainer.log_every_n_steps=1",
    "trainer.enable_progress_bar=false",
    "validate_before_training=false",
]


@pytest.fixture(scope="module")
def tiny_benchmark(tmp_path_factory):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("bench")
    cache = out / "cache"
    try:
        table = run_benchmark(out, seeds=(0,), overrides=[*TINY, f"data.cache_dir={cache}"])
    finally:
        torch.set_num_threads(threads)
    return out, table


def test_tiny_benchmark_table_has_every_row_and_finite_numbers(tiny_benchmark):
    out, table = tiny_benchmark
    assert table.columns == list(COLUMNS)
    labels = {row.label: row for row in table.rows}
    assert set(labels) == {(r.intrinsics, r.pose) for r in ROWS.values()}
    for (intrinsics, _), row in labels.items():
        assert len(row.runs) == 1
        for column in table.columns:
            value = row.mean(column)
            if intrinsics == "fixed" and column.split("/")[-1].startswith(("fx", "fy", "cx", "cy")):
                # a fixed-K model predicts no intrinsics
                assert math.isnan(value), column
            else:
                assert math.isfinite(value), (row.label, column)
    markdown = (out / "table.md").read_text()
    assert markdown.count("\n") == 2 + len(ROWS)
    assert (out / "focal.png").stat().st_size > 0
    saved = json.loads((out / "table.json").read_text())
    assert saved["columns"] == list(COLUMNS) and len(saved["rows"]) == len(ROWS)


def test_tiny_benchmark_scores_both_zoom_sequences_per_frame(tiny_benchmark):
    out, _ = tiny_benchmark
    result = json.loads((out / "predK_mha" / "seed=0" / "bench.json").read_text())
    assert len(result["zoom"]) == 2
    for series in result["zoom"].values():
        # five consecutive pairs of six frames, the truth zooming
        assert len(series["fx_pred"]) == len(series["fx_true"]) == 5
        assert len(set(series["fx_true"])) > 1
    assert all(c in result["metrics"] for c in ZOOM_COLUMNS)
    # the focal logged at both training steps, next to the truth
    assert result["trace"]["step"] == [0.0, 1.0]
    assert all(math.isfinite(v) for v in result["trace"]["fx"] + result["trace"]["fx_gt"])


def test_rerun_skips_finished_runs(tiny_benchmark, capsys):
    out, _ = tiny_benchmark
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/seed=0/bench.json")}
    run_benchmark(out, rows=["predK_resnet"], seeds=(0,), overrides=TINY)
    assert "skipped" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_parallel_jobs_give_the_serial_results(tiny_benchmark, tmp_path):
    out, _ = tiny_benchmark
    rows = ["fixedK_resnet", "predK_resnet"]
    # two worker processes of one thread each: the serial fixture also ran on one thread
    run_benchmark(
        tmp_path,
        rows=rows,
        seeds=(0,),
        overrides=[*TINY, f"data.cache_dir={out / 'cache'}"],
        jobs=2,
        threads=2,
    )
    for row in rows:
        serial = json.loads((out / row / "seed=0" / "bench.json").read_text())["metrics"]
        parallel = json.loads((tmp_path / row / "seed=0" / "bench.json").read_text())["metrics"]
        assert serial.keys() == parallel.keys()
        for key, value in serial.items():
            assert parallel[key] == pytest.approx(value, rel=1e-5, nan_ok=True), key
