"""Progress in a terminal and in a log file: the loop helper, the training callback, and a
real training run with stdout redirected to a file."""

import io
import os
import re
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch
from config_helpers import TINY_OVERRIDES
from lightning.pytorch.callbacks import RichProgressBar
from omegaconf import open_dict
from tqdm import tqdm

from endosfm3d import progress
from endosfm3d.callbacks.progress import LogLineProgressBar, progress_bar
from endosfm3d.train import compose_config, train

REPO = Path(__file__).resolve().parents[1]
# the tiny training of the other tests, with this file's progress callback kept
OVERRIDES = [o for o in TINY_OVERRIDES if o != "~callbacks.progress_bar"] + [
    "~callbacks.model_checkpoint",
    "~callbacks.last_checkpoint",
    "~callbacks.images",
    "+trainer.enable_checkpointing=false",
    "validate_before_training=false",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=4",
    "trainer.limit_val_batches=1",
]
TRAIN_LINE = re.compile(
    r"^train: epoch 1/1, batch (\d)/4, step \d+, loss \d+\.\d{4}, [\d.]+ it/s, "
    r"elapsed \d+:\d\d:\d\d, ETA \d+:\d\d:\d\d$"
)


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_format_duration():
    assert progress.format_duration(3725.4) == "1:02:05"
    assert progress.format_duration(59.6) == "0:01:00"
    assert progress.format_duration(float("inf")) == "?"


def test_line_progress_prints_every_n_steps_and_the_last_count():
    out = io.StringIO()
    for _ in progress.LineProgress(range(10), desc="fusion", unit="frame", every=4, stream=out):
        pass
    lines = out.getvalue().splitlines()
    assert [line.split(",")[0] for line in lines] == [
        "fusion: 4/10 frame (40%)",
        "fusion: 8/10 frame (80%)",
        "fusion: 10/10 frame (100%)",
    ]
    assert all(re.search(r"[\d.]+ frame/s, elapsed 0:00:\d\d, ETA 0:00:\d\d$", x) for x in lines)


def test_line_progress_update_and_close_print_once_per_interval():
    out = io.StringIO()
    bar = progress.LineProgress(total=20, desc="depth + motion", unit="frame", stream=out)
    assert bar.every == 1  # 20 steps: one line each, at most LINES_PER_LOOP lines
    bar = progress.LineProgress(total=100, stream=out, every=30)
    for _ in range(4):
        bar.update(8)
    bar.close()
    bar.close()
    # 32 passes 30; 8 * 4 = 32 is then the last count, already printed
    assert [line.split(" ")[0] for line in out.getvalue().splitlines()] == ["32/100"]


def test_progress_bar_is_tqdm_on_a_terminal_and_lines_otherwise(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdout", Terminal())
    bar = progress.progress_bar(range(3), desc="x", disable=True)
    assert isinstance(bar, tqdm)
    monkeypatch.undo()
    assert isinstance(progress.progress_bar(range(3)), progress.LineProgress)
    list(progress.progress_bar(range(3), desc="refine", disable=True))
    list(progress.progress_bar(range(3), desc="refine"))
    assert capsys.readouterr().out.splitlines()[-1].startswith("refine: 3/3 it (100%)")


def test_the_training_callback_is_rich_on_a_terminal_lines_otherwise_none_when_disabled(
    monkeypatch,
):
    assert isinstance(progress_bar(every_n_steps=7), LogLineProgressBar)
    assert progress_bar(every_n_steps=7).every_n_steps == 7
    disabled = progress_bar(enabled=False)
    assert type(disabled) is L.Callback
    monkeypatch.setattr(sys, "stdout", Terminal())
    assert isinstance(progress_bar(), RichProgressBar)
    with pytest.raises(ValueError, match="every_n_steps"):
        LogLineProgressBar(0)


def _tiny_config(tmp_path, overrides):
    cfg = compose_config("train", OVERRIDES + overrides)
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path)
        cfg.paths.log_dir = str(tmp_path)
        cfg.data.cache_dir = str(tmp_path / "cache")
    return cfg


def test_enable_progress_bar_false_trains_without_progress_output(tmp_path, capsys):
    """Lightning raises when the trainer's bar is off but a bar callback is given; the config
    then builds a callback without hooks."""
    torch.set_num_threads(1)
    cfg = _tiny_config(tmp_path, ["trainer.enable_progress_bar=false"])
    train(cfg)
    out = capsys.readouterr().out
    assert "val/abs_rel" in out, "the run finished and printed its summary"
    assert not re.search(r"^(train|val): ", out, re.MULTILINE)


# the callback choice and its lines are covered by the unit tests above
# (test_the_training_callback_is_rich_on_a_terminal_lines_otherwise_none_when_disabled,
# test_line_progress_prints_every_n_steps_and_the_last_count)
@pytest.mark.slow
def test_training_with_stdout_in_a_file_leaves_progress_lines_in_it(tmp_path):
    log = tmp_path / "log.txt"
    command = [
        sys.executable,
        "-m",
        "endosfm3d.train",
        *OVERRIDES,
        "callbacks.progress_bar.every_n_steps=2",
        f"hydra.run.dir={tmp_path / 'run'}",
        f"data.cache_dir={tmp_path / 'cache'}",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(log, "w") as stdout:
        subprocess.run(
            command, stdout=stdout, stderr=subprocess.PIPE, cwd=REPO, env=env, check=True
        )
    text = log.read_text()
    lines = text.splitlines()
    batches = [int(m.group(1)) for m in map(TRAIN_LINE.match, lines) if m]
    assert batches == [2, 4], text
    assert any(re.match(r"^val: epoch 1/1, step \d+, val/loss \d", line) for line in lines)
    # a live bar would have written carriage returns or terminal escapes
    assert "\r" not in text and "\x1b[" not in text
