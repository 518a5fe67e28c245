"""Look at a reconstruction in the browser: ``python -m endosfm3d.view DIR``.

``DIR`` is a ``python -m endosfm3d.reconstruct`` output folder (the point cloud in colour,
every camera as a frustum of its own estimated K, the trajectory, a frame slider with the
current RGB frame and depth map, the intrinsics with their spread, the units and the source
video) or a training run folder (the validation snippets' trajectories against the GT, from
``images/val_trajectory_step_*.json``). A local viser server serves the page, on
127.0.0.1 unless ``--host`` says otherwise, and prints its URL; the page loads nothing from
the internet. ``--export FILE.html`` writes the scene, playing through the frames, into one
self-contained HTML file to share instead (no server needed; the side panel is not in it).

Needs the viewer extra: ``pip install -e ".[viewer]"``. From Python::

    from endosfm3d.view import serve
    viewer = serve("recon/", port=8080, block=False)   # viewer.url, viewer.stop()
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
from pathlib import Path

from endosfm3d.viewer.folders import (
    is_reconstruction,
    is_training_run,
    load_reconstruction,
    load_training_run,
)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
INSTALL_HINT = 'the viewer needs viser: pip install -e ".[viewer]"'


def _server(host: str, port: int):
    """A viser server, without the banner viser prints (we print one line of our own)."""
    try:
        import viser
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error
    with contextlib.redirect_stdout(io.StringIO()):
        return viser.ViserServer(host=host, port=port, verbose=False)


def _stop_quietly(server) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def build_scene(server, folder: str | Path, max_points: int | None = None, play: bool = True):
    """The scene of ``folder`` (a reconstruction or a training run) on a viser server.

    Returns:
        a :class:`~endosfm3d.viewer.scene.ReconstructionScene` or
        :class:`~endosfm3d.viewer.scene.TrainingRunScene`.
    """
    from endosfm3d.viewer.scene import (
        DEFAULT_POINT_BUDGET,
        ReconstructionScene,
        TrainingRunScene,
    )

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder")
    if is_reconstruction(folder):
        return ReconstructionScene(
            server, load_reconstruction(folder), max_points or DEFAULT_POINT_BUDGET, play
        )
    if is_training_run(folder) or (folder / ".hydra").is_dir():
        return TrainingRunScene(server, load_training_run(folder))
    raise FileNotFoundError(
        f"{folder} is neither a reconstruction folder (cloud.ply, trajectory_tum.txt, "
        "intrinsics.json, reconstruction.json) nor a training run folder (.hydra/, "
        "images/val_trajectory_step_*.json)"
    )


def serve(
    folder: str | Path,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    max_points: int | None = None,
):
    """Serve the viewer of ``folder`` and print its URL.

    Args:
        folder: a reconstruction or training run folder.
        host: interface to bind (127.0.0.1: this machine only; 0.0.0.0: every interface).
        port: the port; if taken, viser takes the next free one (the printed URL is right).
            0 picks any free port.
        block: serve until Ctrl+C, then stop; else return at once with the server running.
        max_points: point budget of the cloud sent to the browser.

    Returns:
        the scene (``.url``, ``.server``, ``.stop()``; a reconstruction's ``.set_frame(i)``).
    """
    server = _server(host, port)
    try:
        scene = build_scene(server, folder, max_points)
    except BaseException:
        _stop_quietly(server)
        raise
    print(f"endosfm3d viewer of {folder}: {scene.url}", flush=True)
    if not block:
        return scene
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        scene.stop()
    return scene


def export_html(
    folder: str | Path, out: str | Path, max_points: int | None = None, fps: float | None = None
) -> Path:
    """Write the scene of ``folder`` to ``out`` as one self-contained HTML file.

    The file holds viser's client and a recording that plays through the frames (or the
    validations) at ``fps``; any browser opens it from disk, offline.
    """
    server = _server(DEFAULT_HOST, 0)
    try:
        scene = build_scene(server, folder, max_points, play=False)
        html = scene.as_html() if fps is None else scene.as_html(fps)
    finally:
        _stop_quietly(server)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(html)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m endosfm3d.view",
        description="Look at a reconstruction (or a training run's validation trajectories) "
        "in the browser.",
    )
    parser.add_argument("folder", type=Path, help="reconstruct output folder or training run")
    parser.add_argument("--host", default=DEFAULT_HOST, help="default: %(default)s (local only)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="default: %(default)s")
    parser.add_argument(
        "--points", type=int, default=None, help="point budget of the cloud (default 300000)"
    )
    parser.add_argument(
        "--export", type=Path, default=None, metavar="FILE.html", help="write one HTML file"
    )
    parser.add_argument("--fps", type=float, default=None, help="playback rate of the export")
    args = parser.parse_args(argv)
    try:
        if args.export is not None:
            path = export_html(args.folder, args.export, args.points, args.fps)
            print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); open it in a browser")
        else:
            serve(args.folder, args.host, args.port, max_points=args.points)
    except (ImportError, FileNotFoundError, ValueError) as error:
        parser.exit(2, f"error: {error}\n")


if __name__ == "__main__":
    main()
