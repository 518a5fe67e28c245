"""Compose the real Hydra configs at tiny sizes, on CPU, for the tests."""

from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, open_dict

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"

# Tiny everything: a few 64x80 synthetic frames, the smallest nets, one CPU thread each step.
TINY_OVERRIDES = [
    "data=synthetic",
    "data.height=64",
    "data.width=80",
    "data.batch_size=2",
    "data.num_workers=0",
    "trainer=cpu",
    "logger=csv",
    "data.frames_per_sequence=6",
    "data.num_train_sequences=2",
    "data.num_val_sequences=1",
    "data.num_test_sequences=1",
    "~callbacks.progress_bar",
]


def compose_train(overrides: list[str], tmp_path: Path) -> DictConfig:
    """The training config with ``overrides`` applied, writing under ``tmp_path``."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=TINY_OVERRIDES + overrides)
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path)
        cfg.paths.log_dir = str(tmp_path)
        cfg.data.cache_dir = str(tmp_path / "cache")
    return cfg
