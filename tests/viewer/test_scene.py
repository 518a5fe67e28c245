"""The viewer's scenes on a viser server, queried server-side; the HTML export's recording;
the command line. (The page in a browser: test_browser.py.)"""

from __future__ import annotations

import base64
import re
import socket
import time

import msgspec
import numpy as np
import pytest
import zstandard

from endosfm3d import view
from endosfm3d.viewer.folders import frustum_segments, load_reconstruction

viser = pytest.importorskip("viser", reason='the viewer needs viser: pip install -e ".[viewer]"')

from endosfm3d.viewer.scene import ReconstructionScene, TrainingRunScene  # noqa: E402


@pytest.fixture
def server():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def recording(html: str) -> dict:
    """The scene recording viser embeds in an exported page (its ``serialize()`` format)."""
    data = base64.b64decode(re.search(r'__VISER_EMBED_DATA__="([^"]+)"', html).group(1))
    size = int.from_bytes(data[:8], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[8:], max_output_size=size)
    length = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8 : 8 + length])


def test_the_scene_holds_the_budget_of_points_every_camera_and_the_trajectory(
    synthetic_reconstruction, server
):
    _, folder = synthetic_reconstruction
    scene = view.build_scene(server, folder, max_points=5_000, play=False)
    recon = scene.recon
    assert isinstance(scene, ReconstructionScene)
    assert scene.cloud.points.shape == (5_000, 3) and scene.points_shown == 5_000
    # every shown point is a point of the cloud, with its colour
    rows = {tuple(p): tuple(c) for p, c in zip(recon.points.tolist(), recon.colours.tolist())}
    shown = zip(scene.cloud.points.tolist(), scene.cloud.colors.tolist())
    assert all(rows[tuple(p)] == tuple(c) for p, c in shown)
    assert scene.cameras.points.shape == (10 * 12, 2, 3)
    assert scene.trajectory.points.shape == (11, 2, 3)
    assert np.allclose(scene.trajectory.points[:, 0], recon.c2w[:-1, :3, 3], atol=1e-5)
    # camera k's frustum in the scene is its own K's, placed at its pose
    k = 7
    own = frustum_segments(recon.K[k], recon.image_size, scene.frustum_depth)
    placed = own @ recon.c2w[k, :3, :3].T + recon.c2w[k, :3, 3]
    assert np.allclose(scene.cameras.points[10 * k : 10 * (k + 1)], placed, atol=1e-4)
    assert server.scene.get_handle_by_name("/cloud") is not None


def test_set_frame_moves_the_highlight_and_the_side_panel_follows(synthetic_reconstruction, server):
    _, folder = synthetic_reconstruction
    scene = view.build_scene(server, folder, play=False)
    recon = scene.recon
    assert scene.frame == 0 and scene.frame_slider.value == 0
    scene.set_frame(9)
    assert scene.frame == 9 and scene.frame_slider.value == 9
    assert np.allclose(scene.current.position, recon.c2w[9, :3, 3])
    rotation = viser.transforms.SO3(np.asarray(scene.current.wxyz)).as_matrix()
    assert np.allclose(rotation, recon.c2w[9, :3, :3], atol=1e-6)
    expected = frustum_segments(recon.K[9], recon.image_size, scene.frustum_depth)
    assert np.allclose(scene.current_frustum.points, expected, atol=1e-5)
    # the panel shows frame 9's RGB next to its depth colours
    panel = scene.frame_image.image
    assert panel.shape[1] == 2 * panel.shape[0] * 80 // 64
    assert scene.current_label.text == "frame 9" and "frame **9**" in scene.frame_info.content
    # moving the slider (as the page does) draws that frame
    scene.frame_slider.value = 2
    assert scene.frame == 2 and np.allclose(scene.current.position, recon.c2w[2, :3, 3])
    with pytest.raises(IndexError):
        scene.set_frame(12)


def test_the_point_size_slider_and_play(synthetic_reconstruction):
    _, folder = synthetic_reconstruction
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    scene = view.build_scene(server, folder)
    scene.point_size.value = 0.9
    assert scene.cloud.point_size == pytest.approx(0.9)
    scene.fps.value = 20.0
    scene.play.value = True
    deadline = time.monotonic() + 10
    while scene.frame < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    scene.play.value = False
    assert scene.frame >= 3, "playing advanced the frames"
    scene.stop()


def test_the_side_panel_states_intrinsics_with_spread_units_and_source(
    synthetic_reconstruction, server
):
    _, folder = synthetic_reconstruction
    scene = view.build_scene(server, folder, play=False)
    estimate = scene.recon.intrinsics["sequence_estimate"]
    table = scene.intrinsics_info.content
    spread = estimate["spread"]
    for p in ("fx", "fy", "cx", "cy"):
        row = (
            f"| {p} | {estimate[p]:.2f} | ± {spread[p + '_mad_std']:.2f} "
            f"| {spread[p + '_iqr']:.2f} |"
        )
        assert row in table
    assert "80 x 64 input frames" in table and "**predicted**" in table
    assert spread["fx_mad_std"] > 0.5, "the zoom spreads the per-pair focal lengths"
    assert scene.header.content.startswith("**zoom_colon.mp4**: 12 frames")
    assert "0.01 mm per count" in scene.units_info.content
    assert "mm under disp_to_depth" in scene.units_info.content
    assert "5,000" not in scene.cloud_info.content and "points shown" in scene.cloud_info.content


def test_the_export_is_one_html_file_playing_through_every_frame(
    synthetic_reconstruction, tmp_path
):
    _, folder = synthetic_reconstruction
    page = view.export_html(folder, tmp_path / "out" / "scene.html", max_points=4_000, fps=4.0)
    html = page.read_text()
    assert html.startswith("<!doctype html>") and "</html>" in html
    data = recording(html)
    messages = [m for _, m in data["messages"]]
    cloud = next(m for m in messages if m["type"] == "PointCloudMessage")
    index = cloud["props"]["points"]["__binary_index"]
    assert data["binaryBufferLengths"][index] == 4_000 * 3 * 4  # float32 x y z
    moves = [
        (t, m["position"])
        for t, m in data["messages"]
        if m["type"] == "SetPositionMessage" and m["name"] == "/current" and t > 0
    ]
    recon_c2w = load_reconstruction(folder).c2w
    # after the snapshot (frame 0), one move of the highlighted camera per frame, 0.25 s apart
    assert [t for t, _ in moves] == pytest.approx([0.25 * k for k in range(1, 12)])
    assert np.allclose([p for _, p in moves], recon_c2w[1:, :3, 3])
    assert data["durationSeconds"] == pytest.approx(3.0)


def test_a_training_run_shows_its_validations(tmp_path, server, write_validation):
    gt_early = write_validation(tmp_path, 6, snippets=2)
    gt_late = write_validation(tmp_path, 120)
    scene = view.build_scene(server, tmp_path)
    assert isinstance(scene, TrainingRunScene)
    # the latest validation first: 3 snippets of 3 frames, 2 segments each
    assert scene.slider.value == 1 and scene.gt_lines.points.shape == (6, 2, 3)
    assert np.allclose(scene.gt_lines.points[:2, 0], gt_late[0, :2], atol=1e-5)
    scene.set_validation(0)
    assert scene.gt_lines.points.shape == (4, 2, 3)
    assert np.allclose(scene.gt_points.points, gt_early.reshape(-1, 3), atol=1e-5)
    assert "step **6**" in scene.info.content
    html = view.export_html(tmp_path, tmp_path / "run.html")
    assert html.stat().st_size > 100_000


def test_serve_binds_localhost_on_the_port_given_and_returns_at_once(
    synthetic_reconstruction, capsys
):
    _, folder = synthetic_reconstruction
    port = _free_port()
    scene = view.serve(folder, port=port, block=False)
    try:
        assert scene.server.get_host() == "127.0.0.1" and scene.server.get_port() == port
        assert scene.url == f"http://127.0.0.1:{port}"
        assert scene.url in capsys.readouterr().out
    finally:
        scene.stop()


def test_the_command_line_exports_and_names_a_wrong_folder(
    synthetic_reconstruction, tmp_path, capsys
):
    _, folder = synthetic_reconstruction
    out = tmp_path / "shared.html"
    view.main([str(folder), "--export", str(out), "--points", "1000"])
    assert out.is_file() and "wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        view.main([str(tmp_path)])
    assert exit_info.value.code == 2
    assert "neither a reconstruction folder" in capsys.readouterr().err
