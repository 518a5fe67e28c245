"""Split files of every dataset: parsing them and finding the ones shipped with the package.

A split file lists one entry per line with fields separated by any run of whitespace:
``datasetN/keyframeM frame side`` for SCARED (:func:`read_scared_split`), a sequence name for
C3VD (:func:`read_sequence_split`); both parse through :func:`read_split`.
The shipped SCARED files mix tabs and spaces (the first line of ``val_files.txt``), end
some lines in CRLF (``test_files_sequence*.txt``) and lack a final newline
(``test_files.txt``), so lines are split with :meth:`str.split` and blank lines skipped.
Every parsed line remembers its file and 1-based line number for error messages.

Shipped splits live in ``endosfm3d/data/splits/<dataset>/`` and are located through
:mod:`importlib.resources`, so they are found from an installed package too.
"""

from __future__ import annotations

import importlib.resources
import os
import re
from dataclasses import dataclass
from pathlib import Path

# A SCARED split line's folder and side; the folder's numbers are the dataset and keyframe.
SCARED_FOLDER = re.compile(r"dataset(\d+)/keyframe(\d+)$")
SCARED_SIDES = ("l", "r")


@dataclass(frozen=True)
class SplitLine:
    """One non-blank line of a split file."""

    fields: tuple[str, ...]
    source: Path
    line_number: int

    @property
    def where(self) -> str:
        """``file:line`` for error messages."""
        return f"{self.source}:{self.line_number}"


def shipped_splits_dir(dataset: str) -> Path:
    """Folder of the split files shipped for ``dataset`` (e.g. ``"scared"``, ``"c3vd"``)."""
    folder = Path(str(importlib.resources.files("endosfm3d.data") / "splits" / dataset))
    if not folder.is_dir():
        raise FileNotFoundError(f"no shipped splits for dataset {dataset!r} (looked in {folder})")
    return folder


def resolve_split_file(dataset: str, split: str | os.PathLike) -> Path:
    """A split file given either as a path or as the file name of a shipped split.

    Args:
        dataset: shipped split folder to look in when ``split`` is not an existing file.
        split: path to a split file, or a name such as ``"test_files.txt"``.

    Raises:
        FileNotFoundError: naming ``split`` and the shipped files of ``dataset``.
    """
    path = Path(split)
    if path.is_file():
        return path
    folder = shipped_splits_dir(dataset)
    shipped = folder / str(split)
    if shipped.is_file():
        return shipped
    names = sorted(p.name for p in folder.iterdir() if p.suffix == ".txt")
    raise FileNotFoundError(
        f"split {str(split)!r} is neither an existing file nor a shipped {dataset} split "
        f"(shipped in {folder}: {names})"
    )


def read_split(path: str | os.PathLike, num_fields: int | None = None) -> list[SplitLine]:
    """Parse a split file into its non-blank lines.

    Args:
        path: split file.
        num_fields: if given, every line must have exactly this many fields.

    Raises:
        ValueError: the file is empty or a line has the wrong number of fields (the error
            names the file and line).
    """
    path = Path(path)
    lines = []
    with open(path, encoding="utf-8") as f:
        for number, text in enumerate(f, 1):
            fields = tuple(text.split())
            if not fields:
                continue
            if num_fields is not None and len(fields) != num_fields:
                raise ValueError(
                    f"{path}:{number}: expected {num_fields} whitespace-separated fields, "
                    f"got {len(fields)}: {text.rstrip()!r}"
                )
            lines.append(SplitLine(fields, path, number))
    if not lines:
        raise ValueError(f"split file {path} has no entries")
    return lines


@dataclass(frozen=True)
class ScaredFrame:
    """One SCARED split line: ``datasetN/keyframeM frame side``."""

    folder: str
    frame: int
    side: str
    line: SplitLine


def read_scared_split(path: str | os.PathLike) -> list[ScaredFrame]:
    """Parse a SCARED split file; errors name the file and line."""
    frames = []
    for line in read_split(path, num_fields=3):
        folder, frame, side = line.fields
        if not SCARED_FOLDER.match(folder) or not frame.isdigit() or side not in SCARED_SIDES:
            raise ValueError(
                f"{line.where}: expected 'datasetN/keyframeM <frame> <l|r>', "
                f"got {' '.join(line.fields)!r}"
            )
        frames.append(ScaredFrame(folder, int(frame), side, line))
    return frames


def read_sequence_split(path: str | os.PathLike) -> list[str]:
    """Sequence names, one per line (C3VD); errors name the file and line."""
    return [line.fields[0] for line in read_split(path, num_fields=1)]
