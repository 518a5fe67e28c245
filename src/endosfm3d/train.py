"""Training entry point: ``python -m endosfm3d.train [+experiment=NAME] [overrides]``.

Writes to a dated run folder (``runs/train/...``; the Hydra sweep folder is named by the
overrides): the resolved config, CSV/TensorBoard/W&B logs, ``checkpoints/{best,last}.ckpt``
and ``metrics.json`` with the validation metrics before and after training.
"""

from __future__ import annotations

import importlib
import json
import logging
import math
import os
import shlex
import signal
from collections.abc import Callable, Sequence
from pathlib import Path

import hydra
import lightning as L
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from endosfm3d.batch import DEPTH_GT
from endosfm3d.checkpoint import RESUME_KEYS, read_checkpoint

log = logging.getLogger(__name__)

CONFIG_DIR = str(Path(__file__).resolve().parents[2] / "conf")
# what a shell reports for a process killed by SIGTERM; a scheduler must not see success
SIGTERM_EXIT_STATUS = 128 + signal.SIGTERM


def compose_config(name: str, overrides: Sequence[str] = ()) -> DictConfig:
    """The project's Hydra config ``name`` ("train", "eval", ...) with ``overrides``, outside
    a Hydra application (benchmarks, scripts)."""
    # the entry point's module registers its config schema, if any, in Hydra's ConfigStore
    importlib.import_module(f"endosfm3d.{name}")
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(name, overrides=list(overrides))


def instantiate_group(cfg: DictConfig | None) -> list:
    """Instantiate every entry of a ``{name: {_target_: ...}}`` group (callbacks, loggers)."""
    if not cfg:
        return []
    return [instantiate(c) for c in cfg.values() if c is not None and "_target_" in c]


def resolve_ckpt_path(ckpt_path: str | None, output_dir: Path) -> str | None:
    """The checkpoint to resume from, checked to be one (before any training or validation).

    ``last`` means this run folder's last checkpoint; ``auto`` the same if it exists, else
    none (a fresh start: how a re-launched sweep resumes its unfinished runs); anything else
    is a path.

    Raises:
        FileNotFoundError: no such checkpoint (the message says how to resume).
        endosfm3d.checkpoint.CheckpointError: a file that is not a resumable checkpoint.
    """
    if ckpt_path is None:
        return None
    if ckpt_path == "auto":
        candidate = output_dir / "checkpoints" / "last.ckpt"
        ckpt_path = "last" if candidate.is_file() else None
        if ckpt_path is None:
            return None
    if ckpt_path == "last":
        candidate = output_dir / "checkpoints" / "last.ckpt"
        if not candidate.exists():
            raise FileNotFoundError(
                f"ckpt_path=last but {candidate} does not exist; resume with "
                "hydra.run.dir=<the interrupted run's folder> or give the checkpoint path"
            )
        ckpt_path = str(candidate)
    read_checkpoint(ckpt_path, RESUME_KEYS)
    return str(ckpt_path)


def write_metrics(path: Path, results: dict) -> None:
    """``results`` as JSON at ``path``, put in place by one rename: a run killed while writing
    leaves the previous file or none, never a truncated one."""
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    temporary.write_text(json.dumps(results, indent=2))
    os.replace(temporary, path)


def _scalar_metrics(metrics: list[dict]) -> dict[str, float]:
    merged: dict[str, float] = {}
    for m in metrics:
        for k, v in m.items():
            merged[k] = float(v)
    return merged


def _monitor_available(datamodule) -> bool:
    """True when validation samples carry ground-truth depth (so val/abs_rel exists)."""
    datamodule.setup("validate")
    dataset = datamodule.dataset("val")
    return len(dataset) > 0 and DEPTH_GT in dataset[0]


def train(cfg: DictConfig) -> dict:
    """Train, validate before and after, optionally test; return the metrics written."""
    L.seed_everything(cfg.seed, workers=True)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    finished = output_dir / "metrics.json"
    if cfg.get("skip_finished") and finished.is_file():
        log.info(
            "skip_finished=true: %s holds a finished run (%s); not training again",
            output_dir,
            finished,
        )
        return json.loads(finished.read_text())
    ckpt_path = resolve_ckpt_path(cfg.get("ckpt_path"), output_dir)

    datamodule = instantiate(cfg.data)
    model = instantiate(cfg.model, _convert_="partial")
    model.run_config = OmegaConf.to_container(cfg, resolve=True)

    callbacks = instantiate_group(cfg.get("callbacks"))
    if not _monitor_available(datamodule):
        for cb in callbacks:
            if isinstance(cb, L.pytorch.callbacks.ModelCheckpoint) and cb.monitor == "val/abs_rel":
                log.info("validation data has no GT depth: selecting checkpoints on val/loss")
                cb.monitor = "val/loss"
    loggers = instantiate_group(cfg.get("logger"))
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)

    overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []

    def stage(fn: Callable, **kwargs):
        return _unless_terminated(trainer, fn, output_dir, overrides, model, datamodule, **kwargs)

    results: dict[str, dict] = {}
    if cfg.get("validate_before_training") and not cfg.trainer.get("fast_dev_run"):
        results["val_before"] = _scalar_metrics(stage(trainer.validate, verbose=False))
    stage(trainer.fit, ckpt_path=ckpt_path, weights_only=True)
    results["val_after"] = _scalar_metrics(stage(trainer.validate, verbose=False))
    if cfg.get("test_after_training"):
        results["test"] = _scalar_metrics(stage(trainer.test, verbose=False))

    results["config"] = {"overrides": overrides}
    if trainer.is_global_zero:
        write_metrics(output_dir / "metrics.json", results)
        _print_summary(results, output_dir)
    if any(isinstance(lg, L.pytorch.loggers.WandbLogger) for lg in loggers):
        import wandb

        # a local multirun would otherwise log every job into the first job's W&B run
        wandb.finish()
    return results


def _unless_terminated(trainer: L.Trainer, fn: Callable, output_dir: Path, overrides, *args, **kw):
    """``fn(*args, **kw)`` (a trainer stage); a SIGTERM during it ends the process with
    :data:`SIGTERM_EXIT_STATUS` and a message saying how to resume.

    Lightning turns a SIGTERM into a ``SystemExit`` with status 0 (or ignores it at the last
    batch), which a job scheduler would report as success.
    """
    try:
        result = fn(*args, **kw)
    except SIGTERMException:
        pass
    except BaseException:
        # e.g. data-loader workers killed by the same signal: the signal is the cause
        if not trainer.received_sigterm:
            raise
    else:
        if not trainer.received_sigterm:
            return result
    log.error(_resume_message(trainer, output_dir, overrides))
    raise SystemExit(SIGTERM_EXIT_STATUS)


def _resume_message(trainer: L.Trainer, output_dir: Path, overrides: Sequence[str]) -> str:
    where = f"epoch {trainer.current_epoch}, step {trainer.global_step}"
    last = output_dir / "checkpoints" / "last.ckpt"
    resume = "ckpt_path=last"
    if not last.is_file():
        # callbacks.last_checkpoint.filename renamed (e.g. one file per epoch): the newest
        saved = sorted(
            (output_dir / "checkpoints").glob("*.ckpt"), key=lambda path: path.stat().st_mtime
        )
        if not saved:
            return (
                f"training interrupted by SIGTERM at {where}, before the first epoch-end "
                f"checkpoint; no metrics.json written; start the run again (run folder "
                f"{output_dir})"
            )
        last = saved[-1]
        # quoted for Hydra too: a name like e{epoch}'s "eepoch=1.ckpt" holds an "="
        resume = shlex.quote(f'ckpt_path="{last}"')
    kept = [
        o
        for o in overrides
        if not o.split("=", 1)[0].lstrip("+~").startswith(("ckpt_path", "hydra."))
    ]
    command = " ".join(
        ["python -m endosfm3d.train", *map(shlex.quote, kept)]
        + [f"\"hydra.run.dir='{output_dir}'\" {resume}"]
    )
    return (
        f"training interrupted by SIGTERM at {where}; no metrics.json written. Resume from the "
        f"last epoch-end checkpoint {last} with:\n  {command}"
    )


def _print_summary(results: dict, output_dir: Path) -> None:
    before = results.get("val_before", {})
    after = results.get("val_after", {})
    shown = ("val/abs_rel", "val/rmse", "val/a1", "val/snippet_ate", "val/fx_err", "val/loss")
    keys = [k for k in shown if k in after]
    lines = [f"{'metric':<16}{'before':>12}{'after':>12}"]
    for k in keys:
        b = before.get(k, math.nan)
        lines.append(f"{k:<16}{b:>12.4f}{after[k]:>12.4f}")
    print("validation (median-scaled depth)\n" + "\n".join(lines) + f"\nrun folder: {output_dir}")


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="train")
def main(cfg: DictConfig) -> None:
    torch.set_float32_matmul_precision("high")
    train(cfg)


if __name__ == "__main__":
    main()
