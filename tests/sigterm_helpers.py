"""A callback for the SIGTERM tests, imported by the training subprocess they start."""

from __future__ import annotations

import os
import time
from pathlib import Path

import lightning as L


class WaitForSigterm(L.Callback):
    """After ``step`` optimiser steps, write ``ready`` (this pid) and wait for a SIGTERM.

    The test sends the signal once ``ready`` exists, so it lands mid-epoch at a known step
    whatever the machine's speed. Waits at most ``timeout`` seconds; does nothing when
    ``ready`` already exists (the resumed run).
    """

    def __init__(self, ready: str, step: int, timeout: float = 120.0):
        self.ready, self.step, self.timeout = Path(ready), step, timeout
        self.armed = not self.ready.exists()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if not self.armed or trainer.global_step < self.step:
            return
        self.armed = False
        self.ready.write_text(str(os.getpid()))
        deadline = time.monotonic() + self.timeout
        while not trainer.received_sigterm and time.monotonic() < deadline:
            time.sleep(0.05)
