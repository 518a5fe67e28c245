"""Progress of long loops, readable on a terminal and in a log file.

On a terminal :func:`progress_bar` is a tqdm bar. When stdout is not a terminal (a SLURM
job, ``| tee``, ``> log.txt``) a live bar leaves nothing readable in the file, so it prints
one plain line to stdout every ``every`` steps and at the end instead::

    fusion: 120/500 frame (24%), 3.20 frame/s, elapsed 0:00:37, ETA 0:01:58

Training uses the same line format through :mod:`endosfm3d.callbacks.progress`.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO

from tqdm import tqdm

# a loop of known length prints about this many lines
LINES_PER_LOOP = 20
# lines of a loop of unknown length are this many steps apart
UNKNOWN_TOTAL_EVERY = 100


def is_terminal(stream: IO | None = None) -> bool:
    """True when ``stream`` (default: the current ``sys.stdout``) is an interactive terminal."""
    stream = sys.stdout if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    return bool(isatty is not None and isatty())


def format_duration(seconds: float) -> str:
    """``H:MM:SS`` (``?`` for an unknown or infinite duration)."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "?"
    minutes, secs = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}"


def rate_and_eta(done: float, total: float | None, seconds: float) -> tuple[float, float]:
    """Steps per second so far and the seconds left at that rate (inf when unknown)."""
    rate = done / seconds if seconds > 0 else math.inf
    if total is None or not math.isfinite(total) or not done or not math.isfinite(rate):
        return rate, math.inf
    return rate, max(total - done, 0) / rate


class LineProgress:
    """The part of tqdm's interface used in this package, printing plain lines.

    Args:
        iterable: what to iterate over (optional; else call :meth:`update`).
        total: number of steps (default ``len(iterable)`` where it has one).
        desc: the line's prefix.
        unit: name of a step.
        every: steps between lines (default: about ``LINES_PER_LOOP`` lines per loop).
        disable: print nothing.
        stream: where the lines go (default: the current ``sys.stdout``).
    """

    def __init__(
        self,
        iterable: Iterable | None = None,
        total: float | None = None,
        desc: str = "",
        unit: str = "it",
        every: int | None = None,
        disable: bool = False,
        stream: IO | None = None,
    ):
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        if every is None:
            every = max(1, math.ceil(total / LINES_PER_LOOP)) if total else UNKNOWN_TOTAL_EVERY
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.every, self.disable, self.stream = every, disable, stream
        self.n = 0
        self.postfix = ""
        self._printed_at: int | None = None
        self._started = time.perf_counter()

    def __iter__(self) -> Iterator:
        for item in self.iterable:
            yield item
            self.update()
        self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_postfix(self, **values) -> None:
        """Fields appended to the next lines (``name value``)."""
        self.postfix = ", ".join(
            f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in values.items()
        )

    def update(self, n: int = 1) -> None:
        """Advance by ``n`` steps; print a line when a multiple of ``every`` was passed."""
        before, self.n = self.n, self.n + n
        if self.n // self.every > before // self.every:
            self._print()

    def close(self) -> None:
        """Print the last count unless it was just printed."""
        if self._printed_at != self.n:
            self._print()

    def line(self) -> str:
        """The progress line for the current count."""
        seconds = time.perf_counter() - self._started
        rate, eta = rate_and_eta(self.n, self.total, seconds)
        count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
        parts = [f"{count} {self.unit}"]
        if self.total:
            parts[0] += f" ({100 * self.n / self.total:.0f}%)"
        if self.postfix:
            parts.append(self.postfix)
        parts += [f"{rate:.2f} {self.unit}/s", f"elapsed {format_duration(seconds)}"]
        if self.total is not None:
            parts.append(f"ETA {format_duration(eta)}")
        prefix = f"{self.desc}: " if self.desc else ""
        return prefix + ", ".join(parts)

    def _print(self) -> None:
        self._printed_at = self.n
        if not self.disable:
            print(self.line(), file=self.stream or sys.stdout, flush=True)


def progress_bar(
    iterable: Iterable | None = None,
    total: float | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool = False,
    leave: bool = True,
    every: int | None = None,
) -> tqdm | LineProgress:
    """A tqdm bar on a terminal, else a :class:`LineProgress` printing to stdout.

    Takes tqdm's arguments of the same names; ``leave`` applies to the bar and ``every``
    (steps between lines) to the lines.
    """
    if is_terminal():
        return tqdm(iterable, total=total, desc=desc, unit=unit, disable=disable, leave=leave)
    return LineProgress(iterable, total=total, desc=desc, unit=unit, every=every, disable=disable)
