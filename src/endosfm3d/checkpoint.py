"""Rebuilding a trained model from an endosfm3d checkpoint (used by eval and reconstruct)."""

from __future__ import annotations

import warnings

import torch
from omegaconf import DictConfig, OmegaConf

from endosfm3d.lit_module import CONFIG_KEY, SfMLitModule
from endosfm3d.models.depth.depth_anything import RandomWeightsWarning


def load_model(ckpt_path: str, map_location="cpu") -> tuple[SfMLitModule, dict]:
    """Rebuild a trained model from a checkpoint alone (it stores the resolved config).

    Returns:
        the model in eval mode and the run's resolved config.
    """
    from hydra.utils import instantiate

    checkpoint = torch.load(ckpt_path, map_location=map_location, weights_only=False)
    if CONFIG_KEY not in checkpoint or "state_dict" not in checkpoint:
        raise ValueError(
            f"{ckpt_path} is not an endosfm3d training checkpoint (no '{CONFIG_KEY}' / 'state_dict')"
        )
    config = checkpoint[CONFIG_KEY]
    model_cfg = OmegaConf.create(config["model"])
    # the state dict holds every weight: skip re-reading pretrained files that may not exist here
    for node in (
        model_cfg.get("depth"),
        model_cfg.get("pose"),
        *(model_cfg.get("flow") or {}).values(),
    ):
        if isinstance(node, DictConfig) and "weights" in node:
            node.weights = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomWeightsWarning)
        model = instantiate(model_cfg, _convert_="partial")
    model.load_state_dict(checkpoint["state_dict"], strict=True)
    model.run_config = config
    return model.eval(), config
