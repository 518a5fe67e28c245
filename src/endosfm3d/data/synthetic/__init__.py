"""Built-in procedural endoscopy: exact depth, pose and K for every frame, on any CPU.

Two scenes are ray-cast from a pinhole camera (:mod:`.scenes`, :mod:`.renderer`): a colon-like
lumen (a tube around a bending centreline with varying radius and haustral folds) and an
abdominal-cavity-like tissue surface seen from above (a smooth height field). The texture
is a function of the surface point (:mod:`.texture`); lighting is a point light at the
camera centre. A :class:`SequenceConfig` (scene, size, intrinsics mode, lighting switches,
seed) determines a sequence bit for bit.

On-disk layout of one sequence (:mod:`.storage`), ``SEQ = cache_dir/{scene}-{config hash}``::

    SEQ/images/000000.png    8-bit RGB frames
    SEQ/depth/000000.png     16-bit depth: z along the optical axis in mm = value / 256
                             (steps of 1/256 mm); 0 = invalid (ray left the scene after
                             150 mm, e.g. the dark far lumen)
    SEQ/poses.txt            per frame one line of 16 numbers: the camera-to-world 4x4
                             matrix, row-major, mm; camera axes x right, y down, z forward
    SEQ/intrinsics.txt       per frame one line "fx fy cx cy" in pixels; pixel centre of
                             column j at u = j + 0.5 (see endosfm3d.batch)
    SEQ/meta.json            format, render version, the config, depth_png_scale, units

Numbers are written with 9 significant digits, so poses and K read back exactly as
float32. The default cache is ~/.cache/endosfm3d/synthetic.
"""

from endosfm3d.data.synthetic.datamodule import SyntheticDataModule, SyntheticDataset, sequence_seed
from endosfm3d.data.synthetic.renderer import (
    INTRINSICS_MODES,
    MAX_DEPTH,
    RenderedFrames,
    SequenceConfig,
    SyntheticSequence,
    draw_intrinsics,
    render_frames,
    render_sequence,
    rotation_angles,
    sphere_trace,
)
from endosfm3d.data.synthetic.scenes import SCENES, AbdomenScene, ColonScene, Scene, make_scene
from endosfm3d.data.synthetic.storage import (
    DEPTH_PNG_SCALE,
    config_key,
    ensure_sequence,
    read_depth,
    read_intrinsics,
    read_poses,
    read_sequence,
    write_sequence,
)
from endosfm3d.data.synthetic.texture import TissueTexture

__all__ = [
    "DEPTH_PNG_SCALE",
    "INTRINSICS_MODES",
    "MAX_DEPTH",
    "SCENES",
    "AbdomenScene",
    "ColonScene",
    "RenderedFrames",
    "Scene",
    "SequenceConfig",
    "SyntheticDataModule",
    "SyntheticDataset",
    "SyntheticSequence",
    "TissueTexture",
    "config_key",
    "draw_intrinsics",
    "ensure_sequence",
    "make_scene",
    "read_depth",
    "read_intrinsics",
    "read_poses",
    "read_sequence",
    "render_frames",
    "render_sequence",
    "rotation_angles",
    "sequence_seed",
    "sphere_trace",
    "write_sequence",
]
