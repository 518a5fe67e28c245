"""Reconstruction entry point: ``python -m endosfm3d.reconstruct input=PATH ckpt_path=CKPT out=DIR``.

Builds the network predictor from a training checkpoint (frames are resized to the
checkpoint's ``data.height`` x ``data.width``) and runs :func:`endosfm3d.recon.reconstruct`;
see :mod:`endosfm3d.recon.pipeline` for what is written and ``conf/reconstruct.yaml`` for
the options. Every input is checked before any work starts, and a failed run leaves no
output behind. The command writes nothing but ``out`` (no Hydra run folder).
"""

from __future__ import annotations

import pickle
from dataclasses import fields
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from endosfm3d.checkpoint import load_model
from endosfm3d.recon import (
    FrameSource,
    NetworkPredictor,
    ReconstructOptions,
    check_output,
    reconstruct,
)
from endosfm3d.recon.predictor import resolve_device
from endosfm3d.train import CONFIG_DIR


def options_from_config(cfg: DictConfig, size: tuple[int, int] | None) -> ReconstructOptions:
    """The :class:`ReconstructOptions` named in ``cfg`` (other keys are ignored)."""
    values = OmegaConf.to_container(cfg, resolve=True)
    names = {f.name for f in fields(ReconstructOptions)} - {"size"}
    return ReconstructOptions(size=size, **{k: v for k, v in values.items() if k in names})


def load_checkpoint_model(ckpt_path: str | Path):
    """:func:`endosfm3d.checkpoint.load_model` with errors that name the file."""
    path = Path(ckpt_path)
    if not path.is_file():
        raise FileNotFoundError(f"ckpt_path {path} does not exist")
    try:
        return load_model(str(path))
    except (pickle.UnpicklingError, EOFError, RuntimeError) as error:
        raise ValueError(f"cannot read checkpoint {path}: {error}") from None


def run(cfg: DictConfig) -> dict:
    """Check the inputs, build the predictor from the checkpoint and reconstruct."""
    check_output(cfg.out, cfg.overwrite, [cfg.input, cfg.ckpt_path])
    source = FrameSource(cfg.input, fps=cfg.get("fps"))
    model, train_cfg = load_checkpoint_model(cfg.ckpt_path)
    data_cfg = train_cfg.get("data") or {}
    if "height" not in data_cfg or "width" not in data_cfg:
        raise ValueError(
            f"{cfg.ckpt_path}: its config has no data.height / data.width (the input size)"
        )
    size = (int(data_cfg["height"]), int(data_cfg["width"]))
    predictor = NetworkPredictor(model, resolve_device(cfg.device))
    return reconstruct(
        source, predictor, cfg.out, options_from_config(cfg, size), protected=[cfg.ckpt_path]
    )


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="reconstruct")
def main(cfg: DictConfig) -> None:
    torch.set_float32_matmul_precision("high")
    run(cfg)


if __name__ == "__main__":
    main()
