"""endosfm3d: self-supervised depth, motion and camera intrinsics from endoscopic video."""

from omegaconf import OmegaConf


def _num_cameras(cameras: str, num_train_sequences: int) -> int:
    """Cameras a model needs for the data: one per training video with
    ``data.cameras=per_sequence``, else one (``${num_cameras:...}`` in the configs)."""
    return int(num_train_sequences) if cameras == "per_sequence" else 1


OmegaConf.register_new_resolver("num_cameras", _num_cameras, replace=True)
