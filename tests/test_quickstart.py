"""The README's quick-start block is what its first command prints.

The README shows the table that ``python -m endosfm3d.train +experiment=quickstart`` prints
(validation before and after training) and says how many steps at what size it trains. The
fast tests check the README against the composed quickstart config and the untrained
model's validation (the "before" column); the slow one runs the README's command and
compares the whole table (``make test-full``, or ``python -m pytest -m slow
tests/test_quickstart.py``; a few CPU minutes).

The numbers are compared to :data:`TOLERANCE`, not digit for digit: one machine prints the
same table on every run, but another thread count or CPU kernel moves the training's floats
and so the last digits of the result. When a change of the code or the config moves them by
more, the failure shows the new block to paste into the README.
"""

from __future__ import annotations

import math
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from config_helpers import CONF_DIR
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import open_dict

from endosfm3d.train import train

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
# the paragraph that introduces the printed table
TABLE_INTRO = "What the first command printed"
TABLE_TITLE = "validation (median-scaled depth)"
# relative difference between a README number and a printed one that still counts as equal
TOLERANCE = {"before": 1e-3, "after": 0.03}


def readme_command() -> list[str]:
    """The training command of the README's first line (after its last ``&&``)."""
    text = README.read_text()
    first_line = text.split("```bash\n", 1)[1].splitlines()[0]
    command = shlex.split(first_line.rsplit("&&", 1)[1])
    assert command[:3] == ["python", "-m", "endosfm3d.train"], first_line
    return command


def readme_block() -> tuple[str, list[str]]:
    """The paragraph introducing the README's quick-start table, and the table's lines."""
    text = README.read_text()
    assert TABLE_INTRO in text, f"README has no paragraph starting {TABLE_INTRO!r}"
    after = text[text.index(TABLE_INTRO) :]
    intro, block = after.split("```\n", 1)
    return intro, block.split("```", 1)[0].splitlines()


def parse_table(lines: list[str]) -> dict[str, tuple[float, float]]:
    """``metric -> (before, after)`` of the table train.py prints (title, header, rows)."""
    assert lines[0] == TABLE_TITLE and lines[1].split() == ["metric", "before", "after"], lines
    rows = {}
    for line in lines[2:]:
        if line.startswith("run folder:"):
            break
        name, before, after = line.split()
        rows[name] = (float(before), float(after))
    return rows


def printed_table(stdout: str) -> list[str]:
    """The table lines of a training run's standard output."""
    lines = stdout.splitlines()
    start = lines.index(TABLE_TITLE)
    end = next(i for i in range(start, len(lines)) if lines[i].startswith("run folder:"))
    return lines[start:end]


def mismatches(readme: dict, printed: dict, columns: tuple[str, ...]) -> list[str]:
    """The README numbers further than :data:`TOLERANCE` from the printed ones."""
    if readme.keys() != printed.keys():
        return [f"metrics {sorted(readme)} in the README, {sorted(printed)} printed"]
    wrong = []
    for name in readme:
        for column, shown, actual in zip(("before", "after"), readme[name], printed[name]):
            if column in columns and not math.isclose(
                shown, actual, rel_tol=TOLERANCE[column], abs_tol=1e-4
            ):
                wrong.append(f"{name} {column}: README {shown}, printed {actual}")
    return wrong


def quickstart_config(tmp_path: Path, overrides: list[str] = ()):
    """The config of the README's command with ``overrides``, writing under ``tmp_path``."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[*readme_command()[3:], *overrides])
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path)
        cfg.data.cache_dir = str(tmp_path / "cache")
    return cfg


def test_readme_says_how_many_steps_the_quickstart_trains_at_what_size(tmp_path):
    intro, _ = readme_block()
    match = re.search(r"(\d+) steps at (\d+)x(\d+)", " ".join(intro.split()))
    assert match, f"the README's {TABLE_INTRO!r} paragraph names no 'N steps at HxW'"
    cfg = quickstart_config(tmp_path)
    samples = cfg.data.num_train_sequences * (cfg.data.frames_per_sequence - 2)
    # the training loader drops the last incomplete batch
    steps = cfg.trainer.max_epochs * (samples // cfg.data.batch_size)
    assert [int(g) for g in match.groups()] == [steps, cfg.data.height, cfg.data.width]


def test_readme_before_column_is_what_the_untrained_quickstart_model_scores(tmp_path):
    readme = parse_table(readme_block()[1])
    cfg = quickstart_config(tmp_path, ["trainer.max_steps=0", "validate_before_training=false"])
    untrained = train(cfg)["val_after"]
    printed = {name: (untrained.get(name, math.nan), math.nan) for name in readme}
    wrong = mismatches(readme, printed, ("before",))
    assert not wrong, wrong


@pytest.mark.slow
def test_the_readme_command_prints_the_readme_table(tmp_path):
    command = [sys.executable, *readme_command()[1:], f"hydra.run.dir={tmp_path / 'run'}"]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-4000:]
    printed = printed_table(result.stdout)
    _, lines = readme_block()
    wrong = mismatches(parse_table(lines), parse_table(printed), ("before", "after"))
    new_block = "\n".join(printed)
    assert not wrong, "\n".join([*wrong, "the README block is now:", new_block])
