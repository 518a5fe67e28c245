"""Training entry point: ``python -m endosfm3d.train [+experiment=NAME] [overrides]``.

Writes to a dated run folder (``runs/train/...``; the Hydra sweep folder is named by the
overrides): the resolved config, CSV/TensorBoard/W&B logs, ``checkpoints/{best,last}.ckpt``
and ``metrics.json`` with the validation metrics before and after training.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import hydra
import lightning as L
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from endosfm3d.batch import DEPTH_GT

log = logging.getLogger(__name__)

CONFIG_DIR = str(Path(__file__).resolve().parents[2] / "conf")


def compose_config(name: str, overrides: Sequence[str] = ()) -> DictConfig:
    """The project's Hydra config ``name`` ("train", "eval", ...) with ``overrides``, outside
    a Hydra application (benchmarks, scripts)."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(name, overrides=list(overrides))


def instantiate_group(cfg: DictConfig | None) -> list:
    """Instantiate every entry of a ``{name: {_target_: ...}}`` group (callbacks, loggers)."""
    if not cfg:
        return []
    return [instantiate(c) for c in cfg.values() if c is not None and "_target_" in c]


def resolve_ckpt_path(ckpt_path: str | None, output_dir: Path) -> str | None:
    """``last`` means this run folder's last checkpoint; anything else must exist."""
    if ckpt_path is None:
        return None
    if ckpt_path == "last":
        candidate = output_dir / "checkpoints" / "last.ckpt"
        if not candidate.exists():
            raise FileNotFoundError(
                f"ckpt_path=last but {candidate} does not exist; resume with "
                "hydra.run.dir=<the interrupted run's folder> or give the checkpoint path"
            )
        return str(candidate)
    if not Path(ckpt_path).exists():
        raise FileNotFoundError(f"ckpt_path {ckpt_path} does not exist")
    return ckpt_path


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

    results: dict[str, dict] = {}
    if cfg.get("validate_before_training") and not cfg.trainer.get("fast_dev_run"):
        results["val_before"] = _scalar_metrics(trainer.validate(model, datamodule, verbose=False))
    trainer.fit(model, datamodule, ckpt_path=resolve_ckpt_path(cfg.get("ckpt_path"), output_dir))
    results["val_after"] = _scalar_metrics(trainer.validate(model, datamodule, verbose=False))
    if cfg.get("test_after_training"):
        results["test"] = _scalar_metrics(trainer.test(model, datamodule, verbose=False))

    overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    results["config"] = {"overrides": overrides}
    if trainer.is_global_zero:
        with open(output_dir / "metrics.json", "w") as f:
            json.dump(results, f, indent=2)
        _print_summary(results, output_dir)
    if any(isinstance(lg, L.pytorch.loggers.WandbLogger) for lg in loggers):
        import wandb

        # a local multirun would otherwise log every job into the first job's W&B run
        wandb.finish()
    return results


def _print_summary(results: dict, output_dir: Path) -> None:
    before = results.get("val_before", {})
    after = results.get("val_after", {})
    shown = ("val/abs_rel", "val/rmse", "val/a1", "val/ate_snippet", "val/fx_err", "val/loss")
    keys = [k for k in shown if k in after]
    lines = [f"{'metric':<14}{'before':>12}{'after':>12}"]
    for k in keys:
        b = before.get(k, math.nan)
        lines.append(f"{k:<14}{b:>12.4f}{after[k]:>12.4f}")
    print("validation (median-scaled depth)\n" + "\n".join(lines) + f"\nrun folder: {output_dir}")


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="train")
def main(cfg: DictConfig) -> None:
    torch.set_float32_matmul_precision("high")
    train(cfg)


if __name__ == "__main__":
    main()
