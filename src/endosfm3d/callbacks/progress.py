"""Training progress on a terminal and in a log file.

``conf/callbacks/default.yaml`` builds the progress callback with :func:`progress_bar`:
Lightning's ``RichProgressBar`` when stdout is a terminal, else :class:`LogLineProgressBar`,
which prints a plain line every ``every_n_steps`` training batches (so ``python -m
endosfm3d.train > log.txt`` and SLURM logs show the progress)::

    train: epoch 1/20, batch 50/300, step 100, loss 0.1234, 3.21 it/s, elapsed 0:00:16, ETA 0:30:12
    val: epoch 1/20, step 600, val/loss 0.1187, val/abs_rel 0.2109, 4.1 s

With ``trainer.enable_progress_bar=false`` it builds a callback that does nothing, because
Lightning refuses a progress-bar callback when the trainer's bar is disabled.
"""

from __future__ import annotations

import math
import time

import lightning as L
from lightning.pytorch.callbacks import ProgressBar, RichProgressBar
from lightning.pytorch.trainer.states import TrainerFn

from endosfm3d.progress import format_duration, is_terminal

# validation metrics shown first in the validation line, when logged
VAL_KEYS_FIRST = ("val/loss", "val/abs_rel", "val/a1", "val/snippet_ate")


def progress_bar(enabled: bool = True, every_n_steps: int = 50) -> L.Callback:
    """The progress callback for this process's stdout.

    Args:
        enabled: the trainer's ``enable_progress_bar``; False gives a callback without hooks.
        every_n_steps: training batches between lines when stdout is not a terminal.
    """
    if not enabled:
        return L.Callback()
    if is_terminal():
        return RichProgressBar()
    return LogLineProgressBar(every_n_steps)


def _epochs(trainer) -> int | str:
    return trainer.max_epochs if trainer.max_epochs is not None and trainer.max_epochs > 0 else "?"


class LogLineProgressBar(ProgressBar):
    """Plain progress lines on stdout: training every N batches, and each validation's metrics.

    The rate counts training batches (``global_step`` advances by two per batch with
    AF-SfMLearner's two optimisers) since the previous line of the epoch, data loading
    included; the ETA is the rest of the fit's training batches at that rate (validation and
    checkpointing not included).

    Args:
        every_n_steps: training batches between lines (the last batch of the fit is printed).
    """

    def __init__(self, every_n_steps: int = 50):
        super().__init__()
        if every_n_steps < 1:
            raise ValueError(f"every_n_steps must be >= 1, got {every_n_steps}")
        self.every_n_steps = every_n_steps
        self._enabled = True
        self._batches = 0
        self._start_step = 0
        self._window_start = (0, 0.0)
        self._fit_started = 0.0
        self._val_started = 0.0

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    @property
    def is_enabled(self) -> bool:
        return self._enabled

    def print(self, *args, **kwargs) -> None:
        if self._enabled:
            print(*args, **kwargs, flush=True)

    def on_train_start(self, trainer, pl_module) -> None:
        self._batches = 0
        self._start_step = trainer.global_step
        self._fit_started = time.perf_counter()
        self._window_start = (0, self._fit_started)

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._window_start = (self._batches, time.perf_counter())

    def _remaining_batches(self, trainer, batch_idx: int) -> float:
        per_epoch = trainer.num_training_batches
        remaining = math.inf
        if trainer.max_epochs is not None and trainer.max_epochs >= 0:
            epochs_after = trainer.max_epochs - trainer.current_epoch - 1
            remaining = epochs_after * per_epoch + (per_epoch - batch_idx - 1)
        if trainer.max_steps is not None and trainer.max_steps > 0 and self._batches:
            steps_per_batch = max(trainer.global_step - self._start_step, 1) / self._batches
            remaining = min(remaining, (trainer.max_steps - trainer.global_step) / steps_per_batch)
        return max(remaining, 0)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._batches += 1
        last = trainer.is_last_batch and trainer.current_epoch + 1 == trainer.max_epochs
        if self._batches % self.every_n_steps and not last:
            return
        now = time.perf_counter()
        window_batches, window_time = self._window_start
        rate = (self._batches - window_batches) / max(now - window_time, 1e-9)
        self._window_start = (self._batches, now)
        eta = self._remaining_batches(trainer, batch_idx) / rate
        parts = [
            f"epoch {trainer.current_epoch + 1}/{_epochs(trainer)}",
            f"batch {batch_idx + 1}/{trainer.num_training_batches}",
            f"step {trainer.global_step}",
        ]
        loss = outputs.get("loss") if isinstance(outputs, dict) else None
        if loss is None:
            loss = trainer.progress_bar_metrics.get("train/loss")
        if loss is not None:
            parts.append(f"loss {float(loss):.4f}")
        parts += [
            f"{rate:.2f} it/s",
            f"elapsed {format_duration(now - self._fit_started)}",
            f"ETA {format_duration(eta)}",
        ]
        self.print("train: " + ", ".join(parts))

    def on_validation_start(self, trainer, pl_module) -> None:
        self._val_started = time.perf_counter()

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking:
            return
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
        keys = [k for k in VAL_KEYS_FIRST if k in metrics]
        keys += sorted(k for k in metrics if k not in keys and not k.startswith("val/K_"))
        parts = [f"step {trainer.global_step}"]
        if trainer.state.fn == TrainerFn.FITTING:
            parts.insert(0, f"epoch {trainer.current_epoch + 1}/{_epochs(trainer)}")
        parts += [f"{k} {metrics[k]:.4f}" for k in keys]
        parts.append(f"{time.perf_counter() - self._val_started:.1f} s")
        self.print("val: " + ", ".join(parts))
