"""Reading endosfm3d checkpoints: the one loader of ``eval``, ``reconstruct`` and training resume.

A checkpoint is data, never code. :func:`read_checkpoint` opens it with
``torch.load(weights_only=True)`` (tensors, numbers, strings, lists and dicts only; a pickled
object is refused), and :func:`load_model` instantiates the model the stored config describes
only after :func:`check_targets` has found that every ``_target_`` in it names an endosfm3d
class or a torch optimiser / learning-rate scheduler. Every failure is a
:class:`CheckpointError` that names the file and says what a valid checkpoint is.
"""

from __future__ import annotations

import pickle
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from endosfm3d.lit_module import CONFIG_KEY, SfMLitModule
from endosfm3d.models.depth.depth_anything import RandomWeightsWarning

VALID_CHECKPOINT = (
    "a valid checkpoint is a .ckpt file written by `python -m endosfm3d.train` "
    "(checkpoints/last.ckpt or checkpoints/best-*.ckpt of a run folder)"
)
# what eval and reconstruct read, and what Lightning needs to resume a run
MODEL_KEYS = ("state_dict", CONFIG_KEY)
RESUME_KEYS = ("state_dict", "epoch", "global_step", "loops", "optimizer_states")
# the only classes a checkpoint's config may name besides endosfm3d's own
TORCH_TARGET_BASES = (torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, is not ours, or names a class we do not trust."""


def read_checkpoint(
    path: str | Path, required: Sequence[str] = MODEL_KEYS, map_location="cpu"
) -> dict:
    """The contents of an endosfm3d checkpoint, read as data.

    Args:
        path: the ``.ckpt`` file.
        required: top-level keys it must have (:data:`MODEL_KEYS`, :data:`RESUME_KEYS`).
        map_location: where tensors go.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: a folder, not a torch zip archive, unreadable, holding pickled
            objects, or without ``required``; the message names the file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist; {VALID_CHECKPOINT}")
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a folder, not a file; {VALID_CHECKPOINT}")
    if not zipfile.is_zipfile(path):
        # torch.save has written zip archives since torch 1.6; anything else (text, random
        # bytes, a legacy pickle) would go through the legacy unpickler
        raise CheckpointError(
            f"cannot read checkpoint {path}: it is not a torch.save zip archive; {VALID_CHECKPOINT}"
        )
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True, mmap=True)
    except pickle.UnpicklingError as error:
        if "Weights only load failed" in str(error):
            reason = next(
                (line.strip() for line in str(error).splitlines() if "WeightsUnpickler" in line),
                str(error).splitlines()[0],
            )
            raise CheckpointError(
                f"refused checkpoint {path}: it holds Python objects, not only tensors and "
                f"plain data ({reason}); a checkpoint is loaded as data, never as code; "
                f"{VALID_CHECKPOINT}"
            ) from None
        raise CheckpointError(
            f"cannot read checkpoint {path}: {error}; {VALID_CHECKPOINT}"
        ) from None
    except (RuntimeError, EOFError, OSError, MemoryError, ValueError, IndexError) as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CheckpointError(
            f"cannot read checkpoint {path}: {message}; {VALID_CHECKPOINT}"
        ) from None
    if not isinstance(checkpoint, dict):
        raise CheckpointError(
            f"{path} holds a {type(checkpoint).__name__}, not a checkpoint dict; {VALID_CHECKPOINT}"
        )
    missing = [key for key in required if key not in checkpoint]
    if missing:
        raise CheckpointError(
            f"{path} is not an endosfm3d training checkpoint (no {', '.join(map(repr, missing))}); "
            f"{VALID_CHECKPOINT}"
        )
    return checkpoint


def check_targets(config, source: str, key: str = "") -> None:
    """Refuse a config that would instantiate anything but endosfm3d classes.

    Every ``_target_`` must be an endosfm3d class, or a subclass of a torch optimiser or
    learning-rate scheduler under ``torch.optim``; anything else (``builtins.open``,
    ``os.system``, a class reached through an import inside an endosfm3d module) is refused.

    Args:
        config: the (plain or OmegaConf) config to check.
        source: where it came from, for the message (e.g. the checkpoint path).
        key: its dotted key inside the full config.

    Raises:
        CheckpointError: naming the key and the target.
    """
    if isinstance(config, (Mapping, DictConfig)):
        for name, value in config.items():
            path = f"{key}.{name}" if key else str(name)
            if name == "_target_":
                _check_target(value, path, source)
            else:
                check_targets(value, source, path)
    elif isinstance(config, (list, tuple)) or OmegaConf.is_list(config):
        for i, value in enumerate(config):
            check_targets(value, source, f"{key}[{i}]")


def _check_target(target, key: str, source: str) -> None:
    from hydra.utils import get_class

    def refused(why: str) -> CheckpointError:
        return CheckpointError(
            f"{source}: refused {key}={target!r}: {why}; a checkpoint's config may name only "
            "endosfm3d classes and torch.optim optimisers / schedulers"
        )

    if not isinstance(target, str):
        raise refused("not a class path")
    if not target.startswith(("endosfm3d.", "torch.optim.")):
        raise refused("outside endosfm3d")
    try:
        cls = get_class(target)
    except Exception as error:
        raise refused(f"not a class ({error})") from None
    if target.startswith("endosfm3d."):
        if not cls.__module__.startswith("endosfm3d."):
            raise refused(f"it is {cls.__module__}.{cls.__qualname__}, not an endosfm3d class")
    elif not issubclass(cls, TORCH_TARGET_BASES):
        raise refused("not a torch optimiser or learning-rate scheduler")


def load_model(ckpt_path: str | Path, map_location="cpu") -> tuple[SfMLitModule, dict]:
    """Rebuild a trained model from a checkpoint alone (it stores the resolved config).

    Returns:
        the model in eval mode and the run's resolved config.

    Raises:
        FileNotFoundError, CheckpointError: see :func:`read_checkpoint`, :func:`check_targets`.
    """
    from hydra.utils import instantiate

    checkpoint = read_checkpoint(ckpt_path, MODEL_KEYS, map_location)
    config = checkpoint[CONFIG_KEY]
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        raise CheckpointError(
            f"{ckpt_path}: its '{CONFIG_KEY}' has no 'model' section; {VALID_CHECKPOINT}"
        )
    check_targets(config["model"], str(ckpt_path), "model")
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
    try:
        model.load_state_dict(checkpoint["state_dict"], strict=True)
    except RuntimeError as error:
        raise CheckpointError(
            f"{ckpt_path}: its weights do not fit the model its config describes "
            f"({str(error).splitlines()[0]})"
        ) from None
    model.run_config = config
    return model.eval(), config
