"""The viewer's scenes on a viser server: a reconstruction, or a training run's validations.

Scene nodes (what a test or a script can query on ``server.scene``):

==================== ====================================================================
``/cloud``           the fused point cloud, subsampled to the point budget
``/trajectory``      the camera path, one segment per consecutive frame pair
``/cameras``         every camera's frustum, drawn with that frame's own K
``/current``         pose of the highlighted (current) camera; children ``frustum`` and
                     ``image`` (its RGB frame on the frustum's image plane) and ``label``
``/validation/*``    (training run) GT and aligned predicted snippet centres
==================== ====================================================================

The side panel holds the frame slider, play control, the current RGB frame and depth map,
the point-size slider and the intrinsics with their spread. Everything the browser loads
comes from the server (viser's client bundles its assets and uses system fonts).
"""

from __future__ import annotations

import threading

import cv2
import matplotlib
import numpy as np
import viser
import viser.transforms as vtf

from endosfm3d.metrics import INTRINSICS_COLUMNS, intrinsics_parameters
from endosfm3d.recon import io
from endosfm3d.viewer.folders import (
    Reconstruction,
    TrainingRun,
    frustum_corners,
    frustum_segments,
    subsample,
    transform,
)

# points sent to the browser: 300k points are ~4.5 MB at float32, drawn smoothly by WebGL
DEFAULT_POINT_BUDGET = 300_000
CAMERA_COLOUR = (120, 120, 130)
CURRENT_COLOUR = (255, 120, 0)
TRAJECTORY_COLOUR = (220, 20, 60)
GT_COLOUR = (20, 20, 20)
# frustums are drawn at this fraction of the cloud's median depth in the first camera
FRUSTUM_DEPTH_FRACTION = 0.12
DEFAULT_FPS = 5.0
# the side panel's RGB | depth image is enlarged to about this many columns
PANEL_IMAGE_WIDTH = 360


def _read_rgb(path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return np.ascontiguousarray(image[..., ::-1])


def _segments_between(points: np.ndarray) -> np.ndarray:
    """(..., F, 3) polylines -> (N, 2, 3) segments between consecutive points."""
    points = points.reshape(-1, *points.shape[-2:])
    return np.concatenate([np.stack([p[:-1], p[1:]], 1) for p in points]).astype(np.float32)


def _look_from_behind(server: viser.ViserServer, points: np.ndarray) -> None:
    """Initial view of ``points`` (N, 3): from behind, above and to the side of the first
    camera (x right, y down, z forward), far enough to see their 2-98th percentile box."""
    low, high = np.percentile(points, [2, 98], axis=0)
    target = (low + high) / 2
    size = float(np.linalg.norm(high - low)) or 1.0
    direction = np.array([0.6, -0.9, -1.0])
    position = target + direction / np.linalg.norm(direction) * 1.1 * size
    server.initial_camera.up = (0.0, -1.0, 0.0)
    server.initial_camera.look_at = tuple(float(v) for v in target)
    server.initial_camera.position = tuple(float(v) for v in position)


def side_by_side(left: np.ndarray, right: np.ndarray, width: int = PANEL_IMAGE_WIDTH):
    """Two images of one size next to each other, enlarged (nearest pixel, by a whole
    factor) to about ``width`` columns for the side panel."""
    image = np.concatenate([left, right], 1)
    factor = max(1, round(width / image.shape[1]))
    if factor == 1:
        return image
    return cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)


class _ServedScene:
    """What both scenes on a viser server share: its address and its shutdown."""

    server: viser.ViserServer

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def stop(self) -> None:
        """Stop the server."""
        self.server.stop()


class ReconstructionScene(_ServedScene):
    """A reconstruction on ``server``; :meth:`set_frame` moves the highlight.

    Args:
        server: the viser server.
        recon: the folder's contents.
        max_points: point budget of the cloud sent to the browser.
        play: run the background thread behind the "play" checkbox.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        recon: Reconstruction,
        max_points: int = DEFAULT_POINT_BUDGET,
        play: bool = True,
    ):
        self.server, self.recon = server, recon
        self.frame = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        chosen = subsample(len(recon.points), max_points)
        self.points_shown = len(chosen)
        points = recon.points[chosen]
        depths = points[:, 2][points[:, 2] > 0]
        median_depth = float(np.median(depths)) if len(depths) else 1.0
        self.frustum_depth = FRUSTUM_DEPTH_FRACTION * median_depth
        voxel = recon.voxel_size or median_depth / 200

        scene = server.scene
        scene.set_up_direction("-y")
        self.cloud = scene.add_point_cloud(
            "/cloud",
            points,
            recon.colours[chosen],
            point_size=1.5 * voxel,
            point_shape="rounded",
            precision="float32",
            point_shading="flat",
        )
        centres = recon.c2w[:, :3, 3]
        self.trajectory = scene.add_line_segments(
            "/trajectory",
            _segments_between(centres),
            TRAJECTORY_COLOUR,
            thickness=2.5,
            thickness_units="screen",
        )
        frustums = np.concatenate(
            [
                transform(c2w, frustum_segments(K, recon.image_size, self.frustum_depth))
                for c2w, K in zip(recon.c2w, recon.K)
            ]
        )
        self.cameras = scene.add_line_segments(
            "/cameras",
            frustums.astype(np.float32),
            CAMERA_COLOUR,
            thickness=1.0,
            thickness_units="screen",
        )
        self.current = scene.add_frame("/current", show_axes=False)
        self.current_frustum = scene.add_line_segments(
            "/current/frustum",
            frustum_segments(recon.K[0], recon.image_size, self.frustum_depth).astype(np.float32),
            CURRENT_COLOUR,
            thickness=3.0,
            thickness_units="screen",
        )
        self.current_image = scene.add_image(
            "/current/image", self._rgb(0), 1.0, 1.0, format="jpeg", cast_shadow=False
        )
        self.current_label = scene.add_label(
            "/current/label", "", anchor="bottom-left", font_screen_scale=0.8
        )
        self._build_panel(voxel, max_points)
        self.set_frame(0)
        _look_from_behind(server, np.concatenate([points, centres]))
        if play:
            threading.Thread(target=self._play_loop, daemon=True).start()

    # ----------------------------------------------------------------------- side panel
    def _build_panel(self, voxel: float, max_points: int) -> None:
        recon, gui = self.recon, self.server.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        summary = recon.summary
        units = summary.get("units", {})
        frames = summary.get("frames", {})
        fps = frames.get("fps")
        video = f", stride {frames.get('stride', 1)} of a {fps:g} fps video" if fps else ""
        self.header = gui.add_markdown(f"**{recon.source_name}**: {len(recon.c2w)} frames{video}")
        with gui.add_folder("Frame"):
            self.frame_slider = gui.add_slider("frame", 0, len(recon.c2w) - 1, 1, 0)
            self.play = gui.add_checkbox("play", False)
            self.fps = gui.add_number("frames / s", DEFAULT_FPS, min=0.5, max=60.0, step=0.5)
            self.frame_info = gui.add_markdown("")
            self.frame_image = gui.add_image(
                self.panel_image(0),
                label="RGB (network input) | depth (turbo map of 1 / depth, near = red)",
            )
        with gui.add_folder("Point cloud"):
            self.point_size = gui.add_slider(
                "point size", 0.25 * voxel, 6.0 * voxel, 0.25 * voxel, 1.5 * voxel
            )
            self.cloud_info = gui.add_markdown(
                f"{self.points_shown:,} of {len(recon.points):,} points shown "
                f"(budget {max_points:,}); voxel {voxel:.3g}"
            )
        with gui.add_folder("Intrinsics"):
            self.intrinsics_info = gui.add_markdown(self._intrinsics_markdown())
        with gui.add_folder("Units"):
            self.units_info = gui.add_markdown(
                f"- geometry: {units.get('geometry', 'depth-network units (mm)')}\n"
                f"- depth PNGs: {units.get('depth_png', f'{io.DEPTH_UNIT_MM} mm per count')}\n"
                f"- time: {units.get('timestamps', 'seconds')}"
            )
        self.frame_slider.on_update(lambda _: self._draw(int(self.frame_slider.value)))
        self.point_size.on_update(
            lambda _: setattr(self.cloud, "point_size", self.point_size.value)
        )

    def _intrinsics_markdown(self) -> str:
        intrinsics = self.recon.intrinsics
        height, width = self.recon.image_size
        lines = [
            f"Pixels of the {width} x {height} input frames. "
            f"K used for the cloud: **{intrinsics.get('source', '?')}**.",
            "",
        ]
        estimate = intrinsics.get("sequence_estimate")
        if estimate:
            spread = estimate["spread"]
            lines += [
                f"Per-sequence estimate ({estimate.get('method', 'median')}, "
                f"{spread.get('num_pairs', 0):.0f} pairs):",
                "",
                "| | estimate | MAD std | IQR |",
                "|---|---|---|---|",
            ]
            lines += [
                f"| {p} | {estimate[p]:.2f} | ± {spread[f'{p}_mad_std']:.2f} | "
                f"{spread[f'{p}_iqr']:.2f} |"
                for p in INTRINSICS_COLUMNS
            ]
        else:
            K = intrinsics["K"]
            lines += ["| | K |", "|---|---|"] + [
                f"| {p} | {K[p]:.2f} |" for p in INTRINSICS_COLUMNS
            ]
        return "\n".join(lines)

    # --------------------------------------------------------------------------- frames
    def _rgb(self, position: int) -> np.ndarray:
        path = self.recon.frame_path(position)
        # reconstructions written before frames/ existed: the depth colours stand in
        return _read_rgb(path if path is not None else self.recon.depth_color_path(position))

    def panel_image(self, position: int) -> np.ndarray:
        """The side panel's picture of a frame: its RGB frame and its depth colours."""
        return side_by_side(self._rgb(position), _read_rgb(self.recon.depth_color_path(position)))

    def set_frame(self, position: int) -> None:
        """Highlight camera ``position`` (0 = first selected frame) and show its images; the
        frame slider follows."""
        if not 0 <= position < len(self.recon.c2w):
            raise IndexError(f"frame position {position} outside 0..{len(self.recon.c2w) - 1}")
        if int(self.frame_slider.value) != position:
            self.frame_slider.value = position  # its callback draws the frame
        else:
            self._draw(position)

    def _draw(self, position: int) -> None:
        recon = self.recon
        with self._lock:
            self.frame = position
            c2w, K = recon.c2w[position], recon.K[position]
            rgb = self._rgb(position)
            corners = frustum_corners(K, recon.image_size, self.frustum_depth)
            with self.server.atomic():
                self.current.wxyz = vtf.SO3.from_matrix(c2w[:3, :3]).wxyz
                self.current.position = c2w[:3, 3]
                self.current_frustum.points = frustum_segments(
                    K, recon.image_size, self.frustum_depth
                ).astype(np.float32)
                self.current_image.image = rgb
                self.current_image.render_width = float(corners[1, 0] - corners[0, 0])
                self.current_image.render_height = float(corners[2, 1] - corners[1, 1])
                self.current_image.position = corners.mean(0)
                self.current_label.position = corners[0]
                self.current_label.text = f"frame {recon.frame_indices[position]}"
            self.frame_image.image = self.panel_image(position)
            self.frame_info.content = self._frame_markdown(position)

    def _frame_markdown(self, position: int) -> str:
        recon = self.recon
        fx, fy, cx, cy = intrinsics_parameters(recon.K[position])
        depth = io.read_depth_png(recon.depth_path(position))
        valid = depth[depth > 0]
        depth_range = (
            f"{float(valid.min()):.1f} to {float(valid.max()):.1f} mm" if len(valid) else "none"
        )
        time_unit = "s" if recon.summary.get("frames", {}).get("fps") else ""
        return (
            f"frame **{recon.frame_indices[position]}** ({position + 1} of {len(recon.c2w)}), "
            f"t = {recon.timestamps[position]:.2f} {time_unit}  \n"
            f"K: fx {fx:.1f}, fy {fy:.1f}, cx {cx:.1f}, cy {cy:.1f} px  \n"
            f"valid depth {depth_range}"
        )

    def _play_loop(self) -> None:
        while not self._stop.wait(1.0 / max(float(self.fps.value), 0.5)):
            if self.play.value:
                self.set_frame((self.frame + 1) % len(self.recon.c2w))

    # -------------------------------------------------------------------------- export
    def as_html(self, fps: float = DEFAULT_FPS) -> str:
        """The scene as one self-contained HTML file, playing through the frames (viser's
        embed format: the client and the recording in one page; the side panel is not in it)."""
        serializer = self.server.get_scene_serializer()
        for position in range(1, len(self.recon.c2w)):
            serializer.insert_sleep(1.0 / fps)
            self.set_frame(position)
        serializer.insert_sleep(1.0 / fps)
        return serializer.as_html()

    def stop(self) -> None:
        """Stop the play thread and the server."""
        self._stop.set()
        super().stop()


class TrainingRunScene(_ServedScene):
    """A training run's validation snippets on ``server``: GT centres (dark) and the aligned
    predictions (one colour per snippet); :meth:`set_validation` picks the validation."""

    def __init__(self, server: viser.ViserServer, run: TrainingRun):
        self.server, self.run = server, run
        self.index = 0
        server.scene.set_up_direction("-y")
        server.gui.configure_theme(control_width="large", show_share_button=False)
        gui = server.gui
        gui.add_markdown(f"**{run.folder.name}**: {len(run.validations)} validations")
        self.slider = gui.add_slider(
            "validation", 0, len(run.validations) - 1, 1, len(run.validations) - 1
        )
        self.info = gui.add_markdown("")
        self.panel = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="validation panel")
        self.gt_lines = self.pred_lines = self.gt_points = self.pred_points = None
        self.slider.on_update(lambda _: self._draw(int(self.slider.value)))
        self._draw(len(run.validations) - 1)
        _look_from_behind(server, np.concatenate([v.gt.reshape(-1, 3) for v in run.validations]))

    def set_validation(self, index: int) -> None:
        """Show validation ``index`` (0 = the first); the slider follows."""
        if not 0 <= index < len(self.run.validations):
            raise IndexError(f"validation {index} outside 0..{len(self.run.validations) - 1}")
        if int(self.slider.value) != index:
            self.slider.value = index  # its callback draws the validation
        else:
            self._draw(index)

    def _draw(self, index: int) -> None:
        validation = self.run.validations[index]
        self.index = index
        snippets = len(validation.gt)
        colours = np.array([matplotlib.colormaps["tab10"](s % 10)[:3] for s in range(snippets)])
        frames = validation.gt.shape[1]
        segment_colours = np.repeat(colours, frames - 1, 0)[:, None].repeat(2, 1)
        scene = self.server.scene
        with self.server.atomic():
            self.gt_lines = scene.add_line_segments(
                "/validation/gt",
                _segments_between(validation.gt),
                GT_COLOUR,
                thickness=2.0,
                thickness_units="screen",
            )
            self.pred_lines = scene.add_line_segments(
                "/validation/pred",
                _segments_between(validation.pred),
                (segment_colours * 255).astype(np.uint8),
                thickness=2.0,
                thickness_units="screen",
            )
            size = 0.01 * (float(np.ptp(validation.gt.reshape(-1, 3), 0).max()) or 1.0)
            self.gt_points = scene.add_point_cloud(
                "/validation/gt_centres",
                validation.gt.reshape(-1, 3).astype(np.float32),
                GT_COLOUR,
                point_size=size,
                precision="float32",
            )
            self.pred_points = scene.add_point_cloud(
                "/validation/pred_centres",
                validation.pred.reshape(-1, 3).astype(np.float32),
                (np.repeat(colours, frames, 0) * 255).astype(np.uint8),
                point_size=size,
                precision="float32",
            )
        self.info.content = (
            f"step **{validation.step}**: {snippets} snippets of {frames} frames, "
            f"{validation.units}  \nGT dark, predicted in colour; alignment: "
            f"{validation.alignment}"
        )
        if validation.panel is not None:
            self.panel.image = _read_rgb(validation.panel)

    def as_html(self, fps: float = 1.0) -> str:
        """The validations in turn, as one self-contained HTML file."""
        serializer = self.server.get_scene_serializer()
        for index in range(len(self.run.validations)):
            self.set_validation(index)
            serializer.insert_sleep(1.0 / fps)
        return serializer.as_html()
