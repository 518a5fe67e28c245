"""Reconstruction entry point.

``python -m endosfm3d.reconstruct input=PATH ckpt_path=CKPT out=DIR``.

Builds the network predictor from a training checkpoint (frames are resized to the
checkpoint's ``data.height`` x ``data.width``) and runs :func:`endosfm3d.recon.reconstruct`;
see :mod:`endosfm3d.recon.pipeline` for what is written. The options and their defaults are
the fields of :class:`~endosfm3d.recon.ReconstructOptions` (the schema of
``conf/reconstruct.yaml``, :data:`ReconstructConfig`) plus ``input``, ``ckpt_path``, ``out``
and ``fps``; an unknown key is an error. Every input is checked before any work starts, and
a failed or SIGTERM-ed run leaves no output behind (exit status 143 for SIGTERM). The command
writes nothing but ``out`` (no Hydra run folder).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import fields, make_dataclass
from typing import Any

import hydra
import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from endosfm3d.checkpoint import load_model
from endosfm3d.recon import (
    FrameSource,
    NetworkPredictor,
    ReconstructOptions,
    check_options,
    check_output,
    reconstruct,
)
from endosfm3d.recon.output import exit_on_sigterm
from endosfm3d.recon.predictor import resolve_device
from endosfm3d.train import CONFIG_DIR

# what the command reads besides the ReconstructOptions: (name, type, default)
ENTRY_FIELDS = (
    ("input", str, MISSING),  # video file or folder of frames
    ("ckpt_path", str, MISSING),
    ("out", str, MISSING),
    ("fps", float | None, None),  # frame rate of a folder of frames
)
# set from the checkpoint, not from the command line
DERIVED_OPTIONS = ("size",)


def _schema_type(annotation):
    """An OmegaConf-typed version of a dataclass annotation (unions of several types: Any)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(members) != 1:
            return Any
        return _schema_type(members[0]) | None
    if origin is not None:
        # Sequence[float] and the like: a list
        args = typing.get_args(annotation)
        return list[_schema_type(args[0])] if len(args) == 1 else Any
    return annotation


def _reconstruct_config() -> type:
    """The Hydra schema: :data:`ENTRY_FIELDS` then every option field with its default."""
    hints = typing.get_type_hints(ReconstructOptions)
    options = [
        (f.name, _schema_type(hints[f.name]), dataclasses.field(default=f.default))
        for f in fields(ReconstructOptions)
        if f.name not in DERIVED_OPTIONS
    ]
    entry = [
        (name, kind, dataclasses.field(default=default)) for name, kind, default in ENTRY_FIELDS
    ]
    return make_dataclass("ReconstructConfig", entry + options)


ReconstructConfig = _reconstruct_config()
ConfigStore.instance().store(name="reconstruct_schema", node=ReconstructConfig)


def options_from_config(cfg: DictConfig, size: tuple[int, int] | None) -> ReconstructOptions:
    """The :class:`ReconstructOptions` named in ``cfg``.

    Raises:
        ValueError: a key that is neither an option nor an entry key, named.
    """
    values = OmegaConf.to_container(cfg, resolve=True)
    names = {f.name for f in fields(ReconstructOptions)} - set(DERIVED_OPTIONS)
    unknown = sorted(set(values) - names - {name for name, _, _ in ENTRY_FIELDS})
    if unknown:
        raise ValueError(
            f"unknown reconstruct option(s) {unknown}; the options are {sorted(names)} "
            "(endosfm3d.recon.ReconstructOptions) and input, ckpt_path, out, fps"
        )
    return ReconstructOptions(size=size, **{k: v for k, v in values.items() if k in names})


def run(cfg: DictConfig) -> dict:
    """Check the inputs, build the predictor from the checkpoint and reconstruct."""
    check_output(cfg.out, cfg.overwrite, [cfg.input, cfg.ckpt_path])
    options = options_from_config(cfg, None)
    source = FrameSource(cfg.input, fps=cfg.get("fps"))
    check_options(options, source.native_size)
    model, train_cfg = load_model(cfg.ckpt_path)
    data_cfg = train_cfg.get("data") or {}
    if "height" not in data_cfg or "width" not in data_cfg:
        raise ValueError(
            f"{cfg.ckpt_path}: its config has no data.height / data.width (the input size)"
        )
    size = (int(data_cfg["height"]), int(data_cfg["width"]))
    predictor = NetworkPredictor(model, resolve_device(cfg.device))
    summary = reconstruct(
        source,
        predictor,
        cfg.out,
        dataclasses.replace(options, size=size),
        protected=[cfg.ckpt_path],
    )
    if options.viewer:
        from endosfm3d.view import serve

        serve(cfg.out, port=options.viewer_port)
    return summary


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="reconstruct")
def main(cfg: DictConfig) -> None:
    torch.set_float32_matmul_precision("high")
    with exit_on_sigterm():
        run(cfg)


if __name__ == "__main__":
    main()
