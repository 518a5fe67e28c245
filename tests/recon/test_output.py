"""The output folder: nothing the user did not create with us is replaced or left behind, and
a killed run exits non-zero and cleans up (now or on the next run)."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import FrameLookup, OraclePredictor, compose_reconstruct

from endosfm3d.recon import FrameSource, ReconstructOptions, reconstruct
from endosfm3d.recon.output import MARKER, _Lock, remove_leftovers
from endosfm3d.reconstruct import run

OPTIONS = dict(end=3, progress=False, device="cpu")


def _listing(folder):
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*"))


def _user_files(folder: Path) -> dict[str, str]:
    (folder / "notes").mkdir(parents=True)
    files = {"thesis.tex": "years of work", "notes/todo.txt": "call mum"}
    for name, text in files.items():
        (folder / name).write_text(text)
    return files


@pytest.mark.parametrize("where", [".", "..", "~", "/"])
def test_out_that_is_the_cwd_a_parent_home_or_root_is_refused(
    tmp_path, colon_video, tiny_checkpoint, monkeypatch, where
):
    _, video = colon_video
    work = tmp_path / "home" / "work"
    files = _user_files(work)
    monkeypatch.chdir(work)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    out = str(tmp_path / "home") if where == "~" else where
    cfg = compose_reconstruct(
        [f"input={video}", f"ckpt_path={tiny_checkpoint}", f"out={out}", "overwrite=true"]
    )
    with pytest.raises(ValueError, match="is the (current directory|home directory|file-system)"):
        run(cfg)
    assert {n: (work / n).read_text() for n in files} == files
    assert _listing(tmp_path / "home") == [
        "work",
        "work/notes",
        "work/notes/todo.txt",
        "work/thesis.tex",
    ]


def test_overwrite_refuses_a_folder_that_is_not_a_reconstruction(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    files = _user_files(tmp_path / "data")
    options = ReconstructOptions(overwrite=True, **OPTIONS)
    with pytest.raises(FileExistsError, match=rf"data holds files that are not .*no {MARKER}"):
        reconstruct(
            source, OraclePredictor(sequence, FrameLookup(source)), tmp_path / "data", options
        )
    assert {n: (tmp_path / "data" / n).read_text() for n in files} == files
    assert _listing(tmp_path) == ["data", "data/notes", "data/notes/todo.txt", "data/thesis.tex"]


def test_a_symlinked_out_is_refused_before_any_work(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    target = tmp_path / "target"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    (tmp_path / "link").symlink_to(target)
    calls = []

    class Recording(OraclePredictor):
        def depth(self, images):
            calls.append(1)
            return super().depth(images)

    for overwrite in (False, True):
        options = ReconstructOptions(overwrite=overwrite, **OPTIONS)
        with pytest.raises(ValueError, match=r"out=.*link is a symbolic link \(to .*target\)"):
            reconstruct(
                source, Recording(sequence, FrameLookup(source)), tmp_path / "link", options
            )
    assert calls == []
    assert _listing(tmp_path) == ["link", "target", "target/keep.txt"]
    assert (tmp_path / "link").is_symlink()


def _stage(parent: Path, name: str, marker: bool = True) -> Path:
    stage = parent / name
    stage.mkdir()
    (stage / "depth").mkdir()
    (stage / "depth" / "000000.png").write_bytes(b"x")
    if marker:
        (stage / MARKER).write_text("{}")
    return stage


def test_leftovers_of_killed_runs_are_swept_but_nothing_else(tmp_path, colon_video):
    sequence, video = colon_video
    source = FrameSource(video)
    stale = _stage(tmp_path, ".old_run.partial-0123abcd")
    stale_old = _stage(tmp_path, ".out.old-89abcdef")
    live = _stage(tmp_path, ".other.partial-deadbeef")
    lock = _Lock.try_acquire(live / MARKER)  # a run in progress holds its stage's lock
    assert lock is not None
    # its lock is free, but the process that wrote it still runs on this host
    running = _stage(tmp_path, ".busy.partial-cafe0123")
    (running / MARKER).write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid()}))
    foreign = _stage(tmp_path, ".thesis.partial-0000aaaa", marker=False)
    mine = _stage(tmp_path, "my.partial-0123abcd")
    try:
        reconstruct(
            source,
            OraclePredictor(sequence, FrameLookup(source)),
            tmp_path / "out",
            ReconstructOptions(**OPTIONS),
        )
    finally:
        lock.release()
    assert not stale.exists() and not stale_old.exists()
    assert live.is_dir() and running.is_dir() and foreign.is_dir() and mine.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["out", live.name, running.name, foreign.name, mine.name]
    )
    # once its run is gone, the live stage is a leftover too
    assert remove_leftovers(tmp_path) == [live]


def _start(tmp_path, video, checkpoint, *args):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    command = [
        sys.executable,
        "-m",
        "endosfm3d.reconstruct",
        f"input={video}",
        f"ckpt_path={checkpoint}",
        "out=recon",
        "progress=false",
        "device=cpu",
        *args,
    ]
    return subprocess.Popen(
        command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _wait_for_stage(tmp_path, process, timeout=300.0) -> Path:
    deadline = time.monotonic() + timeout
    while True:
        stages = list(tmp_path.glob(".recon.partial-*"))
        if stages and (stages[0] / MARKER).exists():
            return stages[0]
        assert process.poll() is None, process.communicate()[0][-3000:]
        assert time.monotonic() < deadline, "the run never started writing"
        time.sleep(0.02)


def test_sigterm_removes_the_partial_output_and_exits_143(tmp_path, colon_video, tiny_checkpoint):
    _, video = colon_video
    # refinement keeps the run busy long enough to be interrupted with its stage in place
    process = _start(tmp_path, video, tiny_checkpoint, "refine_steps=500", "refine_batch_size=1")
    try:
        stage = _wait_for_stage(tmp_path, process)
        assert json.loads((stage / MARKER).read_text())["pid"] == process.pid
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 143, output[-3000:]
    assert "interrupted by SIGTERM" in output and "partial output was removed" in output
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_stage_left_by_sigkill_is_swept_by_the_next_run(tmp_path, colon_video, tiny_checkpoint):
    _, video = colon_video
    process = _start(tmp_path, video, tiny_checkpoint, "refine_steps=500", "refine_batch_size=1")
    try:
        stage = _wait_for_stage(tmp_path, process)
        process.send_signal(signal.SIGKILL)
        process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == -signal.SIGKILL and stage.is_dir()
    rerun = _start(tmp_path, video, tiny_checkpoint, "end=3", "K=[60,60,40,32]")
    output, _ = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, output[-3000:]
    assert [p.name for p in tmp_path.iterdir()] == ["recon"]
