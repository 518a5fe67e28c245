"""A run killed mid-training and resumed with ckpt_path=last ends where an uninterrupted run
ends: same weights, optimiser and scheduler states, loop counters and logged metrics.

Exact for checkpoints written at epoch ends (what ``last.ckpt`` is): the resumed run replays
the interrupted epoch from its start with the same shuffle and augmentation, because the
checkpoint holds torch's generator state.
"""

import csv
from pathlib import Path

import lightning as L
import pytest
import torch
from config_helpers import compose_train
from omegaconf import open_dict

from endosfm3d.train import resolve_ckpt_path, train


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
