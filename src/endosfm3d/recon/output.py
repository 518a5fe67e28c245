"""The output folder of a reconstruction: checked before any work, written atomically, and
never replacing anything but an earlier reconstruction or an empty folder.

A run writes into a stage ``.NAME.partial-XXXXXXXX`` next to ``out`` (NAME is its folder
name) and renames it onto ``out`` at the end. The stage holds :data:`MARKER` from its first
moment, locked with ``flock`` while the run is alive; the finished folder keeps the marker,
so ``overwrite=true`` can tell an earlier reconstruction (replaced) from any other folder
(refused). ``out`` may not be a symbolic link, the current directory or one of its parents,
the home directory or ``/``.

On an error or a SIGTERM the stage is removed (a SIGTERM then ends the process with status
143). A stage or replaced copy (``.NAME.old-XXXXXXXX``) left by a run killed harder (SIGKILL,
power loss) is removed by the next run into the same parent once no process holds its lock;
folders without our marker are never touched.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import shutil
import signal
import socket
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)

# present in every stage and finished reconstruction; the run that writes it holds its lock
MARKER = ".endosfm3d-reconstruction"
SIGTERM_EXIT_STATUS = 128 + signal.SIGTERM
_LEFTOVER = re.compile(r"^\..+\.(partial|old)-[0-9a-f]{8}$")


class Terminated(SystemExit):
    """A SIGTERM, raised where the process was so that clean-up code runs; exits with 143."""

    def __init__(self) -> None:
        super().__init__(SIGTERM_EXIT_STATUS)


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


@contextmanager
def exit_on_sigterm() -> Iterator[None]:
    """Turn a SIGTERM into :class:`Terminated` inside the block (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


@contextmanager
def _sigterm_deferred() -> Iterator[None]:
    """Hold a SIGTERM until the block (the final renames) is done, then raise it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
    if received:
        raise Terminated()


def _inside(path: Path, folder: Path) -> bool:
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def _forbidden(out_dir: Path) -> str | None:
    """Why ``out_dir`` can never be a reconstruction's folder, or None."""
    resolved = out_dir.resolve()
    cwd, home = Path.cwd().resolve(), Path.home().resolve()
    if resolved == Path(resolved.anchor):
        return "the file-system root"
    if resolved == cwd or resolved in cwd.parents:
        return "the current directory or one of its parents"
    if resolved == home or resolved in home.parents:
        return "the home directory or one of its parents"
    return None


def is_reconstruction(folder: Path) -> bool:
    """``folder`` was written by :func:`staged_output` (it holds :data:`MARKER`)."""
    marker = Path(folder) / MARKER
    return marker.is_file() and not marker.is_symlink()


def check_output(out_dir: str | os.PathLike, overwrite: bool, protected: Sequence = ()) -> Path:
    """Fail before any work if ``out_dir`` cannot be (re)placed.

    Args:
        out_dir: the output folder.
        overwrite: an existing earlier reconstruction or empty folder may be replaced.
        protected: paths (input, checkpoint) that must not lie inside ``out_dir``.
    """
    out_dir = Path(out_dir)
    if out_dir.is_symlink():
        raise ValueError(
            f"out={out_dir} is a symbolic link (to {os.readlink(out_dir)}); give the folder "
            "itself (a link is neither followed nor replaced)"
        )
    why = _forbidden(out_dir)
    if why is not None:
        raise ValueError(
            f"out={out_dir} is {why} ({out_dir.resolve()}); a reconstruction needs a folder "
            "of its own, e.g. out=recon"
        )
    for path in protected:
        if path is not None and _inside(Path(path), out_dir):
            raise ValueError(
                f"out={out_dir} contains {path}, which the run reads; choose another folder"
            )
    if out_dir.exists():
        if not out_dir.is_dir():
            raise FileExistsError(f"out={out_dir} exists and is not a folder")
        if not overwrite:
            raise FileExistsError(
                f"out={out_dir} already exists; pass overwrite=true to replace it (only an "
                "earlier reconstruction or an empty folder is replaced)"
            )
        if any(out_dir.iterdir()) and not is_reconstruction(out_dir):
            raise FileExistsError(
                f"out={out_dir} holds files that are not an endosfm3d reconstruction (no "
                f"{MARKER}); overwrite=true replaces only an earlier reconstruction or an empty "
                "folder: choose another out= or empty it yourself"
            )
    return out_dir


class _Lock:
    """An exclusive ``flock`` on a file, held until :meth:`release`."""

    def __init__(self, file):
        self.file = file

    @classmethod
    def try_acquire(cls, path: Path) -> _Lock | None:
        """The lock of an existing file, or None if another process holds it."""
        try:
            file = open(path, "rb")
        except OSError:
            return None
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            file.close()
            return None
        return cls(file)

    @classmethod
    def create_marker(cls, stage: Path) -> _Lock:
        """Write :data:`MARKER` into ``stage``, locked before it appears under its name."""
        temporary = stage / f"{MARKER}.tmp"
        file = open(temporary, "w")
        fcntl.flock(file, fcntl.LOCK_EX)
        json.dump(
            {
                "written_by": "endosfm3d.reconstruct",
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            },
            file,
        )
        file.flush()
        os.rename(temporary, stage / MARKER)
        return cls(file)

    def release(self) -> None:
        self.file.close()


def _writer_alive(marker: Path) -> bool:
    """The process named in the marker runs on this host (a second check beside the lock,
    for file systems whose locks are not shared)."""
    try:
        info = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    pid = info.get("pid") if isinstance(info, dict) else None
    if info.get("host") != socket.gethostname() or not isinstance(pid, int):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_leftovers(parent: Path) -> list[Path]:
    """Remove the stages and replaced copies that killed runs left in ``parent``.

    Only folders named ``.NAME.partial-XXXXXXXX`` or ``.NAME.old-XXXXXXXX`` that hold our
    :data:`MARKER`, whose lock no process holds and whose writer (pid on this host) is gone.

    Returns:
        the folders removed.
    """
    removed = []
    if not parent.is_dir():
        return removed
    for entry in sorted(parent.iterdir()):
        if not _LEFTOVER.match(entry.name) or entry.is_symlink() or not entry.is_dir():
            continue
        if not is_reconstruction(entry):
            continue
        lock = _Lock.try_acquire(entry / MARKER)
        if lock is None:
            continue  # a live run's stage
        if _writer_alive(entry / MARKER):
            lock.release()
            continue
        try:
            log.warning("removing %s, left behind by a reconstruction that was killed", entry)
            shutil.rmtree(entry)
            removed.append(entry)
        except OSError as error:
            log.warning("cannot remove %s (%s); remove it yourself", entry, error)
        finally:
            lock.release()
    return removed


def _move_into_place(stage: Path, out_dir: Path) -> None:
    if not out_dir.exists():
        stage.rename(out_dir)
        return
    if not any(out_dir.iterdir()):
        out_dir.rmdir()  # fails, and so refuses, if something appeared in it meanwhile
        stage.rename(out_dir)
        return
    lock = _Lock.try_acquire(out_dir / MARKER)
    if lock is None:
        raise FileExistsError(f"out={out_dir} is being replaced by another run")
    try:
        old = out_dir.parent / f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}"
        out_dir.rename(old)
        try:
            stage.rename(out_dir)
        except OSError:
            old.rename(out_dir)
            raise
        try:
            shutil.rmtree(old)
        except OSError as error:
            log.warning("the new reconstruction is in place; cannot remove %s (%s)", old, error)
    finally:
        lock.release()


@contextmanager
def staged_output(out_dir: Path, overwrite: bool) -> Iterator[Path]:
    """A fresh stage next to ``out_dir`` that becomes ``out_dir`` on success.

    On error or SIGTERM the stage, and any parent folders created for it, are removed.
    Leftovers of killed runs in the same parent are removed first (:func:`remove_leftovers`).
    """
    out_dir = Path(out_dir).absolute()
    missing = [p for p in [out_dir.parent, *out_dir.parent.parents] if not p.exists()]
    remove_leftovers(out_dir.parent)
    stage = out_dir.parent / f".{out_dir.name}.partial-{uuid.uuid4().hex[:8]}"
    stage.mkdir(parents=True)
    try:
        lock = _Lock.create_marker(stage)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    try:
        with exit_on_sigterm():
            try:
                yield stage
                check_output(out_dir, overwrite)
                with _sigterm_deferred():
                    _move_into_place(stage, out_dir)
            except BaseException as error:
                in_place = not stage.exists()
                if not in_place:
                    shutil.rmtree(stage, ignore_errors=True)
                    if missing:
                        shutil.rmtree(missing[-1], ignore_errors=True)
                if isinstance(error, Terminated):
                    log.error(
                        "reconstruction interrupted by SIGTERM; %s",
                        f"it had been written to {out_dir}"
                        if in_place
                        else f"its partial output was removed and out={out_dir} is unchanged; "
                        "run the same command again",
                    )
                raise
    finally:
        lock.release()
