"""The benchmark's identifiability table (experiments/synthetic_bench.py): one column per row
label beside the exact-geometry figures, and no empty column when no row learned a camera."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from synthetic_bench import write_identifiability  # noqa: E402

REPORT = {"residual_px": 0.02, "focal_tolerance": 12.0, "rotation_deg": 4.0}


def _table(tmp_path: Path, summary: dict) -> list[list[str]]:
    # the cached exact-geometry reports stand in for rendering the test split
    (tmp_path / "identifiability.json").write_text(
        json.dumps({"colon": [REPORT, {**REPORT, "focal_tolerance": 8.0}]})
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
