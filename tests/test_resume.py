"""A run killed mid-training and resumed with ckpt_path=last ends where an uninterrupted run
ends: same weights, optimiser and scheduler states, loop counters and logged metrics.

Exact for checkpoints written at epoch ends (what ``last.ckpt`` is): the resumed run replays
the interrupted epoch from its start with the same shuffle and augmentation, because the
checkpoint holds torch's generator state.
"""

import csv
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
import pytest
import torch
from config_helpers import TINY_OVERRIDES, compose_train
from omegaconf import open_dict

from endosfm3d.train import SIGTERM_EXIT_STATUS, resolve_ckpt_path, train

TESTS = Path(__file__).resolve().parent


class KillAtStep(L.Callback):
    """Raise once the trainer has made ``step`` optimiser steps, as a killed job would stop."""

    def __init__(self, step: int):
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step >= self.step:
            raise RuntimeError(f"killed at step {trainer.global_step}")


def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


def _train_rows(csv_dir: Path) -> dict[int, dict[str, str]]:
    """step -> logged training metrics, over every CSV version of the run."""
    rows = {}
    for path in sorted(csv_dir.glob("version_*/metrics.csv")):
        with open(path) as f:
            for row in csv.DictReader(f):
                if row.get("train/loss"):
                    rows[int(row["step"])] = {
                        k: v for k, v in row.items() if k.startswith("train/")
                    }
    return rows


def _resume_matches_uninterrupted(tmp_path, overrides, optimizers_per_step):
    torch.set_num_threads(1)
    base = [
        "trainer.max_epochs=2",
        "trainer.limit_train_batches=2",
        "trainer.limit_val_batches=1",
        "trainer.log_every_n_steps=1",
        "validate_before_training=false",
        "model.scheduler.step_size=1",
        *overrides,
    ]
    uninterrupted = train(compose_train(base, tmp_path / "a"))

    killed = compose_train(base, tmp_path / "b")
    with open_dict(killed):
        # one batch into the second epoch: last.ckpt is the end of the first
        killed.callbacks.kill = {
            "_target_": f"{__name__}.KillAtStep",
            "step": 3 * optimizers_per_step,
        }
    with pytest.raises(RuntimeError, match="killed"):
        train(killed)
    resumed = train(compose_train([*base, "ckpt_path=last"], tmp_path / "b"))

    a = torch.load(tmp_path / "a/checkpoints/last.ckpt", weights_only=False)
    b = torch.load(tmp_path / "b/checkpoints/last.ckpt", weights_only=False)
    assert (
        a["epoch"] == b["epoch"] == 1
        and a["global_step"] == b["global_step"] == 4 * optimizers_per_step
    )
    assert len(b["optimizer_states"]) == len(b["lr_schedulers"]) == optimizers_per_step
    for key in ("state_dict", "optimizer_states", "lr_schedulers", "loops"):
        assert _equal(a[key], b[key]), key
    assert resumed["val_after"] == uninterrupted["val_after"]
    logged_a, logged_b = _train_rows(tmp_path / "a/csv"), _train_rows(tmp_path / "b/csv")
    assert sorted(logged_a) == [0, 1, 2, 3] and logged_a == logged_b


def test_killed_run_resumes_exactly(tmp_path):
    _resume_matches_uninterrupted(tmp_path, ["model/depth=da2_tiny"], optimizers_per_step=1)


@pytest.mark.slow
def test_killed_run_with_alternating_optimisers_resumes_exactly(tmp_path):
    _resume_matches_uninterrupted(
        tmp_path, ["model/depth=da2_tiny", "model/flow=af"], optimizers_per_step=2
    )


def test_resume_without_a_checkpoint_says_how_to_resume(tmp_path):
    with pytest.raises(FileNotFoundError, match="hydra.run.dir=<the interrupted run's folder>"):
        resolve_ckpt_path("last", tmp_path)


def _env() -> dict[str, str]:
    """The environment of a training subprocess: the tests folder importable (the callback)."""
    path = os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p)
    return dict(os.environ, PYTHONPATH=path, OMP_NUM_THREADS="1")


def _train_until_sigterm(tmp_path: Path, step: int) -> tuple[int, str, Path]:
    """Start a tiny 2-epoch training (2 steps per epoch), SIGTERM it after ``step`` steps."""
    run, ready = tmp_path / "run", tmp_path / "ready"
    command = [
        sys.executable,
        "-m",
        "endosfm3d.train",
        *TINY_OVERRIDES,
        "~callbacks.images",
        "trainer.max_epochs=2",
        "trainer.limit_train_batches=2",
        "trainer.limit_val_batches=1",
        "validate_before_training=false",
        "+callbacks.sigterm._target_=sigterm_helpers.WaitForSigterm",
        f"+callbacks.sigterm.ready={ready}",
        f"+callbacks.sigterm.step={step}",
        f"hydra.run.dir={run}",
        f"data.cache_dir={tmp_path / 'cache'}",
    ]
    process = subprocess.Popen(
        command,
        cwd=tmp_path,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 300
        while not ready.exists():
            assert process.poll() is None, process.communicate()[0][-3000:]
            assert time.monotonic() < deadline, "training never reached the step"
            time.sleep(0.1)
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=120)
    finally:
        process.kill()
    return process.returncode, output, run


def _sigterm_in_the_second_epoch(tmp_path: Path) -> tuple[Path, list[str]]:
    # step 3 is in the second epoch: last.ckpt holds the first
    status, output, run = _train_until_sigterm(tmp_path, step=3)
    assert status == SIGTERM_EXIT_STATUS == 143, output[-3000:]
    assert not (run / "metrics.json").exists()
    assert "training interrupted by SIGTERM at epoch 1, step 3" in output
    resume = output.split("with:\n", 1)[1].splitlines()[0].strip()
    assert f"\"hydra.run.dir='{run}'\" ckpt_path=last" in resume
    args = shlex.split(resume)
    assert args[:3] == ["python", "-m", "endosfm3d.train"]
    assert "+callbacks.sigterm.step=3" in args and not any(
        a.startswith("hydra.run") for a in args[3:-2]
    )
    return run, args


def test_sigterm_mid_training_exits_143_and_says_how_to_resume(tmp_path):
    _sigterm_in_the_second_epoch(tmp_path)


@pytest.mark.slow
def test_the_command_printed_at_sigterm_resumes_the_run(tmp_path):
    run, args = _sigterm_in_the_second_epoch(tmp_path)
    done = subprocess.run(
        [sys.executable, *args[1:]],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert (run / "metrics.json").is_file()
    last = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert last["epoch"] == 1 and last["global_step"] == 4


def test_sigterm_in_the_first_epoch_exits_143_saying_there_is_nothing_to_resume(tmp_path):
    status, output, run = _train_until_sigterm(tmp_path, step=1)
    assert status == 143, output[-3000:]
    assert "before the first epoch-end checkpoint" in output and "start the run again" in output
    assert not (run / "metrics.json").exists() and not (run / "checkpoints").exists()


def test_the_sigterm_message_resumes_from_a_renamed_last_checkpoint(tmp_path):
    """With callbacks.last_checkpoint.filename renamed (one file per epoch, no last.ckpt) the
    message names the newest checkpoint and resumes from its path, not 'nothing saved'."""
    from types import SimpleNamespace

    from endosfm3d.train import _resume_message

    trainer = SimpleNamespace(current_epoch=2, global_step=500)
    (tmp_path / "checkpoints").mkdir()
    for age, name in enumerate(("eepoch=1.ckpt", "eepoch=0.ckpt")):
        path = tmp_path / "checkpoints" / name
        path.write_bytes(b"")
        os.utime(path, (1e9 - age, 1e9 - age))
    message = _resume_message(trainer, tmp_path, ["seed=0", "hydra.run.dir=x"])
    newest = tmp_path / "checkpoints" / "eepoch=1.ckpt"
    assert f"checkpoint {newest} with:" in message
    args = shlex.split(message.split("with:\n", 1)[1])
    assert args[-1] == f'ckpt_path="{newest}"' and "seed=0" in args
    # Hydra parses it back to the path (an unquoted "=" in the name would not parse)
    from hydra.core.override_parser.overrides_parser import OverridesParser

    (override,) = OverridesParser.create().parse_overrides([args[-1]])
    assert override.value() == str(newest)
    assert not any(a.startswith("hydra.run.dir=x") for a in args)
    (tmp_path / "checkpoints" / "last.ckpt").write_bytes(b"")
    assert _resume_message(trainer, tmp_path, []).endswith("ckpt_path=last")
